"""Optimal dynamic equilibrium state (DES) under rotor faults: eqs. (7)-(9) of the paper.

A dynamic equilibrium holds altitude with constant roll phi, pitch theta (ZYX Euler, rad),
yaw rate psidot (rad/s) and rotor thrusts u (N). The body rate is constant (eq. 7),

    omega_de = psidot * n(phi, theta),   n = (-sin th, sin ph cos th, cos ph cos th),

n being the inertial vertical in body axes, and the equilibrium conditions (eq. 8) are

    T (m * u) - D omega = omega x J omega,      sum(m * u) cos ph cos th = m g,

i.e. zero angular and vertical acceleration of the plant model (:mod:`companion.model`).
Among all equilibria with u_min <= u_i <= u_max and |phi|, |theta| <= tau_max the optimal
one minimises J = omega_3^2 + beta * sum((m_i u_i)^2) (eq. 9), plus, when the vehicle's
``equilibrium.circle_radius_weight`` w_r is > 0, w_r r^2 with r = g tan(alpha) / psidot^2 the
radius of the circle the centre of mass flies at the tilt alpha (cos alpha = cos ph cos th):
a position-aware choice. The paper's objective is w_r = 0. At the second fault of Fig. 4
(m = (0.6, 1, 0.1, 1)) the least-|omega_3| optimum is tilted by 0.072 rad at -3.479 rad/s and
circles 5.8 cm; the nearly level spin at -3.498 rad/s holds its position. A level
equilibrium has r = 0; a tilted one without spin (which accelerates sideways) has r = inf.

Method (global, deterministic; no random starts)
-------------------------------------------------
With the allocation matrix A = [1 1 1 1; T] (invertible), fixing (phi, theta, psidot) fixes
the effective thrusts f = m * u = A^-1 b, b = (m g / c, psidot D n + psidot^2 n x J n),
c = cos ph cos th. For fixed attitude every f_i is therefore a *quadratic* in psidot, and
the box m_i u_min <= f_i <= m_i u_max is eight quadratic inequalities in one variable.
The smallest-|psidot| feasible yaw rate at an attitude is 0 or a root of one of them, so

1. class (a) is decided in closed form: psidot = 0 forces f_i = m g / (4 c) for all i;
2. otherwise the roots of the eight quadratics are computed on a dense attitude grid
   (49 x 49 over [-tau_max, tau_max]^2, 0.028 rad), every root is checked against all
   bounds, and the feasible ones are
   ranked by J. This removes one dimension exactly; only (phi, theta) are sampled;
3. where two rotors are weak (m_i <= 0.05), the feasible set is a thin tube around the curve on which
   both sit on a bound (a curve in (phi, theta, psidot)); it is found exactly by the sign
   changes of the resultant of the two quadratics along the grid lines;
4. the best candidate of each distinct basin (attitude more than 0.12 rad apart, or a
   different yaw rate) within the grid error of the best is refined by nested attitude
   grids shrinking 4x per level down to 1e-9 rad, each level again solved exactly in
   psidot (roots and tube points); if no sample is feasible, the least-violation samples
   are followed down instead, so a feasible set thinner than the grid is still found.

With w_r > 0 the optimum at a fixed attitude may also lie inside a feasible interval of
psidot: at a stationary point of c^2 s^2 + w_r g^2 (1 - c^2) / (c^2 s^4), s^6 = 2 w_r g^2
(1 - c^2) / c^4, which joins the candidates of steps 2-4.

Steps 2-4 run in a small compiled C kernel (``search.c``, :mod:`.kernels`); a
class (a) solve takes ~0.07 ms, the others ~1.5-3 ms, versus ~2 s per cell for the paper's
50-start SLSQP on the same machine (see ``benchmarks/equilibrium.py``).

A dead rotor (m_i = 0) turns its two bounds into the equality f_i = 0, which the roots
and the resultant handle exactly (the eliminated dimension). Physics leaves its command
undetermined; this module returns u_i = u_min, the command a controller should send to a
rotor that produces nothing.

beta = 1e-6 (rad/s)^2 / N^2: sum(f^2) is ~16 N^2 at hover, so the tie-break term is
~1.6e-5, below (4e-3 rad/s)^2, and it moves an interior optimum's omega_3 by ~1e-5 rad/s
at most. It only selects among equal-|omega_3| solutions: level attitude when hovering
without spin, the least total thrust otherwise.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import numpy as np

from .. import model
from ..config import Vehicle
from .kernels import PROBLEM_LAYOUT, PROBLEM_SIZE, load_kernel, pack

__all__ = [
    "TILT_LIMIT_RAD",
    "YAW_FREE_RATE_RADPS",
    "DEFAULT_BETA",
    "CLASSES",
    "CSV_FIELDS",
    "classify",
    "Equilibrium",
    "EquilibriumSolver",
    "solve_equilibrium",
    "rate_from_attitude",
    "tilt_from_attitude",
    "circle_radius",
    "check_effectiveness",
]

#: tau_max of eq. (16): the largest tilt bound keeping |omega_3| >= |omega_1|, |omega_2|.
TILT_LIMIT_RAD = math.asin((math.sqrt(5.0) - 1.0) / 2.0)
#: |omega_3| below this counts as "no yaw loss" (class a).
YAW_FREE_RATE_RADPS = 1e-3
DEFAULT_BETA = 1e-6

#: Fig. 3 classes: letter -> meaning.
CLASSES = {
    "a": "flyable without yaw loss (|omega_3| < 1e-3 rad/s)",
    "b": "flyable with yaw loss (|omega_3| <= omega_max)",
    "c": "equilibrium exists but |omega_3| > omega_max (gyro range)",
    "d": "no equilibrium within thrust and tilt bounds",
}

#: Field names shared by the CSV maps and ``--json`` output.
CSV_FIELDS = (
    "m1", "m2", "m3", "m4", "class", "phi", "theta", "psidot",
    "omega1", "omega2", "omega3", "u1", "u2", "u3", "u4",
)

_FEAS_TOL_N = 1e-9  # bound tolerance on effective thrusts during the search, N
_WEAK_EFFECTIVENESS = 0.05  # pairs of rotors at or below this get the exact tube search


def classify(yaw_rate_radps: float, gyro_limit_radps: float) -> str:
    """Fig. 3 class of an equilibrium with body yaw rate omega_3 (rad/s): 'a', 'b' or 'c'.

    The one statement of the rule; ``query.c`` applies it for speed with the same two
    thresholds, passed in its parameters (``kernels.QUERY_PARAMS``).
    """
    w3 = abs(yaw_rate_radps)
    if w3 < YAW_FREE_RATE_RADPS:
        return "a"
    return "b" if w3 <= gyro_limit_radps else "c"


def check_effectiveness(effectiveness) -> np.ndarray:
    """Validate m_hat: four finite values >= 0. Returns a float array (4,)."""
    m = np.asarray(effectiveness, dtype=float)
    if m.shape != (4,):
        raise ValueError(f"effectiveness must have 4 elements (rotors 1..4), got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"effectiveness must be finite, got {m.tolist()}")
    if np.any(m < 0):
        raise ValueError(f"effectiveness must be >= 0 (rotors cannot reverse), got {m.tolist()}")
    return m


def rate_from_attitude(roll_rad, pitch_rad, yaw_rate_radps) -> np.ndarray:
    """omega_de of eq. (7), body frame, rad/s (broadcasts over arrays; last axis is xyz)."""
    sp, cp = np.sin(roll_rad), np.cos(roll_rad)
    st, ct = np.sin(pitch_rad), np.cos(pitch_rad)
    n = np.stack(np.broadcast_arrays(-st, sp * ct, cp * ct), axis=-1)
    return np.asarray(yaw_rate_radps)[..., None] * n


def circle_radius(roll_rad: float, pitch_rad: float, yaw_rate_radps: float, gravity_mps2: float) -> float:
    """Radius (m) of the circle the centre of mass flies at a dynamic equilibrium: the thrust tilted
    by alpha (cos alpha = cos phi cos theta) turning at psidot needs the centripetal acceleration
    g tan(alpha) = r psidot^2. 0 when level; inf for a tilt without spin; NaN without equilibrium."""
    c = math.cos(roll_rad) * math.cos(pitch_rad)
    t2 = 1.0 - c * c
    if not t2 > 0.0:
        return 0.0 if t2 == t2 else math.nan
    s2 = yaw_rate_radps * yaw_rate_radps
    if not s2 > 0.0:
        return math.inf if s2 == s2 else math.nan
    return gravity_mps2 * math.sqrt(t2) / (c * s2)


def tilt_from_attitude(roll_rad, pitch_rad):
    """(q1^2 + q2^2)_de = (1 - cos phi cos theta) / 2, the NMPC attitude reference."""
    return 0.5 * (1.0 - np.cos(roll_rad) * np.cos(pitch_rad))


@dataclass(frozen=True)
class Equilibrium:
    """An optimal dynamic equilibrium state and its Fig. 3 class.

    When ``class_letter == 'd'`` no equilibrium exists and every state field is NaN.
    Angles in rad (ZYX Euler), rates in rad/s (body frame), thrusts in N.
    """

    effectiveness: tuple[float, float, float, float]
    class_letter: str  # 'a', 'b', 'c' or 'd' (see CLASSES)
    roll_rad: float
    pitch_rad: float
    yaw_rate_radps: float
    rate_radps: tuple[float, float, float]  # omega_de
    thrust_n: tuple[float, float, float, float]  # u_de (commands; u_min for a dead rotor)
    tilt: float  # (q1^2 + q2^2)_de
    cost: float  # J_de of eq. (9); inf when no equilibrium

    @property
    def exists(self) -> bool:
        return self.class_letter != "d"

    def circle_radius_m(self, gravity_mps2: float) -> float:
        """Radius (m) of the circle the centre of mass flies: g tan(alpha) / psidot^2 (0 when level)."""
        return circle_radius(self.roll_rad, self.pitch_rad, self.yaw_rate_radps, gravity_mps2)

    @property
    def effective_thrust_n(self) -> tuple[float, ...]:
        """m_i u_i, N."""
        return tuple(m * u for m, u in zip(self.effectiveness, self.thrust_n))

    def as_dict(self) -> dict:
        """The CSV row as a mapping with :data:`CSV_FIELDS` keys."""
        return dict(zip(CSV_FIELDS, self.as_row()))

    def as_row(self) -> tuple:
        return (
            *self.effectiveness, self.class_letter, self.roll_rad, self.pitch_rad,
            self.yaw_rate_radps, *self.rate_radps, *self.thrust_n,
        )


class EquilibriumSolver:
    """Global solver of eq. (9) s.t. eq. (8) for one vehicle; reuse it for many solves.

    ``grid_points`` attitude samples per axis (odd keeps the level attitude on the grid);
    ``tilt_limit_rad`` is tau_max; ``beta`` the tie-break weight of eq. (9);
    ``circle_radius_weight`` ((rad/s)^2 / m^2) the weight of the squared circle radius, by
    default the vehicle's ``equilibrium.circle_radius_weight`` (0: the paper's objective).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        *,
        beta: float = DEFAULT_BETA,
        tilt_limit_rad: float = TILT_LIMIT_RAD,
        grid_points: int = 49,
        circle_radius_weight: float | None = None,
    ):
        if not 0 < tilt_limit_rad < math.pi / 2:
            raise ValueError(f"tilt_limit_rad must be in (0, pi/2), got {tilt_limit_rad}")
        if beta < 0:
            raise ValueError(f"beta must be >= 0, got {beta}")
        if grid_points < 3:
            raise ValueError(f"grid_points must be >= 3, got {grid_points}")
        if circle_radius_weight is None:
            circle_radius_weight = vehicle.equilibrium.circle_radius_weight
        if not (math.isfinite(circle_radius_weight) and circle_radius_weight >= 0):
            raise ValueError(f"circle_radius_weight must be finite and >= 0, got {circle_radius_weight}")
        self.vehicle = vehicle
        self.circle_radius_weight = float(circle_radius_weight)
        self.beta = float(beta)
        self.tilt_limit_rad = float(tilt_limit_rad)
        self.grid_points = int(grid_points)
        self._weight_n = vehicle.mass_kg * vehicle.gravity_mps2
        self._ainv = np.linalg.inv(np.array(vehicle.allocation_matrix(), dtype=float))
        self._j = np.array(vehicle.inertia_diag)
        self._d = np.array(vehicle.drag_diag)
        self._ainv_t = tuple(tuple(float(v) for v in row) for row in self._ainv)
        self._j_t = tuple(float(v) for v in self._j)
        self._d_t = tuple(float(v) for v in self._d)
        axis = np.linspace(-self.tilt_limit_rad, self.tilt_limit_rad, self.grid_points)
        self._spacing = float(axis[1] - axis[0])
        phi, theta = np.meshgrid(axis, axis, indexing="ij")
        self._grid_phi = np.ascontiguousarray(phi.ravel())
        self._grid_theta = np.ascontiguousarray(theta.ravel())
        self._prm = pack(PROBLEM_LAYOUT, PROBLEM_SIZE, weight_n=self._weight_n, allocation_inverse=self._ainv.ravel(),
                         inertia_kgm2=self._j, drag=self._d, beta=self.beta, tolerance_n=_FEAS_TOL_N,
                         effective_min_n=0.0, effective_max_n=0.0, radius_weight=self.circle_radius_weight,
                         gravity_mps2=vehicle.gravity_mps2)
        self._lib = None  # the compiled search kernel, loaded on first use

    # ------------------------------------------------------------------ physics pieces

    def _coefficients(self, phi, theta):
        """c = cos ph cos th and f(s) = f0 + f1 s + f2 s^2 coefficients, each (..., 4)."""
        sp, cp, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
        c = cp * ct
        n = np.stack((-st, sp * ct, c), axis=-1)
        jn = n * self._j
        gyro = np.cross(n, jn)
        tau_cols = self._ainv[:, 1:].T  # (3, 4)
        f0 = (self._weight_n / c)[..., None] * self._ainv[:, 0]
        f1 = (n * self._d) @ tau_cols
        f2 = gyro @ tau_cols
        return c, f0, f1, f2

    def effective_thrust(self, roll_rad, pitch_rad, yaw_rate_radps) -> np.ndarray:
        """f = m * u (N) that makes (phi, theta, psidot) an equilibrium, eq. (8) solved for f."""
        c, f0, f1, f2 = self._coefficients(np.asarray(roll_rad, float), np.asarray(pitch_rad, float))
        s = np.asarray(yaw_rate_radps, float)[..., None]
        return f0 + f1 * s + f2 * s * s

    def residual(self, eq: Equilibrium) -> np.ndarray:
        """Eq. (8) residual (N m, N m, N m, N) at an equilibrium, through the plant model."""
        m = np.array(eq.effectiveness)
        u = np.array(eq.thrust_n)
        w = np.array(eq.rate_radps)
        torque = np.array(model.body_torque(u, m, self.vehicle))
        gyro = np.cross(w, self._j * w)
        c = math.cos(eq.roll_rad) * math.cos(eq.pitch_rad)
        return np.append(torque - self._d * w - gyro, float(np.dot(m, u)) * c - self._weight_n)

    # ------------------------------------------------------------------ solve

    def solve(self, effectiveness) -> Equilibrium:
        """The optimal DES and class for effectiveness m_hat (4 values >= 0; > 1 allowed)."""
        m = check_effectiveness(effectiveness)
        veh = self.vehicle
        lo = m * veh.thrust_min_n
        hi = m * veh.thrust_max_n
        hover = self._level_hover(lo, hi)
        if hover is not None:
            return self._result(m, *hover, 0.0)
        best = self._search(lo, hi)
        if best is None:
            return self._infeasible(m)
        phi, theta, s = best
        return self._result(m, phi, theta, s)

    def _level_hover(self, lo, hi):
        """Closed-form class (a): psidot = 0 gives f_i = m g / (4 c) for every rotor.

        Returns (phi, theta) minimising sum f^2 (the largest feasible c), or None.
        """
        need_level = self._weight_n / 4.0
        if np.all(need_level <= hi + _FEAS_TOL_N) and np.all(need_level >= lo - _FEAS_TOL_N):
            return 0.0, 0.0
        if lo.max() <= need_level or need_level > hi.min() + _FEAS_TOL_N:
            return None
        # a very strong rotor (m u_min > m g / 4) needs a tilt to raise the total thrust
        c_needed = self._weight_n / (4.0 * lo.max())
        c_min = math.cos(self.tilt_limit_rad) ** 2
        if c_needed >= c_min and np.all(self._weight_n / (4.0 * c_needed) <= hi + _FEAS_TOL_N):
            # equal roll and pitch: cos^2 = c (a tie; any attitude with this c is optimal)
            angle = math.acos(math.sqrt(min(1.0, c_needed)))
            return angle, angle
        return None

    def _kernel(self):
        if self._lib is None:
            lib = load_kernel("search")
            dbl = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
            i32 = np.ctypeslib.ndpointer(np.int32, flags="C_CONTIGUOUS")
            lib.des_scan.argtypes = [ctypes.c_int, dbl, dbl, dbl, ctypes.c_int, dbl]
            lib.des_scan.restype = None
            lib.des_tube_grid.argtypes = [dbl, ctypes.c_int, ctypes.c_int, dbl, dbl, ctypes.c_int, i32, dbl, dbl, ctypes.c_int]
            lib.des_tube_grid.restype = ctypes.c_int
            lib.des_zoom.argtypes = [dbl, ctypes.c_double, ctypes.c_double, ctypes.c_double, ctypes.c_int, ctypes.c_int,
                                     i32, dbl, ctypes.c_int, dbl]
            lib.des_zoom.restype = None
            self._lib = lib
        return self._lib

    def _candidates(self, prm, phi, theta, pairs):
        """Scan the coarse grid (and its tube points); rows (phi, theta, s, J, V), J = inf if infeasible."""
        lib = self._kernel()
        n = phi.size
        out = np.empty((n, 4))
        lib.des_scan(n, phi, theta, prm, 0, out)
        feasible = np.isfinite(out[:, 1])
        rows = [np.column_stack((phi[feasible], theta[feasible], out[feasible, 0], out[feasible, 1], np.zeros(feasible.sum())))]
        if not feasible.any():  # least-violation samples are only needed when nothing is feasible
            lib.des_scan(n, phi, theta, prm, 1, out)
            rows.append(np.column_stack((phi, theta, out[:, 2], np.full(n, np.inf), out[:, 3])))
        if pairs:
            pi, pb = self._pair_arrays(pairs)
            cap = 2 * n * len(pairs)
            buf = np.empty((cap, 5))
            count = lib.des_tube_grid(prm, self.grid_points, self.grid_points, phi, theta, len(pairs), pi, pb, buf, cap)
            if count < 0:
                raise MemoryError("equilibrium tube search: out of memory")
            rows.append(buf[:count])
        return np.concatenate(rows)

    @staticmethod
    def _pair_arrays(pairs):
        if not pairs:
            return np.zeros(2, np.int32), np.zeros(2)
        pi = np.array([[i, j] for i, _, j, _ in pairs], dtype=np.int32).ravel()
        pb = np.array([[bi, bj] for _, bi, _, bj in pairs], dtype=float).ravel()
        return pi, pb

    def _search(self, lo, hi):
        """Global search; returns (phi, theta, psidot) of the optimum or None."""
        prm = self._prm.copy()
        prm[PROBLEM_LAYOUT["effective_min_n"]] = lo
        prm[PROBLEM_LAYOUT["effective_max_n"]] = hi
        weak = [int(i) for i in np.flatnonzero(hi <= _WEAK_EFFECTIVENESS * self.vehicle.thrust_max_n)]
        pairs = []
        for k, i in enumerate(weak):
            for j in weak[k + 1:]:
                pairs += [(i, bi, j, bj) for bi in sorted({lo[i], hi[i]}) for bj in sorted({lo[j], hi[j]})]
        rows = self._candidates(prm, self._grid_phi, self._grid_theta, pairs)
        feasible = np.isfinite(rows[:, 3])
        if feasible.any():
            starts = self._basin_starts(rows[feasible], rows[feasible, 3])
            results = [self._zoom(prm, r, pairs, by_cost=True) for r in starts]
        else:
            # nothing sampled is feasible: follow the least-violation samples down, which
            # finds feasible sets thinner than the grid spacing
            starts = self._basin_starts(rows, rows[:, 4], margin=np.inf)
            results = [self._zoom(prm, r, pairs, by_cost=False) for r in starts]
        results = [r for r in results if np.isfinite(r[3])]
        if not results:
            return None
        best = min(results, key=lambda r: r[3])
        return float(best[0]), float(best[1]), float(best[2])

    def _zoom(self, prm, row, pairs, by_cost, points=9):
        """Refine one candidate by nested attitude grids shrinking 4x per level (to ~1e-9 rad).

        ``by_cost`` False first minimises the bound violation until a feasible point
        appears, then continues on the cost. Runs in the compiled kernel.
        """
        best = np.array(row, dtype=float)
        if not by_cost:
            best[3] = np.inf
        pi, pb = self._pair_arrays(pairs)
        self._kernel().des_zoom(prm, self.tilt_limit_rad, self._spacing, 1e-9, points, len(pairs), pi, pb, int(by_cost), best)
        return best

    @staticmethod
    def _basin_starts(rows, key, count=3, margin=None, separation_rad=0.12):
        """Rows of the best candidates of distinct basins (attitude or yaw rate), best first.

        Only candidates within ``margin`` of the best are kept: the grid error of J is
        about 25 % (omega_3 changes by ~0.1 rad/s over one grid step at 3 rad/s).
        """
        best = key.min()
        if margin is None:
            margin = 0.25 * best + 0.05
        pool = np.flatnonzero(key <= best + margin)
        pool = pool[np.argsort(key[pool], kind="stable")]
        chosen = []
        while pool.size and len(chosen) < count:
            r = rows[pool[0]]
            chosen.append(r)
            rest = rows[pool]
            distinct = (np.hypot(rest[:, 0] - r[0], rest[:, 1] - r[1]) > separation_rad) | (
                np.abs(rest[:, 2] - r[2]) > 0.3 * max(1.0, abs(r[2])))
            pool = pool[distinct]
        return chosen

    # ------------------------------------------------------------------ results

    def _thrust_scalar(self, phi, theta, s):
        """effective_thrust for one point in plain float arithmetic (fast path)."""
        sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
        n1, n2, n3 = -st, sp * ct, cp * ct
        jx, jy, jz = self._j_t
        d1, d2, d3 = self._d_t
        b0 = self._weight_n / n3
        t1 = s * d1 * n1 + s * s * (jz - jy) * n2 * n3
        t2 = s * d2 * n2 + s * s * (jx - jz) * n3 * n1
        t3 = s * d3 * n3 + s * s * (jy - jx) * n1 * n2
        return [r[0] * b0 + r[1] * t1 + r[2] * t2 + r[3] * t3 for r in self._ainv_t], (n1, n2, n3)

    def _result(self, m, phi, theta, s) -> Equilibrium:
        veh = self.vehicle
        u_min, u_max = veh.thrust_min_n, veh.thrust_max_n
        phi, theta, s = float(phi), float(theta), float(s)
        f, n = self._thrust_scalar(phi, theta, s)
        mm = [float(v) for v in m]
        u = [min(u_max, max(u_min, fi / mi)) if mi > 0 else u_min for fi, mi in zip(f, mm)]
        w = (s * n[0], s * n[1], s * n[2])
        cost = w[2] * w[2] + self.beta * sum((mi * ui) ** 2 for mi, ui in zip(mm, u))
        if self.circle_radius_weight > 0.0:
            cost += self.circle_radius_weight * circle_radius(phi, theta, s, veh.gravity_mps2) ** 2
        return Equilibrium(
            effectiveness=tuple(mm),
            class_letter=classify(w[2], veh.gyro_limit_radps),
            roll_rad=phi,
            pitch_rad=theta,
            yaw_rate_radps=s,
            rate_radps=w,
            thrust_n=tuple(u),
            tilt=0.5 * (1.0 - n[2]),
            cost=cost,
        )

    @staticmethod
    def _infeasible(m) -> Equilibrium:
        nan = math.nan
        return Equilibrium(tuple(float(v) for v in m), "d", nan, nan, nan, (nan,) * 3, (nan,) * 4, nan, math.inf)


def solve_equilibrium(effectiveness, vehicle: Vehicle | None = None, **options) -> Equilibrium:
    """One-shot convenience: the optimal DES for ``effectiveness`` (default vehicle if None).

    Build an :class:`EquilibriumSolver` once when solving many patterns.
    """
    if vehicle is None:
        from ..config import load_vehicle

        vehicle = load_vehicle()
    return EquilibriumSolver(vehicle, **options).solve(effectiveness)
