"""benchmarks/fault_bound.py: the optimal-control bound on Fig. 4's second fault is one."""

import fault_bound
import numpy as np
import pytest

from companion import model
from sim.scenario import load_scenario


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    return fault_bound.lagged_fig4(0.03, tmp_path_factory.mktemp("bound")).vehicle


def test_the_start_is_the_static_hover_before_the_fault(vehicle):
    f = fault_bound.hover_thrusts(vehicle, fault_bound.BEFORE)
    x = np.concatenate([model.hover_state((0.0, 0.0, 1.0)), f])
    derivative = model.actuated_state_derivative(x, f, fault_bound.BEFORE, vehicle)
    np.testing.assert_allclose(derivative, 0.0, atol=1e-9)
    assert load_scenario("fig4").vehicle.motor_time_constant_s == 0.0 and vehicle.motor_time_constant_s == 0.03


def test_the_bound_is_below_what_holding_the_old_thrusts_flies_and_grows_with_the_window(vehicle):
    """Holding the pre-fault thrusts is one feasible policy: the least peak cannot exceed its peak."""
    f = fault_bound.hover_thrusts(vehicle, fault_bound.BEFORE)
    x = np.concatenate([model.hover_state((0.0, 0.0, 1.0)), f])
    held = 0.0
    for _ in range(30):
        x = model.actuated_rk4_step(x, f, fault_bound.AFTER, fault_bound.PERIOD_S, vehicle)
        held = max(held, float(np.linalg.norm(x[model.POSITION] - [0.0, 0.0, 1.0])))
    # at the samples alone a 0.02 s window can be flown at 0: the thrusts' lag curve crosses back
    short = fault_bound.least_peak_m(vehicle, 0.1)["least_peak_m"]
    longer = fault_bound.least_peak_m(vehicle, 0.15)["least_peak_m"]
    assert 0.0 < short <= longer + 1e-9 and longer < held
