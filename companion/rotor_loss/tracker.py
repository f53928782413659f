"""The rotor-loss manoeuvre's tracker: the time-varying LQR along a planned :class:`~.plan.Transition`
(the Riccati recursion along the plan's linearisation, from the infinite-horizon solution of the
final equilibrium), then the relaxed hover that spins as the vehicle does, each with its own LQR
(:mod:`.relaxed_hover`); see :mod:`companion.rotor_loss`. Designed at start-up from the plan (the
relaxed hovers' equilibria are cached, the gains are not).

Frames: the paper's (inertial z up; body x forward, y left, z up); SI units.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from scipy.linalg import solve_discrete_are

from firmware_bridge.rotations import rotate

from .. import model
from ..compiled import load_compiled
from ..config import Vehicle
from .plan import Transition, state_size, step
from .relaxed_hover import RelaxedHover, RelaxedHoverFamily, free_rotor_lqr, relaxed_hovers, spin_rate_radps

__all__ = ["FINAL_SPIN_RATE_SCALE_RADPS", "TransitionTracker", "desaturated", "thrust_direction"]

ERROR_SIZE = 12  # position, velocity (plan body frame), attitude, body rate


def _yaw_rad(q) -> float:
    """The yaw (rad) of the quaternion ``q`` (w, x, y, z), as :func:`firmware_bridge.rotations.euler_from_quaternion`
    gives it (math on the four numbers: numpy's calls on scalars cost ~10 us a cycle here)."""
    w, x, y, z = q.tolist()
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


_P, _V, _Q = model.POSITION.start, model.VELOCITY.start, model.QUATERNION.start


def _turned(x: np.ndarray, angle_rad: float) -> np.ndarray:
    """The state ``x`` turned by ``angle_rad`` about the inertial vertical through the origin (position,
    velocity and attitude; body rates and the rest unchanged), in place; returns it. On plain floats: run
    every cycle, numpy's rotation matrix and quaternion product cost a third of the manoeuvre's LQR."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    ch, sh = math.cos(angle_rad / 2), math.sin(angle_rad / 2)
    px, py = x[_P:_P + 2].tolist()
    vx, vy = x[_V:_V + 2].tolist()
    qw, qx, qy, qz = x[_Q:_Q + 4].tolist()
    x[_P:_P + 2] = (c * px - s * py, s * px + c * py)
    x[_V:_V + 2] = (c * vx - s * vy, s * vx + c * vy)
    x[_Q:_Q + 4] = (ch * qw - sh * qz, ch * qx - sh * qy, ch * qy + sh * qx, ch * qz + sh * qw)  # (ch, 0, 0, sh) * q
    return x


def _error_functions(vehicle: Vehicle, m):
    """Compiled: (x, x_ref) -> [error] (12, or 16 with the rotor thrusts of a motor lag); casadi:
    (x_ref, u_ref, x_ref_next, dt) -> (A, B) of the error's one-step dynamics about the reference, the
    references either one state each or K columns each (then A and B side by side, K blocks)."""
    nx = state_size(vehicle)
    ne = ERROR_SIZE + nx - model.STATE_SIZE
    x, xr, xn = ca.SX.sym("x", nx), ca.SX.sym("xr", nx), ca.SX.sym("xn", nx)
    d, du, ur, dt = ca.SX.sym("d", ne), ca.SX.sym("du", 4), ca.SX.sym("ur", 4), ca.SX.sym("dt")

    def conj(q):
        return ca.vertcat(q[0], -q[1], -q[2], -q[3])

    def mul(a, b):
        return ca.vertcat(
            a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
        )

    def body(q, v):  # Q(q)^T v
        return ca.vertcat(*rotate(conj(q), v))

    def error(x, xr):
        qr = xr[model.QUATERNION]
        qe = mul(conj(qr), x[model.QUATERNION])
        return ca.vertcat(
            body(qr, x[model.POSITION] - xr[model.POSITION]),
            body(qr, x[model.VELOCITY] - xr[model.VELOCITY]),
            2 * ca.sign(qe[0] + 1e-12) * qe[1:4],
            x[model.RATE] - xr[model.RATE],
            x[model.STATE_SIZE:] - xr[model.STATE_SIZE:],
        )

    def compose(xr, d):
        qr = xr[model.QUATERNION]
        q = mul(qr, ca.vertcat(1, d[6:9] / 2))
        q = q / ca.norm_2(q)
        return ca.vertcat(
            xr[model.POSITION] + ca.vertcat(*rotate(qr, d[0:3])),
            xr[model.VELOCITY] + ca.vertcat(*rotate(qr, d[3:6])),
            xr[model.RATE] + d[9:12],
            q,
            xr[model.STATE_SIZE:] + d[ERROR_SIZE:],
        )

    nxt = error(step(compose(xr, d), ur + du, m, dt, vehicle), xn)
    jac = ca.Function("transition_jacobians", [xr, ur, xn, dt, d, du], [ca.jacobian(nxt, d), ca.jacobian(nxt, du)])
    zero_d, zero_u = np.zeros(ne), np.zeros(4)
    # compiled (casadi's own call costs ~40 us, a third of the manoeuvre's cycle)
    err = load_compiled([ca.Function("transition_error", [x, xr], [error(x, xr)])], "rotor_loss", f"ftc_transition_error_{nx}")

    def jacobians(x_ref, u_ref, x_next, dt_s):
        columns = np.shape(x_ref)[1] if np.ndim(x_ref) == 2 else 1
        f = jac if columns == 1 else jac.map(columns)  # one call along a plan, not one per step
        return tuple(np.asarray(v) for v in f(x_ref, u_ref, x_next, dt_s, zero_d, zero_u))
    return err["transition_error"], jacobians


#: the Bryson scale of the body z rate in the held relaxed hover's LQR (rad/s): free, like its yaw
FINAL_SPIN_RATE_SCALE_RADPS = 30.0
#: the Bryson scale of the position in the held relaxed hover's LQR (m): tighter than the manoeuvre's. The
#: relaxed hover starts from what the manoeuvre could not track (in twice the vehicle's air on RotorPy, rotor 1:
#: 0.18 m off its reference at the plan's end), and its slowest position mode is lightly damped (-1.3 +/- 3j 1/s
#: at 0.05 m): the vehicle swung out to 0.32 m from the hold point after the plan's end at 0.05 m, 0.29 m at 0.02 m
#: (with a 1 s spin low-pass)
FINAL_POSITION_SCALE_M = 0.02
#: the integral time (s) of the height error: the disturbance observer is held while the manoeuvre is
#: flown, so a vertical force the model lacks (air it has too little of) is otherwise left to the
#: proportional LQR, which sagged 0.07-0.12 m below the plan for 1.5 s in twice the vehicle's air on RotorPy
#: (rotor 1: 0.40 m from the hold point at 4.9 s, the plan itself 0.25 m off there; integrated, 0.31 m)
HEIGHT_INTEGRAL_S = 0.5
#: the bound (m) of the height error's integral over HEIGHT_INTEGRAL_S
HEIGHT_INTEGRAL_LIMIT_M = 0.1


def thrust_direction(vehicle: Vehicle, lost: int) -> np.ndarray:
    """The unit direction (4) in which the rotors other than ``lost`` (1..4) change the total thrust with
    no roll or pitch torque: the null space of the roll and pitch rows of T (eq. 3) over them, oriented to
    raise the thrust. On a quad X it moves the two rotors adjacent to the lost one equally and leaves its
    diagonal partner alone."""
    rows = np.asarray(vehicle.torque_map(), dtype=float)[:2]
    live = [j for j in range(4) if j != lost - 1]
    _, _, vt = np.linalg.svd(rows[:, live])
    direction = np.zeros(4)
    direction[live] = np.where(np.abs(vt[-1]) < 1e-9, 0.0, vt[-1])  # exact zeros: a rotor it does not move
    return direction if direction.sum() > 0 else -direction


def desaturated(u: np.ndarray, direction: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The thrusts ``u`` (4, N) shifted along ``direction`` (:func:`thrust_direction`) by the least amount
    that brings every rotor it moves within [``lo``, ``hi``], then clipped: a mixer's desaturation, which
    gives up total thrust to keep the roll and pitch torques. Where no shift fits every rotor, the middle of
    the shifts that fit each."""
    values = u.tolist()  # plain floats on four numbers: this runs every cycle of the manoeuvre
    if lo <= min(values) and max(values) <= hi:
        return u
    low, high = -math.inf, math.inf
    for uj, dj in zip(values, direction.tolist()):
        if dj != 0.0:
            a, b = (lo - uj) / dj, (hi - uj) / dj
            low, high = max(low, min(a, b)), min(high, max(a, b))
    shift = min(max(0.0, low), high) if low <= high else 0.5 * (low + high)
    return np.clip(u + shift * direction, lo, hi)


class TransitionTracker:
    """The time-varying LQR along a :class:`Transition`, then the relaxed hover that spins as the vehicle does.

    Args:
        transition: the plan.
        vehicle: the model.
        control_period_s: the period (s) at which :meth:`command` is called: the LQR is designed for
            that step along the plan (its states interpolated between the plan's nodes, its commands
            held over each interval), not for the plan's coarser intervals.
        position_m, velocity_mps, attitude_rad, attitude_yaw_rad, rate_radps, thrust_n: Bryson
            scales of the weights (the error of each that costs as much as the others); the
            attitude's yaw component weighs little (yaw is free once the rotor is lost).

    Commands beyond the thrust range are desaturated (:func:`desaturated`), not clipped one by one:
    a clipped rotor takes a roll or pitch torque away with its thrust, and in air with twice the
    vehicle's aerodynamic coefficients that lost the attitude (tilt past 75 deg, RotorPy's rotor loss
    down at 4.0 s); desaturated, with the body rates weighed at 1 rad/s instead of 2, it was flown
    (``benchmarks/independent_plant.py --aero-scale 2``).
    """

    def __init__(
        self,
        transition: Transition,
        vehicle: Vehicle,
        *,
        control_period_s: float,
        position_m: float = 0.05,
        velocity_mps: float = 0.3,
        attitude_rad: float = 0.2,
        attitude_yaw_rad: float = 3.0,
        rate_radps: float = 1.0,
        thrust_n: float = 1.0,
    ):
        self.transition, self.vehicle = transition, vehicle
        m = np.ones(4)
        m[transition.rotor - 1] = 0.0
        self._error, jacobians = _error_functions(vehicle, m)
        self._thrust_direction = thrust_direction(vehicle, transition.rotor)
        scales = [position_m] * 3 + [velocity_mps] * 3 + [attitude_rad] * 2 + [attitude_yaw_rad] + [rate_radps] * 3
        scales += [thrust_n] * (state_size(vehicle) - model.STATE_SIZE)  # the rotors' thrusts of a motor lag
        q = np.diag(np.array(scales) ** -2.0)
        r = np.eye(4) * thrust_n ** -2.0
        tr = transition
        if not control_period_s > 0.0:
            raise ValueError(f"control_period_s must be > 0, got {control_period_s}")
        # the LQR's steps per plan interval (20 ms intervals, a 5 ms loop: 4); designed for the plan's
        # intervals and run every 5 ms, it flew RotorPy's rotor losses 8 mm wider, in twice the air 50 mm
        self._steps_per_interval = sub = max(1, int(round(tr.dt_s / control_period_s)))
        dt = tr.dt_s / sub
        # held, the relaxed hover leaves its spin rate free as it leaves its yaw: a vehicle with more yaw
        # drag than the model's settles at a slower spin, which three rotors cannot change (their thrusts
        # are fixed by the thrust, roll and pitch balance); the hover held is the one that spins as the
        # vehicle does (relaxed_hover), each linearised here (time-invariant in its body frame)
        q_h = q.copy()
        q_h[11, 11] = FINAL_SPIN_RATE_SCALE_RADPS ** -2.0  # the error's body z rate
        q_h[0:3, 0:3] = np.eye(3) * FINAL_POSITION_SCALE_M ** -2.0  # its position
        hovers = []
        for d3, x_h, u_h in relaxed_hovers(vehicle, tr.rotor, tr.states[-1], tr.thrust_n[-1]):
            spin = spin_rate_radps(x_h)
            a_h, b_h = jacobians(x_h, u_h, _turned(x_h.copy(), spin * dt), dt)
            hovers.append(RelaxedHover(d3, spin, x_h, u_h, free_rotor_lqr(a_h, b_h, q_h, u_h, tr.rotor, vehicle)))
        self.final = RelaxedHoverFamily(hovers, vehicle.drag_diag[2])
        # the plan's Riccati recursion starts from the cost of its own final equilibrium
        a_f, b_f = jacobians(tr.states[-1], tr.thrust_n[-1], self._continued(tr.duration_s + dt), dt)
        p = solve_discrete_are(a_f, b_f, q, r)
        steps, ne = len(tr.thrust_n) * sub, len(scales)
        x_ref = np.column_stack([self._continued(k * dt) for k in range(steps + 1)])
        a_all, b_all = jacobians(x_ref[:, :-1], np.repeat(tr.thrust_n.T, sub, axis=1), x_ref[:, 1:], dt)
        gains = np.zeros((steps, 4, ne))
        for k in range(steps - 1, -1, -1):
            a, b = a_all[:, k * ne:(k + 1) * ne], b_all[:, k * 4:(k + 1) * 4]
            gains[k] = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
            p = q + a.T @ p @ (a - b @ gains[k])
            p = 0.5 * (p + p.T)
        self.gains = gains
        self._start = None  # (t0_s, plan time then s, yaw offset rad, hold point m)
        self._height_integral: tuple[float, float] | None = None  # (time s, integral m) of the height error

    def _continued(self, tau_s: float) -> np.ndarray:
        """The plan's reference state at ``tau_s`` (plan time; beyond the end, the final equilibrium
        continued: turned about the vertical through the origin at the spin rate)."""
        tr = self.transition
        if tau_s <= tr.duration_s:
            s = min(max(tau_s / tr.dt_s, 0.0), len(tr.thrust_n) - 1e-9)
            k = int(s)
            f = s - k
            x = (1 - f) * tr.states[k] + f * tr.states[k + 1]
            x[model.QUATERNION] /= np.linalg.norm(x[model.QUATERNION])
            return x
        return _turned(tr.states[-1].copy(), tr.spin_radps * (tau_s - tr.duration_s))

    def start(self, t_s: float, x, hold_position_m) -> float:
        """Align the plan with the vehicle at ``t_s``: the plan time whose body rates (the fault's
        signature) best match the measured ones (at most twice the planned delay in, to 1 ms), the plan
        turned to the measured yaw and centred on ``hold_position_m``. Returns that plan time (s)."""
        x = np.asarray(x, dtype=float)
        tr = self.transition
        last = min(2 * tr.hold_intervals + 2, len(tr.states) - 1)
        # the rates linear between the plan's nodes: its intervals (20 ms) are coarser than the samples, and
        # a start matched to the nearest node, up to 10 ms off, flew RotorPy's rotor losses 15 mm wider
        nodes = np.arange(last + 1) * tr.dt_s
        taus = np.linspace(0.0, nodes[-1], int(round(nodes[-1] / 1e-3)) + 1)
        rates = np.column_stack([np.interp(taus, nodes, tr.states[: last + 1, model.RATE.start + i]) for i in range(3)])
        tau = float(taus[int(np.argmin(np.linalg.norm(rates - x[model.RATE], axis=1)))])
        yaw = _yaw_rad(x[model.QUATERNION]) - _yaw_rad(self._continued(tau)[model.QUATERNION])
        self._start = (float(t_s), tau, float(yaw), np.asarray(hold_position_m, dtype=float))
        self.final.reset()
        self._height_integral = None
        return tau

    @property
    def started(self) -> bool:
        return self._start is not None

    def plan_time_s(self, t_s: float) -> float:
        t0, offset, _, _ = self._start
        return t_s - t0 + offset

    def reference(self, t_s: float, x=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The reference state (inertial, the hold point applied), the commands (4, N) and the LQR gain at
        ``t_s``: the plan's, and past its end, given the measured state ``x``, the relaxed hover that spins
        as the vehicle does. Given ``x``, the reference is turned to its measured yaw: yaw and spin are free
        with a rotor lost, and a vehicle that spins slower or faster than planned (more or less yaw drag
        than the model's) would otherwise fall behind or run ahead of its reference by an angle that grows
        without bound (turned only past the plan's end, a plan that modelled more air than the plant had was
        lost at 5.4 s, its yaw error past 90 deg). Without ``x``, the plan turned to the yaw at the start."""
        _, _, yaw, hold = self._start
        tau = self.plan_time_s(t_s)
        tr = self.transition
        k = int(tau / tr.dt_s)
        if x is not None and tau > tr.duration_s:
            x_ref, u, gain = self.final.at(t_s, spin_rate_radps(x))  # a new array: turned in place below
        else:
            x_ref = self._continued(tau)
            u = tr.thrust_n[min(max(k, 0), len(tr.thrust_n) - 1)]
            step = int(tau / tr.dt_s * self._steps_per_interval)
            gain = self.gains[step] if 0 <= step < len(self.gains) else self.final.start.gain
        # to the measured yaw, or the yaw at the start (one turn: both are about the vertical)
        turn = yaw if x is None else _yaw_rad(x[model.QUATERNION]) - _yaw_rad(x_ref[model.QUATERNION])
        x_ref = _turned(x_ref, turn)
        x_ref[model.POSITION] += hold
        return x_ref, u, gain

    def command(self, t_s: float, x) -> np.ndarray:
        """Rotor thrusts (4, N, within the bounds) for the measured state ``x`` at ``t_s`` (13; 17 with a
        motor lag, the controller's lag-model thrusts last)."""
        if self._start is None:
            raise RuntimeError("TransitionTracker.command before start()")
        x = np.asarray(x, dtype=float)
        x_ref, u_ref, gain = self.reference(t_s, x)
        (e,) = self._error(x, x_ref)
        # the height error (the reference's body z) integrated: an offset estimate of the vertical force the
        # model lacks (plain floats: every cycle)
        ez = float(e[2])
        if self._height_integral is None:
            integral = 0.0
        else:
            t_prev, integral = self._height_integral
            integral += max(0.0, t_s - t_prev) / HEIGHT_INTEGRAL_S * ez
            integral = min(max(integral, -HEIGHT_INTEGRAL_LIMIT_M), HEIGHT_INTEGRAL_LIMIT_M)
        self._height_integral = (t_s, integral)
        e[2] = ez + integral
        return desaturated(u_ref - gain @ e, self._thrust_direction, self.vehicle.thrust_min_n, self.vehicle.thrust_max_n)
