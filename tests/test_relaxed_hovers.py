"""The relaxed hovers held after a rotor loss for more yaw drag than the model's (companion.rotor_loss.relaxed_hover):
the family is continued from the plan's end as far as it stays on that branch of solutions."""

import numpy as np
import pytest

from companion import model
from companion.config import load_vehicle
from companion.rotor_loss import relaxed_hover
from companion.rotor_loss.relaxed_hover import YAW_DRAG_FACTORS, relaxed_hovers


def _spinning(spin_radps):
    x = model.hover_state((0.0, 0.0, 1.0))
    x[model.RATE] = (0.0, 0.0, spin_radps)
    return x


def _solver(spins):
    """Stands in for IPOPT: each call's relaxed hover spins at the next of ``spins`` (None: no solution)."""
    calls = iter(spins)

    def solve(vehicle, m, rotor, partner, state_guess, thrust_guess):
        spin = next(calls)
        if spin is None:
            raise RuntimeError("Infeasible_Problem_Detected")
        return _spinning(spin), np.asarray(thrust_guess, dtype=float)

    return solve


@pytest.mark.parametrize("spins, members", [
    ([6.9, 6.0, 5.3, 11.6, 4.2, 3.9, 3.5, 3.2], 3),  # a faster spin with more drag is another branch: the family ends
    ([6.9, 6.0, None, 4.8, 4.2, 3.9, 3.5, 3.2], 2),  # no solution that slow
    ([6.9, 6.0, 5.3, 4.8, 4.2, 3.9, 3.5, 3.2], len(YAW_DRAG_FACTORS)),
])
def test_the_family_ends_where_the_continuation_leaves_its_branch(spins, members, monkeypatch, tmp_path):
    monkeypatch.setenv("FTC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(relaxed_hover, "_solve", _solver(spins))
    vehicle = load_vehicle()
    family = relaxed_hovers(vehicle, 1, _spinning(6.9), np.full(4, vehicle.hover_thrust_n))
    assert [round(float(x[model.RATE][2]), 1) for _, x, _ in family] == spins[:members]
    assert [d for d, _, _ in family] == pytest.approx([f * vehicle.drag_diag[2] for f in YAW_DRAG_FACTORS[:members]])


def test_without_the_first_relaxed_hover_there_is_no_family(monkeypatch, tmp_path):
    monkeypatch.setenv("FTC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(relaxed_hover, "_solve", _solver([None]))
    vehicle = load_vehicle()
    with pytest.raises(RuntimeError, match="Infeasible"):
        relaxed_hovers(vehicle, 1, _spinning(6.9), np.full(4, vehicle.hover_thrust_n))
