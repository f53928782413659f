"""When the rotor-loss manoeuvre starts (companion.modes.manoeuvre): on one rotor read lost, by its m_hat or
by the diagnosis' fast evidence, with the others healthy; never on a partial fault or two weak rotors."""

import numpy as np
import pytest

from companion.modes.manoeuvre import LOSS_START, LOSS_START_SAMPLES, RotorLossManoeuvre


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


@pytest.mark.parametrize("m_hat, readings, started", [
    ((0.03, 1.0, 1.0, 1.0), (0, 0, 0, 0), 1),  # m_hat below the threshold
    ((1.0, 0.4, 1.0, 1.0), (0, LOSS_START_SAMPLES, 0, 0), 2),  # m_hat still falling, the fast evidence complete
    ((0.4, 1.0, 1.0, 1.0), (LOSS_START_SAMPLES - 1, 0, 0, 0), None),  # one sample short
    ((0.4, 1.0, 0.5, 1.0), (LOSS_START_SAMPLES, 0, 0, 0), None),  # another rotor weak: not a single loss
    ((0.03, 1.0, 1.0, 1.0), (0, 0, LOSS_START_SAMPLES, 0), None),  # two rotors read lost
    ((0.1, 1.0, 1.0, 1.0), (0, 0, 0, 0), None),  # the paper's deepest partial fault
])
def test_the_manoeuvre_starts_on_one_rotor_read_lost_by_m_hat_or_by_its_fast_evidence(m_hat, readings, started):
    assert LOSS_START < 0.1
    manoeuvre = _manoeuvre()
    assert manoeuvre.start(1.0, X, m_hat, (0.0, 0.0, 1.0), readings) == started
    assert manoeuvre.count == (0 if started is None else 1)
    assert [len(t.starts) for r, t in sorted(manoeuvre.trackers.items())] == [int(r == started) for r in (1, 2, 3, 4)]
