"""A complete single-rotor loss at once in noisy hover (sim/scenarios/rotor_loss_1.yaml: the 2000 deg/s
Clover, rotor 1 -> 0 at 1 s, 8 s), in one process.

What holds today: the vehicle stays airborne to the end of the run, spinning at the relaxed hover's
yaw rate, with every body rate in the gyro's range. What does not: the bar of a flown loss (max
position error after the fault <= 0.3 m, RMS <= 2 cm over the last 2 s). The NMPC has no accepted
solution most of the time after the fault (its re-initialisation does not converge while the
diagonal partner's thrust sits at u_min), and the degraded-mode LQR drifts ~2 m during the spin-up.
That test is a strict xfail: it fails the suite the day the bar is met, to be turned into a plain test.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion import model
from companion.ftc import FaultTolerantController
from sim.runner import run_scenario
from sim.scenario import load_scenario

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def flight():
    scenario = load_scenario("rotor_loss_1")
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    run = run_scenario(scenario, controller)
    t, x = run.time_s, run.state
    error = np.linalg.norm(x[:, model.POSITION] - run.target_position_m, axis=1)
    rate = x[:, model.RATE]
    after, last = t >= scenario.faults[0].time_s, t >= t[-1] - 2.0
    return {
        "scenario": scenario,
        "run": run,
        "controller": controller,
        "max_error_m": float(error[after].max()),
        "rms_last_2s_m": float(np.sqrt(np.mean(error[last] ** 2))),
        "max_rate_radps": float(np.abs(rate).max()),
        "steady_yaw_rate_radps": float(rate[last, 2].mean()),
    }


def test_a_lost_rotor_is_survived_spinning_in_the_gyro_range(flight):
    scenario, run = flight["scenario"], flight["run"]
    assert not run.diverged and run.time_s[-1] == pytest.approx(scenario.duration_s, abs=0.01)
    assert flight["max_rate_radps"] < scenario.vehicle.gyro_limit_radps
    # the relaxed hover of rotor 1 lost spins at +6.9 rad/s (cw rotors 3 and 4 carry the weight)
    assert flight["steady_yaw_rate_radps"] == pytest.approx(6.9, abs=0.2)
    assert [e.rotor for e in run.fault_events][:1] == [1]
    assert flight["max_error_m"] < 3.0  # measured 2.09 m: airborne, not held


@pytest.mark.xfail(
    strict=True,
    reason="measured: max error 2.09 m, RMS over the last 2 s 0.11 m (the NMPC re-initialisation fails at the u_min-bound optimum)",
)
def test_a_lost_rotor_is_flown_to_the_bar(flight):
    assert flight["max_error_m"] <= 0.3
    assert flight["rms_last_2s_m"] <= 0.02
