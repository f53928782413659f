"""Smooth entry of references and fault estimates into the NMPC.

The Table II weights (8e4 on position) are tuned for holding hover to millimetres. A
position error of centimetres at a short horizon makes the optimal solution bang-bang
between u_min and u_max (see the module docstring of :mod:`companion.nmpc`), and a step
in m_hat or in the equilibrium references makes the continuation track a discontinuous
solution. Both are avoided by shaping what the solver sees:

* position/velocity: a critically damped second-order filter (natural frequency
  ``omega``) from the measured position at reset towards the commanded reference,
  r'' = omega^2 (p_cmd - r) + 2 omega (v_cmd - r'). Its future over the horizon (with the
  command held) is given to the solver per stage, so position and velocity references
  agree with each other along the horizon.
* m_hat, omega_de, u_de, tilt_de, gamma, mass, disturbance: a first-order low-pass of time constant ``tau``
  (``SolverSettings.parameter_time_constant_for``: 0 for a model without a motor lag, since the
  solver's own linear ramp of the parameters over one update period flies the Fig. 4 fault steps;
  a third of the motor time constant with one, whose 17-state continuation does not follow them).

Both filters are integrated exactly for inputs held over an update period. The arithmetic
is ``ftc_nmpc_shape`` in ``cgmres.c`` (about 50x cheaper than the same numpy code on
(N+1) x PARAMETER_SIZE rows); this class holds the filter state.
"""

from __future__ import annotations

import struct

import numpy as np

from .problem import PARAMETER_SIZE

__all__ = ["ReferenceShaper"]


class ReferenceShaper:
    """Filters the parameter vector and expands it into per-stage rows.

    Args:
        shape_fn: ``ftc_nmpc_shape`` of the loaded library (``CgmresSolver.shape_function``).
        grid_points: N.
        omega_radps: bandwidth of the position reference filter; 0 passes commands through.
        tau_s: time constant of the other parameters' low-pass; 0 passes them through.
        rows: optional C-contiguous (N+1, PARAMETER_SIZE) float array to write the stage rows into (e.g.
            the solver's own parameter buffer, which saves a copy per update).
    """

    def __init__(self, shape_fn, grid_points: int, omega_radps: float, tau_s: float, rows: np.ndarray | None = None):
        if omega_radps < 0 or tau_s < 0:
            raise ValueError(f"filter settings must be >= 0, got omega={omega_radps}, tau={tau_s}")
        self._fn = shape_fn
        self.n = grid_points
        self.omega = float(omega_radps)
        self.tau = float(tau_s)
        self._t = 0.0
        self._state = np.zeros(6 + PARAMETER_SIZE)  # r (3), r' (3), filtered parameters
        self._x = np.zeros(6)
        self._cmd = np.zeros(PARAMETER_SIZE)
        self._write_cmd = struct.Struct(f"{PARAMETER_SIZE}d").pack_into  # numbers into _cmd: half the cost of numpy's sequence assignment
        shape = (grid_points + 1, PARAMETER_SIZE)
        if rows is None:
            rows = np.zeros(shape)
        elif rows.shape != shape or rows.dtype != np.float64 or not rows.flags.c_contiguous:
            raise ValueError(f"rows: expected a C-contiguous float64 array of shape {shape}, got {rows.shape} {rows.dtype}")
        self.rows = rows
        self._ptr = [a.ctypes.data for a in (self._x, self._state, self._cmd, self.rows)]

    def _call(self, horizon_s, dt, reset):
        px, ps, pc, pr = self._ptr
        self._fn(self.n, horizon_s, self.omega, self.tau, dt, reset, px, ps, pc, pr)

    def reset(self, t0: float, position_m, velocity_mps, command, horizon_s: float) -> np.ndarray:
        """Start the filters (position reference at the measured position and velocity); rows at t0.
        ``command``: the parameter vector (PARAMETER_SIZE numbers, e.g. :attr:`NmpcParameters.values`)."""
        self._t = float(t0)
        self._x[0:3] = position_m
        self._x[3:6] = velocity_mps
        self._write_cmd(self._cmd, 0, *command)
        self._call(horizon_s, 0.0, 1)
        return self.rows

    def advance(self, t: float, command, horizon_s: float) -> np.ndarray:
        """Integrate the filters to ``t`` (``command`` held since the last call, its position
        moving at its velocity) and return the stage rows for the horizon ``horizon_s``."""
        dt = max(0.0, float(t) - self._t)
        self._t = float(t)
        self._write_cmd(self._cmd, 0, *command)
        self._call(horizon_s, dt, 0)
        return self.rows

    @property
    def position_ref_m(self) -> np.ndarray:
        """Current filtered position reference (copy)."""
        return self._state[0:3].copy()

    @property
    def velocity_ref_mps(self) -> np.ndarray:
        """Current filtered velocity reference (copy)."""
        return self._state[3:6].copy()
