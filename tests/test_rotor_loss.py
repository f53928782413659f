"""Complete rotor losses at once in noisy hover on the 2000 deg/s Clover (relaxed hovers in the gyro's
range), in one process: the bar of a flown loss is a max position error after the fault <= 0.3 m and
an RMS <= 2 cm over the last 2 s, every body rate in the gyro's range.

* Both rotors of a diagonal pair lost (sim/scenarios/diagonal_pair_loss.yaml): the level spin at
  k M g / d3 = 7.05 rad/s is flown to the bar. It needs the dead rotors' m_hat near 0: while the
  diagnosis clipped each sample's thrust ratio at 0 (one-sidedly), their m_hat read 0.08 .. 0.18 on
  average (up to 1.16) and the references they select moved every cycle (measured 0.23 m, RMS 0.16 m).
* One rotor lost (sim/scenarios/rotor_loss_1.yaml): survived, spinning at the relaxed hover's yaw
  rate, but not to the bar. The diagonal partner is then held at u_min, whose torque nothing cancels
  before the spin builds up; the NMPC has no accepted solution most of the time after the fault (its
  re-initialisation does not converge while the measured roll/pitch rates are far from the
  reference's, which that rotor pressed against its bound cannot correct) and the degraded-mode LQR
  drifts ~2 m during the spin-up. That test is a strict xfail: it fails the suite the day the bar is
  met, to be turned into a plain test.
"""

from __future__ import annotations

import pytest

from companion.ftc import FaultTolerantController
from sim.metrics import hold_figures
from sim.runner import run_scenario
from sim.scenario import load_scenario

pytestmark = pytest.mark.slow


def fly(name):
    scenario = load_scenario(name)
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    run = run_scenario(scenario, controller)
    return {"scenario": scenario, "run": run, "controller": controller, **hold_figures(run)}


@pytest.fixture(scope="module")
def flight():
    return fly("rotor_loss_1")


def test_a_lost_diagonal_pair_is_flown_to_the_bar():
    f = fly("diagonal_pair_loss")
    scenario, run = f["scenario"], f["run"]
    assert not run.diverged and run.time_s[-1] == pytest.approx(scenario.duration_s, abs=0.01)
    assert f["max_error_m"] <= 0.1  # measured 0.015 m (benchmarks/fault_envelope.py)
    assert f["rms_last_2s_m"] <= 0.02  # measured 0.0033 m
    assert f["max_rate_radps"] < scenario.vehicle.gyro_limit_radps
    k, d3 = scenario.vehicle.torque_coefficient_m, scenario.vehicle.rotational_drag_nms.z
    level_spin = k * scenario.vehicle.mass_kg * scenario.vehicle.gravity_mps2 / d3
    assert f["steady_yaw_rate_radps"] == pytest.approx(level_spin, rel=0.01)  # cw rotors 3, 4: +7.05 rad/s
    assert f["controller"].nmpc.fallback_count <= 20  # measured 0 degraded cycles of 1400


def test_a_lost_rotor_is_survived_spinning_in_the_gyro_range(flight):
    scenario, run = flight["scenario"], flight["run"]
    assert not run.diverged and run.time_s[-1] == pytest.approx(scenario.duration_s, abs=0.01)
    assert flight["max_rate_radps"] < scenario.vehicle.gyro_limit_radps
    # the relaxed hover of rotor 1 lost spins at +6.9 rad/s (cw rotors 3 and 4 carry the weight)
    assert flight["steady_yaw_rate_radps"] == pytest.approx(6.9, abs=0.2)
    assert [e.rotor for e in run.fault_events][:1] == [1]
    assert flight["max_error_m"] < 3.0  # measured 2.05 m: airborne, not held


@pytest.mark.xfail(
    strict=True,
    reason="measured: max error 2.05 m, RMS over the last 2 s 0.11 m (the spin-up tilts the vehicle; the NMPC has no accepted solution in most cycles)",
)
def test_a_lost_rotor_is_flown_to_the_bar(flight):
    assert flight["max_error_m"] <= 0.3
    assert flight["rms_last_2s_m"] <= 0.02
