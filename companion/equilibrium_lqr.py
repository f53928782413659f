"""The degraded mode: a linear-quadratic regulator about the current dynamic equilibrium.

When the NMPC has no accepted solution (its Newton-GMRES re-initialisation does not reach
``residual_bound``, or the cycle budget runs out), :class:`companion.ftc.FaultTolerantController`
flies this controller instead of an open-loop plan, until the NMPC accepts a solution again.

The equilibrium (eqs. 7-9: body rates omega_de, thrusts u_de) is a relaxed hover in the sense
of Mueller and D'Andrea: a body-fixed axis n stays vertical while the body turns about it at
omega_de (n = omega_de / |omega_de|; the body z axis when there is no spin). The regulated
state is time-invariant in the body frame:

* body rates omega (3, rad/s);
* the inertial up axis seen in the body frame, g = R^T e_z, in the plane orthogonal to n
  (2 coordinates; zero when n is vertical): d g / dt = -omega x g;
* altitude z (m) and vertical speed (m/s): d^2 z / dt^2 = sum(m u) g_z / mass - gravity.

A continuous-time LQR on the linearisation at (omega_de, n, u_de) gives the gain (the Riccati
equation by the Schur method on its Hamiltonian, :func:`_stabilising_care`). Horizontal position
has a slow outer loop: the wanted acceleration k_p e_p + k_d e_v (bounded) tilts the target of g,
since the mean thrust over a turn follows n. Yaw is free. The gains are for robustness rather
than precision (bandwidths of a few rad/s), so that they tolerate motor lag and slow telemetry.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from scipy.linalg import schur, solve_continuous_are

from firmware_bridge.rotations import rotation_matrix

from . import model
from .config import Vehicle

__all__ = ["EquilibriumLqr"]

_SPIN_AXIS_MIN_RADPS = 0.5  # below this |omega_de| the spin axis is the body z axis
_POSITION_GAIN_PER_S2 = 1.0
_VELOCITY_GAIN_PER_S = 1.5
_MAX_HORIZONTAL_ACCEL_MPS2 = 2.0
_EQUILIBRIUM_TOLERANCE = 0.5  # rad/s^2 and m/s^2: what the design point's derivative may leave
_CARE_RESIDUAL = 1e-8  # of the Schur method's Riccati solution, relative to |Q|: above it, scipy's solver


def _linearisation(vehicle: Vehicle) -> ca.Function:
    """casadi (r, u, m, n, e1, e2, mass, gravity) -> (dr/dt, A, B) of the regulated state r (7):
    body rates, the up axis g = normalise(n + r3 e1 + r4 e2) in the basis (e1, e2), altitude, climb rate.
    The gravity (m/s^2) is an input: a descent at a is an equilibrium at g - a, and building the function
    again for it took longer (2.7 ms) than the design."""
    r, u, m = ca.SX.sym("r", 7), ca.SX.sym("u", 4), ca.SX.sym("m", 4)
    n, e1, e2, mass = ca.SX.sym("n", 3), ca.SX.sym("e1", 3), ca.SX.sym("e2", 3), ca.SX.sym("mass")
    gravity = ca.SX.sym("gravity")
    w = r[0:3]
    g = n + r[3] * e1 + r[4] * e2
    g = g / ca.norm_2(g)
    wdot = model.angular_acceleration(w, u, m, vehicle)
    gdot = -ca.cross(w, g)
    zddot = ca.dot(m, u) * g[2] / mass - gravity
    f = ca.vertcat(wdot, ca.dot(e1, gdot), ca.dot(e2, gdot), r[6], zddot)
    return ca.Function("lqr_linearisation", [r, u, m, n, e1, e2, mass, gravity], [f, ca.jacobian(f, r), ca.jacobian(f, u)])


def _stabilising_care(a, b, q, r) -> np.ndarray:
    """The stabilising solution P of the continuous algebraic Riccati equation
    a^T P + P a - P b r^-1 b^T P + q = 0, by Laub's Schur method: the real Schur form of the Hamiltonian
    [[a, -b r^-1 b^T], [-q, -a^T]] with its stable eigenvalues first (``scipy.linalg.schur``), P = U21 U11^-1.
    About a fifth of ``scipy.linalg.solve_continuous_are``'s time here (0.19 ms against 0.93 ms; the two
    agree to 6e-14), whose balanced QZ method is used instead when the residual is above
    _CARE_RESIDUAL |q| (an ill-conditioned U11). Raises numpy's LinAlgError or ValueError without a solution."""
    k = a.shape[0]
    g = b @ np.linalg.solve(r, b.T)
    _, u, stable = schur(np.block([[a, -g], [-q, -a.T]]), sort="lhp")
    if stable == k:
        p = np.linalg.solve(u[:k, :k].T, u[k:, :k].T)  # (U21 U11^-1)^T; symmetric up to rounding
        p = 0.5 * (p + p.T)
        residual = a.T @ p + p @ a - p @ g @ p + q
        if np.all(np.isfinite(p)) and np.max(np.abs(residual)) <= _CARE_RESIDUAL * np.max(np.abs(q)):
            return p
    return solve_continuous_are(a, b, q, r)


