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


UP = [f for f in YAW_DRAG_FACTORS if f >= 1.0]
DOWN = [f for f in YAW_DRAG_FACTORS if f < 1.0][::-1]


@pytest.mark.parametrize("up, down, n_up, n_down", [
    # a faster spin with more drag is another branch: the family ends (and a slower one with less)
    ([6.9, 6.0, 5.3, 11.6, 4.2, 3.9, 3.5, 3.2], [7.8, 8.9, 10.2, 12.0], 3, 4),
    ([6.9, 6.0, None, None, 4.2, 3.9, 3.5, 3.2], [7.8, 6.5, 10.2, 12.0], 2, 1),  # no solution that slow, twice
    ([6.9, 6.0, 5.3, 4.8, 4.2, 3.9, 3.5, 3.2], [7.8, 8.9, None, None], len(UP), 2),  # none that fast, twice
])
def test_the_family_ends_where_the_continuation_leaves_its_branch(up, down, n_up, n_down, monkeypatch, tmp_path):
    """Continued from the plan's end to more yaw drag, then from it to less; ordered by yaw drag."""
    monkeypatch.setenv("FTC_CACHE_DIR", str(tmp_path))
    consumed = n_up + (2 if None in up else 1)  # the stub's calls going up: to the branch's end, or two failures
    monkeypatch.setattr(relaxed_hover, "_solve", _solver(up[:consumed] + down))
    vehicle = load_vehicle()
    family = relaxed_hovers(vehicle, 1, _spinning(6.9), np.full(4, vehicle.hover_thrust_n))
    assert [round(float(x[model.RATE][2]), 1) for _, x, _ in family] == down[:n_down][::-1] + up[:n_up]
    factors = DOWN[:n_down][::-1] + UP[:n_up]
    assert [d for d, _, _ in family] == pytest.approx([f * vehicle.drag_diag[2] for f in factors])


def test_without_the_first_relaxed_hover_there_is_no_family(monkeypatch, tmp_path):
    monkeypatch.setenv("FTC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(relaxed_hover, "_solve", _solver([None]))
    vehicle = load_vehicle()
    with pytest.raises(RuntimeError, match="Infeasible"):
        relaxed_hovers(vehicle, 1, _spinning(6.9), np.full(4, vehicle.hover_thrust_n))


def test_one_failed_solve_skips_its_yaw_drag_and_the_family_goes_on(monkeypatch, tmp_path):
    """IPOPT can fail from the last member where the next drag's solve succeeds (rotor 1: 1.15 x d_3 failed, 1.3 solved)."""
    monkeypatch.setenv("FTC_CACHE_DIR", str(tmp_path))
    up = [6.9, 6.0, None, 4.8, 4.2, 3.9, 3.5, 3.2]
    monkeypatch.setattr(relaxed_hover, "_solve", _solver(up + [7.8, 8.9, 10.2, 12.0]))
    vehicle = load_vehicle()
    family = relaxed_hovers(vehicle, 1, _spinning(6.9), np.full(4, vehicle.hover_thrust_n))
    spins = [round(float(x[model.RATE][2]), 1) for _, x, _ in family]
    assert spins == [12.0, 10.2, 8.9, 7.8, 6.9, 6.0, 4.8, 4.2, 3.9, 3.5, 3.2]
    factors = [f for f in YAW_DRAG_FACTORS if f != UP[2]]
    assert [d for d, _, _ in family] == pytest.approx([f * vehicle.drag_diag[2] for f in factors])
