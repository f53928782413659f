"""Complete rotor losses at once in noisy hover on the 2000 deg/s Clover (relaxed hovers in the gyro's
range), in one process: the bar of a flown loss is a max position error after the fault <= 0.3 m and
an RMS <= 2 cm over the last 2 s, every body rate in the gyro's range.

* Both rotors of a diagonal pair lost (sim/scenarios/diagonal_pair_loss.yaml): the level spin at
  k M g / d3 = 7.05 rad/s is flown to the bar. It needs the dead rotors' m_hat near 0: while the
  diagnosis clipped each sample's thrust ratio at 0 (one-sidedly), their m_hat read 0.08 .. 0.18 on
  average (up to 1.16) and the references they select moved every cycle (measured 0.23 m, RMS 0.16 m).
* One rotor lost (sim/scenarios/rotor_loss_N.yaml): the planned manoeuvre (companion/rotor_loss/)
  flies it to the bar's max error. The RMS bar cannot be met: with the diagonal partner at
  u_min = 0.141 N, the relaxed hover of least circle has its spin axis 0.135 rad off body z and
  the centre of mass circles at g tan(0.135) / 6.94^2 = 2.76 cm about the hold point (the
  equilibrium solver's least radius); the flights sit on that circle (RMS 2.79-2.80 cm).
"""

from __future__ import annotations

import dataclasses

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


@pytest.mark.truth("analytic", "a lost diagonal pair spins level at k m g / d3 (eq. 8 with two rotors)")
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
    assert f["controller"].nmpc.unsolved_count <= 20  # measured 0 degraded cycles of 1400


@pytest.mark.parametrize("rotor", [1, 2, 3, 4])
@pytest.mark.truth("regression", "the least-circle bar computed by the project's own planner")
def test_a_lost_rotor_is_flown_to_the_bar_s_max_error_on_the_least_circle(rotor):
    f = fly(f"rotor_loss_{rotor}")
    scenario, run, controller = f["scenario"], f["run"], f["controller"]
    assert not run.diverged and run.time_s[-1] == pytest.approx(scenario.duration_s, abs=0.01)
    assert [e.rotor for e in run.fault_events][:1] == [rotor]
    assert controller.manoeuvres == 1 and controller.manoeuvre is not None  # still flown at the end
    assert f["max_error_m"] <= 0.3  # measured 0.170-0.180 m
    assert f["max_rate_radps"] < 0.5 * scenario.vehicle.gyro_limit_radps  # measured 13.8-14.1 rad/s
    # the relaxed hover: ccw rotors 1, 2 lost spin at +6.9 rad/s, cw rotors 3, 4 at -6.9
    assert f["steady_yaw_rate_radps"] == pytest.approx(6.94 if rotor in (1, 2) else -6.94, abs=0.1)
    least_circle = 0.0276  # m, the equilibrium solver's least radius (tests/test_rotor_loss_plan.py)
    assert least_circle - 0.002 <= f["rms_last_2s_m"] <= least_circle + 0.003  # measured 0.0279-0.0280 m


@pytest.mark.truth("regression", "a weak rotor flown by the NMPC, on the project's own model")
def test_a_weak_rotor_that_is_not_lost_is_flown_by_the_nmpc():
    scenario = load_scenario("rotor_loss_1")
    weak = dataclasses.replace(scenario, faults=(dataclasses.replace(scenario.faults[0], effectiveness=0.3),), duration_s=4.0)
    controller = FaultTolerantController.build("proposed", vehicle=weak.vehicle, progress=False)
    run = run_scenario(weak, controller)
    f = hold_figures(run)
    assert controller.manoeuvres == 0
    assert f["flown"] and f["max_error_m"] < 0.1


@pytest.mark.truth("regression", "a lost rotor over MAVLink, on the project's own model")
def test_a_lost_rotor_is_flown_over_mavlink_and_announced(tmp_path):
    from pymavlink import mavutil

    from sim.sitl import fly_sitl

    m = fly_sitl("rotor_loss_1", tmp_path, echo=lambda *_: None, timeout_s=120.0)
    assert not m["diverged"] and m["sitl"]["autopilot"]["lockstep_timeouts"] == 0
    assert m["faults"][0]["max_position_error_m"] <= 0.3  # measured 0.206 m
    log = mavutil.mavlink_connection(str(tmp_path / "companion.tlog"))
    texts = []
    while (msg := log.recv_match(type="STATUSTEXT")) is not None:
        texts.append((msg.severity, msg.text))
    assert (mavutil.mavlink.MAV_SEVERITY_CRITICAL, "FTC ROTOR 1 LOST: SPIN-UP MANOEUVRE") in texts


@pytest.mark.parametrize("name", ["adjacent_weak_13", "adjacent_weak_31"])
@pytest.mark.truth("regression", "the bar computed by the project's own planner")
def test_weak_adjacent_pairs_hit_at_once_are_flown_to_the_bar_once_they_have_climbed_back(name):
    f = fly(name)  # 14 s: with a 1 % weight margin the climb back from the sag takes seconds
    scenario, run = f["scenario"], f["run"]
    assert not run.diverged and run.time_s[-1] == pytest.approx(scenario.duration_s, abs=0.01)
    assert f["max_error_m"] <= 0.3  # measured 0.225 / 0.255 m
    assert f["rms_last_2s_m"] <= 0.02  # measured 2.1 / 2.9 mm
    assert f["max_rate_radps"] < scenario.vehicle.gyro_limit_radps  # 3.56 rad/s against 4.36
