"""A rotor lost completely, with a hover in the gyro's range: the planned manoeuvre into the relaxed
hover (:mod:`companion.rotor_loss`), flown instead of the NMPC (whose continuation solver cannot find
the spin-up from hover) by its time-varying LQR and then the LQR of the final relaxed hover.

It starts once one rotor's m_hat is below :data:`LOSS_START` and every other one above
:data:`LOSS_OTHERS` (the paper's partial faults reach 0.1), and ends when that rotor's m_hat is back
above :data:`LOSS_END` or another one has lost thrust for :data:`LOSS_OTHERS_CONFIRM_S` (a second
fault: the NMPC restarts from the measured state).

Another rotor's loss is judged in thrust, not in m_hat alone: its m_hat below LOSS_OTHERS *and* the
thrust it misses, (1 - m_hat) u, above what a rotor at the hover thrust misses at LOSS_OTHERS,
(1 - LOSS_OTHERS) times the hover thrust per rotor. The diagnosis fits each rotor's thrust, so m_hat
is that thrust over the command and its error grows as 1 / u: the diagonal partner of the lost rotor
rests at u_min in the relaxed hover (0.14 N on the Clover, 1/14 of the hover thrust), where an
unmodelled torque of 0.01 N m reads as its m_hat falling to 0.2. On RotorPy's air at twice the
vehicle's coefficients it read 0.17 at 5.4 s, ended the manoeuvre and started a second one. A rotor
at u_min is also one the relaxed hover does not use (its LQR has no row for a rotor on a bound), so
whatever its m_hat, the manoeuvre's commands are the same.
"""

from __future__ import annotations

import logging

import numpy as np

from firmware_bridge.samples import float_list

from .. import model
from ..rotor_loss.tracker import TransitionTracker

__all__ = ["LOSS_END", "LOSS_OTHERS", "LOSS_OTHERS_CONFIRM_S", "LOSS_START", "RotorLossManoeuvre"]

log = logging.getLogger(__name__)

LOSS_START = 0.05
LOSS_END = 0.3
LOSS_OTHERS = 0.6
LOSS_OTHERS_CONFIRM_S = 0.1


class RotorLossManoeuvre:
    """The manoeuvre's state machine.

    Args:
        trackers: rotor (1..4) -> the tracker of its planned loss manoeuvre (none: never flown).
        hover_thrust_n: one rotor's thrust in the healthy hover (N): the scale of a lost thrust.

    Attributes:
        flown: the tracker being flown (None: none).
        count: manoeuvres started since engagement.
    """

    def __init__(self, trackers: dict[int, TransitionTracker], hover_thrust_n: float):
        if not hover_thrust_n > 0:
            raise ValueError(f"hover_thrust_n must be > 0, got {hover_thrust_n}")
        self.trackers = trackers
        self._lost_thrust_n = (1.0 - LOSS_OTHERS) * hover_thrust_n
        self.flown: TransitionTracker | None = None
        self.count = 0
        self._others_low_since_s: float | None = None  # since when another rotor reads as having lost its thrust

    def reset(self) -> None:
        """On engagement: none flown."""
        self.flown = None
        self.count = 0

    def continues(self, t_s: float, m_hat, thrust_n) -> bool:
        """The manoeuvre being flown goes on for ``m_hat`` read with the rotors commanded ``thrust_n``
        (4, N: what acted over the diagnosis' interval); False: it has ended (now or before)."""
        if self.flown is None:
            return False
        # plain floats on four numbers (every cycle of the manoeuvre): numpy's scalars cost more than the test
        m, u = float_list(m_hat), float_list(thrust_n)
        rotor = self.flown.transition.rotor
        lost = [m[j] < LOSS_OTHERS and (1.0 - m[j]) * u[j] > self._lost_thrust_n for j in range(4) if j != rotor - 1]
        if m[rotor - 1] <= LOSS_END and not any(lost):
            self._others_low_since_s = None
            return True
        # another rotor's loss ends it only when it persists: a healthy rotor's m_hat dips for a few
        # cycles while the vehicle tumbles into the relaxed hover
        if m[rotor - 1] <= LOSS_END:
            if self._others_low_since_s is None:
                self._others_low_since_s = t_s
            if t_s - self._others_low_since_s < LOSS_OTHERS_CONFIRM_S:
                return True
        self._others_low_since_s = None
        log.warning("t=%.3f s: rotor-loss manoeuvre ended: m_hat %s", t_s, np.round(m, 3).tolist())
        self.flown = None
        return False

    def start(self, t_s: float, x, m_hat, hold_position_m) -> int | None:
        """Start the manoeuvre when m_hat reads one rotor lost (and it has a plan), from the measured
        state ``x`` about ``hold_position_m`` (inertial, m); the rotor (1..4), None: not started."""
        m = np.asarray(m_hat, dtype=float)
        if min(m.tolist()) >= LOSS_START:  # every cycle without a lost rotor: no numpy on four numbers
            return None
        low = np.flatnonzero(m < LOSS_START)
        if low.size != 1 or np.any(np.delete(m, low[0]) < LOSS_OTHERS) or int(low[0]) + 1 not in self.trackers:
            return None
        rotor = int(low[0]) + 1
        tracker = self.trackers[rotor]
        offset = tracker.start(t_s, x[: model.STATE_SIZE], hold_position_m)
        self.flown = tracker
        self._others_low_since_s = None
        self.count += 1
        log.warning("t=%.3f s: rotor %d lost: planned manoeuvre into the relaxed hover (plan time %.3f s)", t_s, rotor, offset)
        return rotor

    def command(self, t_s: float, x) -> np.ndarray:
        """The flown manoeuvre's thrusts (4, N) for the measured state ``x`` (with the lag model's thrusts)."""
        return self.flown.command(t_s, x)
