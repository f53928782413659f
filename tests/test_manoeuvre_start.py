"""When the rotor-loss manoeuvre starts and ends (companion.modes.manoeuvre): it starts on one rotor read lost
with the others healthy, never on the paper's deepest partial fault, beside a weak rotor, or with two rotors
read lost; it ends on a second rotor's lost thrust, not on the m_hat of a rotor resting at u_min."""

import numpy as np
import pytest

from companion.modes.manoeuvre import LOSS_OTHERS, LOSS_OTHERS_CONFIRM_S, LOSS_START, RotorLossManoeuvre


class _Transition:
    def __init__(self, rotor):
        self.rotor = rotor


class _Tracker:
    """Stands in for a TransitionTracker: records its start."""

    def __init__(self, rotor):
        self.starts = []
        self.transition = _Transition(rotor)

    def start(self, t_s, x, hold_position_m):
        self.starts.append(t_s)
        return 0.02


def _manoeuvre():
    return RotorLossManoeuvre({rotor: _Tracker(rotor) for rotor in (1, 2, 3, 4)}, HOVER_N)


X = np.zeros(13)
HOVER_N = 2.0


@pytest.mark.parametrize("m_hat, started", [
    ((0.03, 1.0, 1.0, 1.0), 1),
    ((1.0, 1.0, 1.0, 0.0), 4),
    ((0.03, 1.0, 0.5, 1.0), None),  # another rotor weak: not a single loss
    ((0.03, 1.0, 0.02, 1.0), None),  # two rotors read lost
    ((0.1, 1.0, 1.0, 1.0), None),  # the paper's deepest partial fault
])
def test_the_manoeuvre_starts_on_one_rotor_read_lost_beside_three_healthy_ones(m_hat, started):
    assert LOSS_START < 0.1 and LOSS_OTHERS > 0.5
    manoeuvre = _manoeuvre()
    assert manoeuvre.start(1.0, X, m_hat, (0.0, 0.0, 1.0)) == started
    assert manoeuvre.count == (0 if started is None else 1)
    assert [len(t.starts) for _, t in sorted(manoeuvre.trackers.items())] == [int(r == started) for r in (1, 2, 3, 4)]


def _cycles_flown(manoeuvre, m_hat, thrust_n, seconds, period_s=0.005):
    """Cycles (of ``seconds``) the manoeuvre of rotor 1 goes on with ``m_hat`` read at ``thrust_n``."""
    assert manoeuvre.start(1.0, X, (0.0, 1.0, 1.0, 1.0), (0.0, 0.0, 1.0)) == 1
    cycles = int(round(seconds / period_s))
    return sum(manoeuvre.continues(1.0 + k * period_s, m_hat, thrust_n) for k in range(1, cycles + 1))


def test_a_second_rotors_lost_thrust_ends_the_manoeuvre_once_it_persists():
    confirm = int(round(LOSS_OTHERS_CONFIRM_S / 0.005))
    flown = _cycles_flown(_manoeuvre(), (0.0, 0.2, 1.0, 1.0), (0.14, HOVER_N, 4.0, 4.0), 0.5)
    assert confirm <= flown <= confirm + 1  # ended once the reading has lasted LOSS_OTHERS_CONFIRM_S


@pytest.mark.parametrize("m_hat, thrust_n", [
    ((0.0, 0.2, 1.0, 1.0), (0.14, 0.14, 4.0, 4.0)),  # the diagonal partner at u_min: its m_hat is noise
    ((0.0, 0.2, 1.0, 1.0), (0.14, 0.9, 4.0, 4.0)),  # 0.72 N missing, less than a hover rotor at LOSS_OTHERS
    ((0.0, 0.9, 0.7, 1.0), (0.14, 0.14, 4.0, 4.0)),  # healthy enough
])
def test_a_low_m_hat_of_a_rotor_that_carries_little_thrust_does_not_end_the_manoeuvre(m_hat, thrust_n):
    assert (1.0 - LOSS_OTHERS) * HOVER_N > (1 - 0.2) * 0.9
    assert _cycles_flown(_manoeuvre(), m_hat, thrust_n, 0.5) == 100


def test_the_lost_rotor_read_back_ends_the_manoeuvre_at_once():
    assert _cycles_flown(_manoeuvre(), (0.5, 1.0, 1.0, 1.0), (0.14, 0.14, 4.0, 4.0), 0.5) == 0