class EquilibriumLqr:
    """LQR about one equilibrium; build with :meth:`design`, then :meth:`command` every cycle.

    Args:
        vehicle: the model (thrust bounds, inertia, drag, mass).
        rate_scale_radps, axis_scale, altitude_scale_m, climb_scale_mps, thrust_scale_n:
            Bryson scales of the LQR weights (the error of each that costs as much as the others).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        rate_scale_radps: float = 1.0,
        axis_scale: float = 0.05,
        altitude_scale_m: float = 0.1,
        climb_scale_mps: float = 0.3,
        thrust_scale_n: float = 1.0,
    ):
        self.vehicle = vehicle
        self._q = np.diag([rate_scale_radps ** -2] * 3 + [axis_scale ** -2] * 2 + [altitude_scale_m ** -2, climb_scale_mps ** -2])
        self._r = np.eye(4) * thrust_scale_n ** -2
        self.gain = None  # (4, 7) once designed
        self.design_point = None  # (m_hat, omega_de, u_de, mass) of the last design, successful or not
        self.gravity_mps2 = vehicle.gravity_mps2  # the gravity the design balances
        self._linearised = _linearisation(vehicle)

    def forget(self, gravity_mps2: float | None = None) -> None:
        """Drop the design (a new flight, a descent begun or ended); the next design balances
        ``gravity_mps2`` (m/s^2; a descent at a is an equilibrium at g - a), None: the vehicle's g."""
        self.gain = self.design_point = None
        self.gravity_mps2 = self.vehicle.gravity_mps2 if gravity_mps2 is None else float(gravity_mps2)

    def design(self, effectiveness, rate_ref_radps, thrust_ref_n, mass_kg: float) -> bool:
        """Linearise at the equilibrium and solve the Riccati equation (~0.6 ms); False if the point is
        not an equilibrium or has no stabilising gain."""
        m = np.asarray(effectiveness, dtype=float)
        w0 = np.asarray(rate_ref_radps, dtype=float)
        u0 = np.asarray(thrust_ref_n, dtype=float)
        spin = float(np.linalg.norm(w0))
        n = w0 / spin if spin > _SPIN_AXIS_MIN_RADPS else np.array([0.0, 0.0, 1.0])
        if n[2] < 0.0:
            n = -n
        e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        r0 = np.concatenate([w0, [0.0, 0.0, 0.0, 0.0]])
        self.design_point = (m.copy(), w0, u0, float(mass_kg))
        f, a, b = (np.asarray(v) for v in self._linearised(r0, u0, m, n, e1, e2, float(mass_kg), self.gravity_mps2))
        self.gain = None
        if not np.all(np.isfinite(f)) or np.max(np.abs(f)) > _EQUILIBRIUM_TOLERANCE:
            return False  # not an equilibrium (e.g. class d's placeholder): nothing to linearise about
        try:
            p = _stabilising_care(a, b, self._q, self._r)
        except (np.linalg.LinAlgError, ValueError):
            return False
        k = np.linalg.solve(self._r, b.T @ p)
        if not np.all(np.isfinite(k)) or np.max(np.linalg.eigvals(a - b @ k).real) >= 0.0:
            return False
        self.gain, self._n, self._basis = k, n, np.stack([e1, e2])
        self._w0, self._u0 = w0, u0
        return True

    def command(self, x, position_ref_m, velocity_ref_mps) -> np.ndarray:
        """Rotor thrusts (4, N, within the bounds) for the measured state ``x`` (13, paper frames)."""
        if self.gain is None:
            raise RuntimeError("EquilibriumLqr.command before a successful design()")
        x = np.asarray(x, dtype=float)
        q = x[model.QUATERNION]
        ep = np.asarray(position_ref_m, dtype=float) - x[model.POSITION]
        ev = np.asarray(velocity_ref_mps, dtype=float) - x[model.VELOCITY]
        a_h = _POSITION_GAIN_PER_S2 * ep[:2] + _VELOCITY_GAIN_PER_S * ev[:2]
        norm = math.hypot(a_h[0], a_h[1])
        if norm > _MAX_HORIZONTAL_ACCEL_MPS2:
            a_h *= _MAX_HORIZONTAL_ACCEL_MPS2 / norm
        wanted_up = np.array([a_h[0], a_h[1], self.gravity_mps2])
        target = rotation_matrix(q).T @ (wanted_up / np.linalg.norm(wanted_up))  # in the body frame
        # the wanted up axis in the body frame is n at the equilibrium (for d = e_z it is g itself)
        axis_error = self._basis @ (target - self._n)
        error = np.concatenate([x[model.RATE] - self._w0, axis_error, [-ep[2], -ev[2]]])
        u = self._u0 - self.gain @ error
        return np.clip(u, self.vehicle.thrust_min_n, self.vehicle.thrust_max_n)
