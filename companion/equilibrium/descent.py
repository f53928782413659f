"""The descending dynamic equilibrium: where no hover exists, the gentlest constant descent.

Eq. (8) with a constant downward acceleration a: the same torque balance and bounds, and the
force balance sum(m_i u_i) cos(tilt) = M (g - a). Gravity enters eqs. (7)-(9) only through the
weight M g, so the equilibrium of a vehicle whose gravity is g - a *is* the descending
equilibrium with acceleration a. The smallest a whose equilibrium lies within the thrust, tilt
and gyro bounds (class a or b at g - a), and among those the least |omega_3| (eq. 9 itself), is
found by bisection on a. The thrust floor bounds a from above: the rotors cannot push less than
sum(m_i) u_min, so a <= g - sum(m_i) u_min / M.

From height h at rest, such a descent touches down at sqrt(2 a h).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from companion.config import Vehicle

from .solver import TILT_LIMIT_RAD, Equilibrium, EquilibriumSolver, check_effectiveness

__all__ = ["Descent", "TABLE_GYRO_MARGIN_RADPS", "TABLE_SEARCH", "solve_descent", "max_weight_descents", "solve_descents"]

_HOVER_CLASSES = ("a", "b")  # within the gyro range
#: The reference table's descents keep |omega_3| this far (rad/s) below the gyro limit omega_max:
#: the NMPC's rate penalty (eq. 11, gamma (1 + tanh(k_p (omega - omega_max))) / 2, k_p = 50 s/rad)
#: is gamma / 2 with a slope of 25000 per rad/s *at* omega_max, where a descent limited by the gyro
#: would put its reference and on which the NMPC's Newton-GMRES was measured not to converge; 0.1 rad/s
#: below it the penalty is gamma e^-10 (0.05 for gamma = 1000). It costs a little acceleration:
#: (0, 1, 1, 1) on the 4.36 rad/s vehicle descends at 3.88 instead of 3.72 m/s^2.
TABLE_GYRO_MARGIN_RADPS = 0.1
#: The reference table's descent search: a 25 x 25 attitude grid refined to 1e-6 rad (0.8 ms a node
#: on a loaded 2-core machine against 2.1 ms for 49 x 49 to 1e-9 rad; on 600 random nodes of the
#: grid its a differs from the finer search's by 0.0016 m/s^2 at the 99th percentile, 0.009 at most)
TABLE_SEARCH = {"grid_points": 25, "zoom_to_rad": 1e-6, "gyro_margin_radps": TABLE_GYRO_MARGIN_RADPS}
_SCAN_POINTS = 40  # grid over (0, a_max] that finds the feasible interval before the bisection


@dataclass(frozen=True)
class Descent:
    """The gentlest descending equilibrium of one fault pattern.

    ``acceleration_mps2`` is a (downward, m/s^2; 0 when the pattern can hover);
    ``equilibrium`` its attitude, body rates (rad/s) and thrusts (N), solved at gravity g - a.
    """

    acceleration_mps2: float
    equilibrium: Equilibrium

    def touchdown_speed_mps(self, height_m: float) -> float:
        """Vertical speed (m/s) after descending ``height_m`` from rest at this acceleration."""
        return math.sqrt(2.0 * self.acceleration_mps2 * height_m)


def solve_descent(effectiveness, vehicle: Vehicle, tolerance_mps2: float = 0.005, **options) -> Descent | None:
    """The smallest constant downward acceleration a (m/s^2) with an equilibrium within the bounds.

    ``options`` go to :class:`EquilibriumSolver`. Returns a = 0 with the hover equilibrium when
    one exists in the gyro range, None when no a in [0, g - sum(m_i) u_min / M] has one (for
    example two adjacent rotors lost: their pair's torque cannot be balanced at any thrust).
    """
    m = check_effectiveness(effectiveness)
    g = vehicle.gravity_mps2

    def at(a: float) -> Equilibrium | None:
        lighter = dataclasses.replace(vehicle, gravity_mps2=g - a)
        eq = EquilibriumSolver(lighter, **options).solve(m)
        return eq if eq.class_letter in _HOVER_CLASSES else None

    hover = at(0.0)
    if hover is not None:
        return Descent(0.0, hover)
    a_max = g - float(m.sum()) * vehicle.thrust_min_n / vehicle.mass_kg - tolerance_mps2
    # the feasible accelerations form an interval below a_max (near a_max the thrust floor breaks the
    # torque balance too): find its first grid point, then bisect below it
    lo, hi, best = 0.0, None, None
    for k in range(1, _SCAN_POINTS + 1):
        a = a_max * k / _SCAN_POINTS
        best = at(a)
        if best is not None:
            hi = a
            break
        lo = a
    if best is None:
        return None
    while hi - lo > tolerance_mps2:
        mid = 0.5 * (lo + hi)
        eq = at(mid)
        if eq is None:
            lo = mid
        else:
            hi, best = mid, eq
    return Descent(hi, best)


def max_weight_descents(patterns, vehicle: Vehicle, *, tilt_limit_rad: float = TILT_LIMIT_RAD, grid_points: int = 49,
                        gyro_margin_radps: float = 0.0, zoom_to_rad: float = 1e-9):
    """The gentlest descent of many patterns at once, by the compiled maximum-weight search (``descent.c``).

    For each pattern the largest weight W (N) an equilibrium within the thrust, tilt and gyro
    bounds can carry, found directly (no bisection on a): a = g - W / M, clipped at 0 (a
    pattern that can hover has W >= M g). Returns a dict of arrays: ``acceleration_mps2``
    (N,; NaN when no W > sum(m_i) u_min... i.e. no descent), ``roll_rad``, ``pitch_rad``,
    ``yaw_rate_radps`` and ``effective_thrust_n`` (N, 4) of that equilibrium at gravity g - a.
    """
    import ctypes

    import numpy as np

    from .kernels import PROBLEM_LAYOUT, PROBLEM_SIZE, load_kernel, pack

    m = np.ascontiguousarray(np.atleast_2d(np.asarray(patterns, dtype=float)))
    if m.ndim != 2 or m.shape[1] != 4 or not np.all(np.isfinite(m)) or np.any(m < 0):
        raise ValueError(f"patterns must be (N, 4) finite effectiveness values >= 0, got shape {m.shape}")
    ainv = np.linalg.inv(np.array(vehicle.allocation_matrix(), dtype=float))
    if not np.all(ainv[:, 0] > 0):
        raise ValueError("max_weight_descents needs every rotor to carry a positive share of the collective thrust")
    prm = pack(PROBLEM_LAYOUT, PROBLEM_SIZE, weight_n=0.0, allocation_inverse=ainv.ravel(),
               inertia_kgm2=vehicle.inertia_diag, drag=vehicle.drag_diag, beta=0.0, tolerance_n=0.0,
               effective_min_n=0.0, effective_max_n=0.0, radius_weight=0.0, gravity_mps2=vehicle.gravity_mps2)
    bounds = np.ascontiguousarray(np.hstack((m * vehicle.thrust_min_n, m * vehicle.thrust_max_n)))
    out = np.empty((m.shape[0], 4))
    lib = load_kernel("descent")
    dbl = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
    fn = lib.des_max_weight_batch
    fn.argtypes = [dbl, ctypes.c_int, dbl, ctypes.c_double, ctypes.c_double, ctypes.c_int, ctypes.c_double, dbl]
    fn.restype = None
    limit = float(vehicle.gyro_limit_radps) - float(gyro_margin_radps)
    if not limit > 0.0:
        raise ValueError(f"gyro_margin_radps must leave a positive rate bound, got {gyro_margin_radps}")
    fn(prm, m.shape[0], bounds, limit, float(tilt_limit_rad), int(grid_points), float(zoom_to_rad), out)
    weight, phi, theta, s = out.T
    g = vehicle.gravity_mps2
    floor = m.sum(axis=1) * vehicle.thrust_min_n  # below this the rotors cannot push less
    with np.errstate(invalid="ignore"):
        margin = np.where(np.isfinite(weight) & (weight > floor), g - weight / vehicle.mass_kg, np.nan)
    a = np.maximum(0.0, margin)
    sp, cp, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    n = np.stack((-st, sp * ct, cp * ct), axis=1)
    jn = n * np.asarray(vehicle.inertia_diag)
    b = np.column_stack((vehicle.mass_kg * (g - np.nan_to_num(a)) / n[:, 2],
                         s[:, None] * n * np.asarray(vehicle.drag_diag) + (s * s)[:, None] * np.cross(n, jn)))
    f = np.clip(b @ ainv.T, bounds[:, :4], bounds[:, 4:])
    return {"acceleration_mps2": a, "margin_mps2": margin, "roll_rad": phi, "pitch_rad": theta, "yaw_rate_radps": s,
            "effective_thrust_n": f}


def _descent_chunk(args):
    patterns, vehicle, options = args
    return max_weight_descents(patterns, vehicle, **options)


def solve_descents(patterns, vehicle: Vehicle, *, workers: int = 2, **options) -> dict:
    """:func:`max_weight_descents` (with ``options``) of many patterns on ``workers`` processes (1: in-process)."""
    import multiprocessing

    import numpy as np

    patterns = np.asarray(patterns, dtype=float).reshape(-1, 4)
    workers = max(1, min(int(workers or 1), len(patterns) // 64 or 1))
    if workers == 1:
        return max_weight_descents(patterns, vehicle, **options)
    max_weight_descents(patterns[:1], vehicle, **options)  # compile the kernel once, before the workers load it
    ctx = multiprocessing.get_context("fork") if "fork" in multiprocessing.get_all_start_methods() else None
    pool_cls = ctx.Pool if ctx is not None else multiprocessing.Pool
    chunks = np.array_split(patterns, 4 * workers)
    with pool_cls(workers) as pool:
        parts = pool.map(_descent_chunk, [(c, vehicle, options) for c in chunks])
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
