"""The degraded mode: flown when the NMPC has no accepted solution.

The command is the LQR about the current equilibrium (:class:`companion.equilibrium_lqr.EquilibriumLqr`),
designed before it is needed (:meth:`DegradedMode.prepare`, each cycle), or the NMPC's plan where
there is no stabilising gain. During an emergency descent the LQR is linearised at gravity g - a,
where the descent is an equilibrium (:meth:`DegradedMode.follow_descent`).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from ..config import Vehicle
from ..equilibrium_lqr import EquilibriumLqr
from ..nmpc import NmpcParameters

__all__ = ["DegradedMode"]

log = logging.getLogger(__name__)

# the gain is designed again at most this often while a fault develops (s)
_LQR_FOLLOW_S = 0.05
# the LQR designed again for a descent when the table's a moves this far (m/s^2) from the one it balances
_DESCENT_LQR_STEP_MPS2 = 0.25


class DegradedMode:
    """The degraded mode's state: the LQR in use and what it has flown since engagement.

    Attributes:
        active: flying the LQR now (the NMPC has no accepted solution).
        cycles, episodes: cycles flown degraded and episodes started, since the controller was built.
        designs: LQR gains designed, since the controller was built.
    """

    def __init__(self, vehicle: Vehicle):
        self.vehicle = vehicle
        self.lqr = EquilibriumLqr(vehicle)
        self._descent_mps2 = 0.0  # the descent the current LQR is linearised for (0: none)
        self._designed_at_s = -math.inf
        self._point: tuple | None = None  # the LQR's design point, and its m_hat and omega_de as floats (read each cycle)
        self._point_floats: tuple[list[float], list[float]] = ([], [])
        self.active = False
        self.cycles = 0
        self.episodes = 0
        self.designs = 0

    def reset(self) -> None:
        """On engagement: the hover's LQR, designed afresh (a flight does not depend on the previous one)."""
        self.lqr.forget()
        self._descent_mps2 = 0.0
        self._designed_at_s = -math.inf
        self.active = False

    def follow_descent(self, descent_mps2: float) -> None:
        """An LQR for a descent at ``descent_mps2`` (m/s^2, down) once it is more than
        _DESCENT_LQR_STEP_MPS2 from the one the current LQR is linearised for."""
        if abs(descent_mps2 - self._descent_mps2) > _DESCENT_LQR_STEP_MPS2:
            self._use(descent_mps2)

    def use_hover(self) -> None:
        """The hover's LQR again (a descent ended), designed afresh."""
        self._use(0.0)

    def _use(self, descent_mps2: float) -> None:
        self.lqr.forget(self.vehicle.gravity_mps2 - descent_mps2 if descent_mps2 > 0.0 else None)
        self._descent_mps2 = descent_mps2
        self._designed_at_s = -math.inf

    def prepare(self, t_s: float, params: NmpcParameters) -> None:
        """Keep the LQR designed for the current equilibrium, before it is needed: a design (~0.6 ms)
        when m_hat has moved by 0.2 or omega_de by 0.5 rad/s from its point (a fault, not m_hat's
        noise: the gain tolerates that), at most every _LQR_FOLLOW_S, inside the cycle's budget
        (the NMPC gets what is left)."""
        point = self.lqr.design_point
        if point is None:
            due = True
        else:
            # plain floats on 4 + 3 numbers, written out: numpy calls or generators cost more than the comparison
            if point is not self._point:  # a new design: its point as floats, once
                self._point, self._point_floats = point, (point[0].tolist(), point[1].tolist())
            (m0, m1, m2, m3), (w0, w1, w2) = self._point_floats
            (e0, e1, e2, e3), (r0, r1, r2) = params.effectiveness, params.rate_ref_radps
            dm = max(abs(m0 - e0), abs(m1 - e1), abs(m2 - e2), abs(m3 - e3))
            dw = max(abs(w0 - r0), abs(w1 - r1), abs(w2 - r2))
            due = (dm > 0.2 or dw > 0.5) and t_s - self._designed_at_s >= _LQR_FOLLOW_S
        if due:
            self.lqr.design(params.effectiveness, params.rate_ref_radps, params.thrust_ref_n, params.mass_kg)
            self._designed_at_s = t_s
            self.designs += 1

    def command(self, t_s: float, x, params: NmpcParameters, plan) -> np.ndarray:
        """The LQR's thrusts (4, N) for the 13-state ``x`` and the parameters' position and velocity
        references; ``plan`` (the NMPC's) if there is no stabilising gain there."""
        if not self.active:
            self.active = True
            self.episodes += 1
            log.warning("t=%.3f s: no NMPC solution: degraded mode, LQR about the equilibrium", t_s)
        self.cycles += 1
        if self.lqr.gain is None:
            return plan
        return self.lqr.command(x, params.position_ref_m, params.velocity_ref_mps)

    def end(self, t_s: float) -> None:
        """The NMPC's solution was accepted again."""
        if self.active:
            self.active = False
            log.warning("t=%.3f s: NMPC solution accepted again: degraded mode ended (%d degraded cycles in all)", t_s, self.cycles)
