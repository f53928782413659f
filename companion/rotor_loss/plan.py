"""The planned manoeuvre after the complete loss of one rotor (offline, casadi + IPOPT); see
:mod:`companion.rotor_loss`. Its source is part of the plans' cache key (:mod:`.cache`): what is
here shapes a plan, nothing else should be.

Frames: the paper's (inertial z up; body x forward, y left, z up); SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from firmware_bridge.rotations import rotate, rotation_matrix

from .. import model
from ..config import Vehicle

__all__ = ["CIRCLE_WEIGHT", "Transition", "plan_transition", "state_size", "step"]

#: the plan's cost of the final circle's squared radius against the squared peak deviation
CIRCLE_WEIGHT = 1.0


@dataclass(frozen=True)
class Transition:
    """A planned manoeuvre after the loss of ``rotor`` (1..4) at time 0 from hover at the origin, yaw 0.

    ``states`` (N+1, 13; 17 with a motor lag, the rotors' thrusts last) at ``dt_s`` spacing;
    ``thrust_n`` (N, 4) the commands held over each interval, the first ``hold_intervals`` at the
    hover thrust (the diagnosis delay). The last state with the last commands is a relaxed hover
    spinning at ``spin_radps`` (inertial yaw rate) about the vertical through the origin.
    ``peak_m``: the largest position deviation at the nodes."""

    rotor: int
    dt_s: float
    hold_intervals: int
    states: np.ndarray
    thrust_n: np.ndarray
    spin_radps: float
    peak_m: float

    @property
    def duration_s(self) -> float:
        return self.dt_s * len(self.thrust_n)

    def as_arrays(self) -> dict:
        """For np.savez (no pickle)."""
        return {k: np.asarray(getattr(self, k)) for k in self.__dataclass_fields__}

    @classmethod
    def from_arrays(cls, arrays) -> Transition:
        return cls(
            rotor=int(arrays["rotor"]), dt_s=float(arrays["dt_s"]), hold_intervals=int(arrays["hold_intervals"]),
            states=np.asarray(arrays["states"]), thrust_n=np.asarray(arrays["thrust_n"]),
            spin_radps=float(arrays["spin_radps"]), peak_m=float(arrays["peak_m"]),
        )


def plan_transition(
    vehicle: Vehicle,
    rotor: int,
    *,
    delay_s: float = 0.02,
    tilt_limit_rad: float = 1.0,
    rate_fraction: float = 0.9,
    horizon_s: float = 2.5,
    intervals: int = 125,
    max_iter: int = 3000,
    guess: Transition | None = None,
) -> Transition:
    """The least-peak-deviation manoeuvre from hover into a relaxed hover of ``rotor`` lost; see the
    module docstring. ``delay_s`` must be a whole number of intervals. ``guess``: a plan to start
    from (its 13 states; with a motor lag the rotors' thrusts start at its commands). Raises
    RuntimeError when IPOPT finds no plan."""
    n = intervals
    dt = horizon_s / n
    hold = int(round(delay_s / dt))
    if abs(hold * dt - delay_s) > 1e-9:
        raise ValueError(f"delay {delay_s} s is not a whole number of intervals of {dt} s")
    m = np.ones(4)
    m[rotor - 1] = 0.0
    wmax = rate_fraction * vehicle.gyro_limit_radps
    lag = vehicle.motor_time_constant_s > 0.0
    opti = ca.Opti()
    xs, us, s2 = opti.variable(state_size(vehicle), n + 1), opti.variable(4, n), opti.variable()
    opti.subject_to(xs[:, 0] == _hover(vehicle))
    for k in range(n):
        opti.subject_to(xs[:, k + 1] == step(xs[:, k], us[:, k], m, dt, vehicle))
        opti.subject_to(ca.sumsqr(xs[model.POSITION, k + 1]) <= s2)
        if k < hold:
            opti.subject_to(us[:, k] == vehicle.hover_thrust_n)
        else:
            opti.subject_to(opti.bounded(vehicle.thrust_min_n, us[:, k], vehicle.thrust_max_n))
            opti.subject_to(us[rotor - 1, k] == vehicle.thrust_min_n)  # a dead rotor's command does nothing
    opti.subject_to(opti.bounded(-wmax, ca.vec(xs[model.RATE, :]), wmax))
    opti.subject_to(ca.vec(xs[10, :] ** 2 + xs[11, :] ** 2) <= (1.0 - math.cos(tilt_limit_rad)) / 2.0)
    # the end, with the last thrusts held: an equilibrium spinning about the vertical, on a circle
    # about the origin (p = -a / psi^2, v = -(e_z x a) / psi, a the horizontal acceleration)
    relaxed_hover_constraints(opti, xs[:, n], us[:, n - 1], m, vehicle, diagonal_partner(vehicle, rotor))
    du = us[:, hold + 1:] - us[:, hold:-1]
    opti.minimize(s2 + CIRCLE_WEIGHT * ca.sumsqr(xs[0:2, n]) + 1e-6 * ca.sumsqr(du))
    xg, ug = _initial_guess(vehicle, m, rotor, hold, n, dt)
    if guess is not None:
        xg[: model.STATE_SIZE], ug = guess.states[:, : model.STATE_SIZE].T, guess.thrust_n.T
        if lag:
            xg[model.THRUST, 1:] = ug
    opti.set_initial(xs, xg)
    opti.set_initial(us, ug)
    opti.set_initial(s2, 0.1)
    opti.solver("ipopt", {"print_time": False, "expand": True}, {"print_level": 0, "max_iter": max_iter, "tol": 1e-8, "acceptable_tol": 1e-6, "sb": "yes"})
    try:
        sol = opti.solve()
    except RuntimeError as exc:
        raise RuntimeError(f"no feasible transition for rotor {rotor} lost: {exc}") from exc
    states = np.asarray(sol.value(xs), dtype=float).T
    thrust = np.asarray(sol.value(us), dtype=float).T
    peak = float(np.sqrt(np.max(np.sum(states[:, model.POSITION] ** 2, axis=1))))
    spin_end = float(np.asarray(rotation_matrix(states[-1, model.QUATERNION]) @ states[-1, model.RATE])[2])
    return Transition(rotor, dt, hold, states, thrust, spin_end, peak)


def relaxed_hover_constraints(opti: ca.Opti, x, u, m, vehicle: Vehicle, partner: int):
    """Constrain state ``x`` (13, or 17 with the motor lag) and commands ``u`` held to a relaxed hover:
    body rates constant, spin axis vertical at a yaw rate of at least 1 rad/s, height held, the centre
    of mass on a circle about the origin (p = -a / psi^2, v = -(e_z x a) / psi, a the horizontal
    acceleration), the rotors at their commands, the diagonal ``partner`` (1..4) at u_min (the relaxed
    hover of least circle; the faster spins do not hold it there). Returns the spin rate psi (rad/s)."""
    if vehicle.motor_time_constant_s > 0.0:
        opti.subject_to(x[model.THRUST] == u)
    opti.subject_to(u[partner - 1] == vehicle.thrust_min_n)
    xdot = model.state_derivative(x[: model.STATE_SIZE], u, m, vehicle, aerodynamics=vehicle.aerodynamics)
    spin = rotate(x[model.QUATERNION], x[model.RATE])
    acc, psi = xdot[model.VELOCITY], spin[2]
    opti.subject_to(xdot[model.RATE] == 0)
    opti.subject_to(ca.vertcat(spin[0], spin[1], x[2], x[5], acc[2]) == 0)
    opti.subject_to(psi * psi >= 1.0)
    opti.subject_to(x[0] * psi * psi == -acc[0])
    opti.subject_to(x[1] * psi * psi == -acc[1])
    opti.subject_to(x[3] * psi == acc[1])
    opti.subject_to(x[4] * psi == -acc[0])
    return psi


def diagonal_partner(vehicle: Vehicle, rotor: int) -> int:
    """The rotor (1..4) across the centre from ``rotor``."""
    p = np.array([r.position_m for r in vehicle.rotors])
    return int(np.argmin(np.linalg.norm(p + p[rotor - 1], axis=1))) + 1


def _initial_guess(vehicle: Vehicle, m, rotor: int, hold: int, n: int, dt: float):
    """Hover nodes with the yaw spin growing at the yaw drag time constant, the diagonal partner at
    u_min and the other two sharing the weight."""
    ug = np.full((4, n), vehicle.hover_thrust_n)
    partner = diagonal_partner(vehicle, rotor)
    ug[[rotor - 1, partner - 1], hold:] = vehicle.thrust_min_n
    others = [i for i in range(4) if i not in (rotor - 1, partner - 1)]
    ug[others, hold:] = (vehicle.mass_kg * vehicle.gravity_mps2 - vehicle.thrust_min_n) / 2
    yaw_torque = float(np.dot(np.asarray(vehicle.torque_map())[2] * m, ug[:, -1]))
    w3_end = yaw_torque / vehicle.drag_diag[2]
    tc = vehicle.inertia_diag[2] / vehicle.drag_diag[2]
    tf = np.maximum(np.arange(n + 1) * dt - hold * dt, 0.0)
    xg = np.repeat(_hover(vehicle)[:, None], n + 1, axis=1)
    if vehicle.motor_time_constant_s > 0.0:
        xg[model.THRUST, 1:] = ug
    xg[8] = w3_end * (1 - np.exp(-tf / tc))
    yaw = w3_end * (tf - tc * (1 - np.exp(-tf / tc)))
    xg[9], xg[12] = np.cos(yaw / 2), np.sin(yaw / 2)
    return xg, ug


def state_size(vehicle: Vehicle) -> int:
    """13, or 17 with a motor lag (the rotors' thrusts last)."""
    return model.ACTUATED_STATE_SIZE if vehicle.motor_time_constant_s > 0.0 else model.STATE_SIZE


def _hover(vehicle: Vehicle) -> np.ndarray:
    x = model.hover_state()
    return np.concatenate([x, np.full(4, vehicle.hover_thrust_n)]) if vehicle.motor_time_constant_s > 0.0 else x


def step(x, u, m, dt, vehicle: Vehicle):
    """One RK4 step of the state (13) or, with a motor lag, of the actuated state (17); u the commands. In
    the vehicle's still air (its ``aerodynamics``, :func:`companion.model.aerodynamic_wrench`; none: eq. 10)."""
    if vehicle.motor_time_constant_s > 0.0:
        return model.actuated_rk4_step(x, u, m, dt, vehicle, aerodynamics=vehicle.aerodynamics)
    return model.rk4_step(x, u, m, dt, vehicle, aerodynamics=vehicle.aerodynamics)
