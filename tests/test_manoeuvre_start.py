"""When the rotor-loss manoeuvre starts (companion.modes.manoeuvre): on one rotor read lost with the others
healthy; never on the paper's deepest partial fault, beside a weak rotor, or with two rotors read lost."""

import numpy as np
import pytest

from companion.modes.manoeuvre import LOSS_OTHERS, LOSS_START, RotorLossManoeuvre


class _Tracker:
    """Stands in for a TransitionTracker: records its start."""

    def __init__(self):
        self.starts = []

    def start(self, t_s, x, hold_position_m):
        self.starts.append(t_s)
        return 0.02


def _manoeuvre():
    return RotorLossManoeuvre({rotor: _Tracker() for rotor in (1, 2, 3, 4)})


X = np.zeros(13)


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
