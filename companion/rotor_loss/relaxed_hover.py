"""The relaxed hover held after a rotor loss, for the yaw drag the vehicle turns out to have.

With one rotor lost the vehicle spins, and its spin rate is set by yaw drag alone: the three rotors'
thrusts are fixed by the weight and the roll and pitch balance, so their reaction torque is too,
and the spin settles where the drag torque d_3 omega_3 equals it. Real air adds yaw drag the model
lacks (rotor drag on blades moving at omega x r): on RotorPy's Clover the held spin measured
5.1-5.7 rad/s against the 6.9 rad/s planned with d_3 = 0.010 N m s. The equilibrium (attitude,
body rates, circle, thrust split) depends on the spin, so an LQR about the planned one fights a
vehicle that cannot reach it, and limit-cycles (0.04-0.31 m at a 2 s period, measured).

:func:`relaxed_hovers` solves the relaxed hover of the plan's end (spin axis vertical, height and
circle held, the diagonal partner at u_min: the plan's own end conditions,
:func:`companion.rotor_loss.plan.relaxed_hover_constraints`) for a range of yaw drags, each with
its LQR. :class:`RelaxedHoverFamily` gives, for a measured spin rate, the member that spins at it (interpolated): the vehicle's spin is its own
measurement of the yaw drag, which the controller cannot change and so follows.

The LQR of each member is designed with the rotors that are not on a bound: the diagonal partner
rests at u_min, where it can add thrust and cannot take any away. An LQR that counts on both
directions has half its corrections clipped, the loop it was designed for is not the one flown,
and on RotorPy that alone limit-cycled. Three rotors spinning hold the relaxed hover with the two
free ones (the gyroscopic coupling of the spin makes roll and pitch controllable with two
opposite rotors, Mueller and D'Andrea).

Frames: the paper's (inertial z up; body x forward, y left, z up); SI units.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.linalg import solve_discrete_are

from firmware_bridge import rotations
from firmware_bridge.rotations import rotate

from .. import model
from ..cache import cache_dir, content_hash
from ..config import Vehicle, config_hash
from . import plan as plan_module
from .plan import diagonal_partner, relaxed_hover_constraints

__all__ = ["YAW_DRAG_FACTORS", "RelaxedHover", "RelaxedHoverFamily", "free_rotor_lqr", "relaxed_hovers", "spin_rate_radps"]

#: the yaw drags solved for, as multiples of the vehicle's d_3, ascending, 1 the plan's own: rotor drag the model
#: lacks adds yaw drag; air thinner than the vehicle's aerodynamics (whose rotor drag the plan models) takes some
#: away (flown on a plant without aerodynamics, the vehicle spun past the family's fastest member and was lost)
YAW_DRAG_FACTORS = (0.4, 0.55, 0.7, 0.85, 1.0, 1.15, 1.3, 1.45, 1.6, 1.8, 2.0, 2.3)
#: time constant of the measured spin rate's low-pass that selects the member (s): about the yaw drag's own
#: I_zz / d_3 (0.69 s on the Clover), the fastest the spin of a relaxed hover can change. The members' circles
#: change fast with the spin (rotor 1 of the Clover: 85 mm at 5.3 rad/s, 214 mm at 4.3), and the measured spin
#: swings by +/- 0.5 rad/s while the manoeuvre settles, which a 0.3 s low-pass passed on to the reference: in
#: twice the vehicle's air on RotorPy the vehicle then swung out to 0.35 m from the hold point after the plan's
#: end (rotor 1), at 0.7 s to 0.30 m; slower still settles later (1 s: 0.20 m off until 9.5 s, 0.7 s: 9 s)
SPIN_FILTER_S = 0.7
#: the bound margin under which a rotor counts as resting on u_min or u_max (N)
BOUND_MARGIN_N = 1e-3


@dataclass(frozen=True)
class RelaxedHover:
    """One relaxed hover of the plan's end: ``state`` (plan frame, about the origin), ``thrust_n`` (4, N)
    held, spinning at ``spin_radps`` (inertial yaw rate) with yaw drag ``yaw_drag_nms``; ``gain`` (4, error
    size) the LQR of its error (rotors on a bound have zero rows)."""

    yaw_drag_nms: float
    spin_radps: float
    state: np.ndarray
    thrust_n: np.ndarray
    gain: np.ndarray


def _with_yaw_drag(vehicle: Vehicle, d3: float) -> Vehicle:
    return dataclasses.replace(vehicle, rotational_drag_nms=dataclasses.replace(vehicle.rotational_drag_nms, z=d3))


def _solve(vehicle: Vehicle, m, rotor: int, partner: int, state_guess, thrust_guess) -> tuple[np.ndarray, np.ndarray]:
    """The relaxed hover of least circle nearest the guess (its yaw, the symmetry left free, is the guess's)."""
    opti = ca.Opti()
    x, u = opti.variable(len(state_guess)), opti.variable(4)
    opti.subject_to(opti.bounded(vehicle.thrust_min_n, u, vehicle.thrust_max_n))
    opti.subject_to(u[rotor - 1] == vehicle.thrust_min_n)  # a dead rotor's command does nothing
    opti.subject_to(ca.sumsqr(x[model.QUATERNION]) == 1)
    relaxed_hover_constraints(opti, x, u, m, vehicle, partner)
    opti.minimize(ca.sumsqr(x[0:2]) + 1e-4 * ca.sumsqr(x[model.QUATERNION] - state_guess[model.QUATERNION]))
    opti.set_initial(x, state_guess)
    opti.set_initial(u, thrust_guess)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": 500, "tol": 1e-10, "sb": "yes"})
    sol = opti.solve()
    return np.asarray(sol.value(x), dtype=float).ravel(), np.asarray(sol.value(u), dtype=float).ravel()


def _continued(vehicle: Vehicle, m, rotor: int, partner: int, start, factors, slower: bool) -> list:
    """The relaxed hovers for the yaw drags ``factors`` x d_3 in turn, each from the last (the first from
    ``start`` = [(d_3, state, thrust)]), while each spins slower (``slower``) or faster than the last."""
    out, (_, x, u), failed = [], start[0], 0
    for factor in factors:
        v = _with_yaw_drag(vehicle, factor * vehicle.drag_diag[2])
        try:
            x_next, u_next = _solve(v, m, rotor, partner, x, u)
        except RuntimeError:  # IPOPT found none from the last one: the next drag is tried from it (its step
            failed += 1       # can fail where a longer one succeeds: rotor 1 at 1.15 x d_3, 1.3 solved), two ends it
            if failed == 2:
                break
            continue
        failed = 0
        # more drag, slower spin: the other way is another branch of solutions, not this one's (a Clover with
        # twice its d_1, d_2 and 1.45 times its d_3: at 2.3 times that d_3 the continuation jumped from 3.0 to 11.6 rad/s)
        if (abs(spin_rate_radps(x_next)) >= abs(spin_rate_radps(x))) == slower:
            break
        x, u = x_next, u_next
        out.append((v.drag_diag[2], x, u))
    return out


def spin_rate_radps(x) -> float:
    """The inertial yaw rate (rad/s) of state ``x``: the vertical component of Q(q) omega."""
    return rotate(x[model.QUATERNION].tolist(), x[model.RATE].tolist())[2]  # on floats: run every cycle


def _members_key(vehicle: Vehicle, rotor: int, final_state, final_thrust_n) -> str:
    sources = [Path(m.__file__).read_bytes() for m in (sys.modules[__name__], plan_module, model, rotations)]
    air = dataclasses.asdict(vehicle.aerodynamics) if vehicle.aerodynamics is not None else None  # not in config_hash
    return content_hash("relaxed-hovers", config_hash(vehicle), air, rotor, np.asarray(final_state).tolist(),
                        np.asarray(final_thrust_n).tolist(), YAW_DRAG_FACTORS, *sources)


def relaxed_hovers(vehicle: Vehicle, rotor: int, final_state, final_thrust_n) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """(yaw drag d_3 N m s, state, thrust (4, N)) of the relaxed hovers of ``rotor`` lost for the yaw drags
    of :data:`YAW_DRAG_FACTORS`, ascending: from the plan's end (``final_state``, ``final_thrust_n``, factor 1)
    each continued from the last, up and down, as far as the continuation stays on that branch (each slower
    than the last going up, faster going down). Cached (IPOPT, about 0.1 s each)."""
    path = cache_dir("rotor_loss") / f"relaxed-{_members_key(vehicle, rotor, final_state, final_thrust_n)[:20]}.npz"
    if path.exists():
        with np.load(path, allow_pickle=False) as data:
            return list(zip(data["yaw_drag_nms"].tolist(), data["states"], data["thrust_n"]))
    m = np.ones(4)
    m[rotor - 1] = 0.0
    partner = diagonal_partner(vehicle, rotor)
    x, u = _solve(vehicle, m, rotor, partner, np.asarray(final_state, dtype=float), np.asarray(final_thrust_n, dtype=float))
    start = [(vehicle.drag_diag[2], x, u)]  # the plan's own yaw drag (factor 1)
    up = _continued(vehicle, m, rotor, partner, start, [f for f in YAW_DRAG_FACTORS if f > 1.0], slower=True)
    down = _continued(vehicle, m, rotor, partner, start, [f for f in YAW_DRAG_FACTORS if f < 1.0][::-1], slower=False)
    out = down[::-1] + start + up
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
    np.savez(tmp, yaw_drag_nms=np.array([d for d, _, _ in out]), states=np.array([x for _, x, _ in out]),
             thrust_n=np.array([u for _, _, u in out]))
    os.replace(tmp, path)
    return out


def free_rotor_lqr(a, b, q, thrust_n, lost: int, vehicle: Vehicle) -> np.ndarray:
    """The discrete LQR gain (4, error size) with weights ``q`` and unit input weights using only the rotors
    that are neither ``lost`` (1..4) nor resting on a bound at ``thrust_n``; the others' rows are zero."""
    free = [i for i in range(4) if i != lost - 1
            and vehicle.thrust_min_n + BOUND_MARGIN_N < thrust_n[i] < vehicle.thrust_max_n - BOUND_MARGIN_N]
    bf, r = b[:, free], np.eye(len(free))
    p = solve_discrete_are(a, bf, q, r)
    gain = np.zeros((4, a.shape[0]))
    gain[free] = np.linalg.solve(r + bf.T @ p @ bf, bf.T @ p @ a)
    return gain


class RelaxedHoverFamily:
    """Relaxed hovers ordered by yaw drag (so by falling spin speed, whichever way they turn), each with its
    gain; :meth:`at` gives the one that spins at the vehicle's measured spin rate, low-passed over
    :data:`SPIN_FILTER_S` from :attr:`start`'s (the plan's end, the member of yaw drag ``start_drag_nms``),
    linear between members and clamped at the ends."""

    def __init__(self, members: list[RelaxedHover], start_drag_nms: float):
        self.members = members
        self.start = min(members, key=lambda h: abs(h.yaw_drag_nms - start_drag_nms))
        self._sense = float(np.sign(members[0].spin_radps))
        self._speeds = np.array([h.spin_radps for h in members])[::-1] * self._sense  # rising
        if np.any(np.diff(self._speeds) <= 0.0):
            raise ValueError(f"relaxed hovers must spin slower with more yaw drag, got {[h.spin_radps for h in members]} rad/s")
        self._filtered: float | None = None
        self._t: float | None = None

    def reset(self) -> None:
        self._filtered = self._t = None

    def at(self, t_s: float, measured_spin_radps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(state, thrust (4, N), gain) of the member for ``measured_spin_radps`` (inertial yaw rate) at ``t_s``."""
        speed = float(measured_spin_radps) * self._sense
        if self._filtered is None:
            self._filtered = self.start.spin_radps * self._sense  # from the plan's own end, so the reference does not jump
        else:
            alpha = min(1.0, max(0.0, t_s - self._t) / SPIN_FILTER_S)
            self._filtered += alpha * (speed - self._filtered)
        self._t = t_s
        s, n = self._speeds, len(self._speeds)
        k = min(max(int(np.searchsorted(s, self._filtered)), 1), n - 1)  # np.clip's values, without its call on scalars
        f = min(max(float((self._filtered - s[k - 1]) / (s[k] - s[k - 1])), 0.0), 1.0)
        slow, fast = self.members[n - k], self.members[n - 1 - k]  # speeds s[k - 1] and s[k]
        x = (1 - f) * slow.state + f * fast.state
        x[model.QUATERNION] /= np.linalg.norm(x[model.QUATERNION])
        return x, (1 - f) * slow.thrust_n + f * fast.thrust_n, (1 - f) * slow.gain + f * fast.gain
