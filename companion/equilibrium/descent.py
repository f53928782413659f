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

from .solver import Equilibrium, EquilibriumSolver, check_effectiveness

__all__ = ["Descent", "solve_descent"]

_HOVER_CLASSES = ("a", "b")  # within the gyro range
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
