"""The rotor-loss tracker's desaturation: commands beyond the thrust range are moved along the live
rotors' thrust-only direction (roll and pitch torques kept), not clipped rotor by rotor."""

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.rotor_loss.plan import diagonal_partner
from companion.rotor_loss.tracker import desaturated, thrust_direction

VEHICLE = load_vehicle()
ROLL_PITCH = np.asarray(VEHICLE.torque_map())[:2]
LO, HI = VEHICLE.thrust_min_n, VEHICLE.thrust_max_n


@pytest.mark.parametrize("lost", [1, 2, 3, 4])
def test_the_thrust_direction_moves_the_lost_rotors_neighbours_equally_and_no_torque(lost):
    d = thrust_direction(VEHICLE, lost)
    np.testing.assert_allclose(ROLL_PITCH @ d, 0.0, atol=1e-15)
    assert np.linalg.norm(d) == pytest.approx(1.0) and d.sum() > 0
    assert d[lost - 1] == 0.0 and d[diagonal_partner(VEHICLE, lost) - 1] == 0.0  # exact: never a shift of 1e-17
    neighbours = [j for j in range(4) if d[j] != 0.0]
    assert len(neighbours) == 2 and d[neighbours[0]] == pytest.approx(d[neighbours[1]])


def test_a_rotor_over_its_range_is_brought_back_with_the_torques_kept():
    d = thrust_direction(VEHICLE, 1)
    u = np.array([LO, 0.5, 8.0, HI + 0.9])
    out = desaturated(u, d, LO, HI)
    assert out[3] == pytest.approx(HI) and np.all(out >= LO) and np.all(out <= HI)
    np.testing.assert_allclose(ROLL_PITCH @ out, ROLL_PITCH @ u, atol=1e-12)  # what clipping rotor 4 alone would lose
    assert out.sum() == pytest.approx(u.sum() - 1.8)  # the thrust is what gives way
    clipped = np.clip(u, LO, HI)
    assert np.abs(ROLL_PITCH @ (clipped - u)).max() > 0.05


def test_commands_within_the_range_are_unchanged_and_an_impossible_one_stays_in_range():
    d = thrust_direction(VEHICLE, 1)
    u = np.array([LO, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(desaturated(u, d, LO, HI), u)
    # rotor 3 below its range and rotor 4 above it: no shift along d fits both
    out = desaturated(np.array([LO, 2.0, LO - 1.0, HI + 1.0]), d, LO, HI)
    assert np.all(np.isfinite(out)) and np.all(out >= LO) and np.all(out <= HI)
