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
* m_hat, omega_de, u_de, tilt_de, gamma: a first-order low-pass of time constant ``tau``.

Both filters are integrated exactly for inputs held over an update period.
"""

from __future__ import annotations

import math

import numpy as np

from .problem import PARAMETER_LAYOUT, PARAMETER_SIZE

__all__ = ["ReferenceShaper"]

_POS = PARAMETER_LAYOUT["position_ref_m"]
_VEL = PARAMETER_LAYOUT["velocity_ref_mps"]


class ReferenceShaper:
    """Filters the parameter vector and expands it into per-stage rows.

    Args:
        grid_points: N.
        omega_radps: bandwidth of the position reference filter; 0 passes commands through.
        tau_s: time constant of the other parameters' low-pass; 0 passes them through.
    """

    def __init__(self, grid_points: int, omega_radps: float, tau_s: float):
        if omega_radps < 0 or tau_s < 0:
            raise ValueError(f"filter settings must be >= 0, got omega={omega_radps}, tau={tau_s}")
        self.n = grid_points
        self.omega = float(omega_radps)
        self.tau = float(tau_s)
        self._p = np.zeros(PARAMETER_SIZE)  # filtered parameters
        self._r = np.zeros(3)  # position reference state
        self._rd = np.zeros(3)  # its rate
        self._t = 0.0
        self._stage_frac = np.arange(grid_points + 1) / grid_points
        self.rows = np.zeros((grid_points + 1, PARAMETER_SIZE))

    def reset(self, t0: float, position_m: np.ndarray, velocity_mps: np.ndarray, command: np.ndarray) -> None:
        """Start the filters: position reference at the measured position and velocity."""
        self._t = float(t0)
        self._p[:] = command
        if self.omega > 0:
            self._r[:] = position_m
            self._rd[:] = velocity_mps
        else:
            self._r[:] = command[_POS]
            self._rd[:] = command[_VEL]

    def advance(self, t: float, command: np.ndarray) -> None:
        """Integrate the filters to time ``t``; ``command`` is taken as held since the last call
        (its position moving at its velocity)."""
        dt = max(0.0, float(t) - self._t)
        self._t = float(t)
        if self.tau > 0 and dt > 0:
            a = 1.0 - math.exp(-dt / self.tau)
            self._p += a * (command - self._p)
        else:
            self._p[:] = command
        if self.omega > 0:
            e, ed = self._error_at(dt, command)
            self._r[:] = command[_POS] + command[_VEL] * dt + e
            self._rd[:] = command[_VEL] + ed
        else:
            self._r[:] = command[_POS]
            self._rd[:] = command[_VEL]

    def _error_at(self, tau, command):
        """Filter error e = r - p_cmd(tau) and its rate after ``tau`` s (closed form)."""
        w = self.omega
        e0 = self._r - command[_POS]
        ed0 = self._rd - command[_VEL]
        tau = np.asarray(tau, dtype=float)[..., None] if np.ndim(tau) else tau
        decay = np.exp(-w * tau)
        c = ed0 + w * e0
        return (e0 + c * tau) * decay, (ed0 - w * c * tau) * decay

    def stage_rows(self, horizon_s: float, command: np.ndarray) -> np.ndarray:
        """(N+1, 19) rows for the stages t + i T/N: filtered parameters, reference future."""
        self.rows[:] = self._p
        if self.omega > 0:
            # the filter state is at the current time; its command is the latest one
            tau = self._stage_frac * horizon_s
            e, ed = self._error_at(tau, command)
            self.rows[:, _POS] = command[_POS] + np.outer(tau, command[_VEL]) + e
            self.rows[:, _VEL] = command[_VEL] + ed
        else:
            tau = self._stage_frac * horizon_s
            self.rows[:, _POS] = command[_POS] + np.outer(tau, command[_VEL])
            self.rows[:, _VEL] = command[_VEL]
        return self.rows

    @property
    def position_ref_m(self) -> np.ndarray:
        """Current filtered position reference (copy)."""
        return self._r.copy()

    @property
    def velocity_ref_mps(self) -> np.ndarray:
        """Current filtered velocity reference (copy)."""
        return self._rd.copy()
