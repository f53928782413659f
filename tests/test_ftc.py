"""The integrated controller of Fig. 2 on the paper's fault sequence (Sec. IV-B).

A shortened Fig. 4 scenario keeps the suite fast: rotor 1 loses 40 % at 1 s, the adjacent
rotor 3 loses 90 % at 4 s, 8 s in all (the paper: 3 s, 10 s, 20 s; the full run is
'python -m sim scenario fig4 --compare' and benchmarks/scenario.py). Noise-free, the
plant saturating thrust to [u_min, u_max], real diagnosis (no true effectiveness given).
The bounds here are the paper's requirements on the short flight; the README's own figures
of the full scenario are asserted in bands in tests/test_acceptance.py.
"""

import dataclasses

import numpy as np
import pytest

from companion.config import load_controller
from companion.ftc import FaultTolerantController
from firmware_bridge.samples import AttitudeSample, ImuSample, MeasurementError, PositionSample
from sim.metrics import run_metrics
from sim.plant import Fault
from sim.runner import run_scenario
from sim.scenario import load_scenario

SHORT_FIG4 = dict(duration_s=8.0, faults=(Fault(1.0, 1, 0.6), Fault(4.0, 3, 0.1)))


@pytest.fixture(scope="module")
def scenario():
    return dataclasses.replace(load_scenario("fig4"), name="fig4-short", **SHORT_FIG4)


@pytest.fixture(scope="module")
def flights(scenario):
    out = {}
    for variant in ("proposed", "no-des", "no-des-no-penalty"):
        run = run_scenario(scenario, FaultTolerantController.build(variant, progress=False))
        out[variant] = (run, run_metrics(run))
    return out


@pytest.mark.truth("paper", "Sec. IV-B, Table IV: RMSE <= 2 mm, max error < 1 cm after each fault, the gyro limit kept")
def test_proposed_controller_meets_the_paper_figures(flights, scenario):
    run, m = flights["proposed"]
    assert not m["diverged"]
    for axis in "xyz":
        assert m["rmse_m"][axis] <= 2e-3, m["rmse_m"]
    first, second = m["faults"]
    assert first["max_position_error_m"] < 0.01 and second["max_position_error_m"] < 0.01
    assert max(m["max_abs_rate_radps"]) <= scenario.vehicle.gyro_limit_radps + 0.05
    assert m["time_above_rate_limit_s"] <= 0.05
    # (a): no yaw needed after the 40 % fault; (b): spin within 5 % of the optimal equilibrium's
    assert first["equilibrium_class"] == "a" and abs(first["steady_yaw_rate_radps"]) < 0.05
    assert second["equilibrium_class"] == "b"
    assert second["steady_yaw_rate_radps"] == pytest.approx(second["equilibrium_yaw_rate_radps"], rel=0.05)
    # diagnosis: within +-0.05 of the truth within 0.3 s, no false fault before the first one
    assert first["diagnosis_delay_s"] is not None and first["diagnosis_delay_s"] <= 0.3
    assert second["diagnosis_delay_s"] is not None and second["diagnosis_delay_s"] <= 0.3
    assert m["false_alarms"] == []
    assert [e.rotor for e in run.fault_events] == [1, 3]
    # commands always finite and within the motor range
    v = scenario.vehicle
    assert np.all(np.isfinite(run.thrust_n))
    assert np.all((run.thrust_n >= v.thrust_min_n) & (run.thrust_n <= v.thrust_max_n))


@pytest.mark.truth("paper", "Fig. 5: the fixed hover reference yaws needlessly and spins faster")
def test_fixed_hover_reference_yaws_needlessly_and_spins_faster(flights):
    _, proposed = flights["proposed"]
    _, fixed = flights["no-des"]
    assert abs(fixed["faults"][0]["steady_yaw_rate_radps"]) > 0.1  # paper: needless yaw after the first fault
    assert abs(fixed["faults"][1]["steady_yaw_rate_radps"]) > abs(proposed["faults"][1]["steady_yaw_rate_radps"]) + 0.1


@pytest.mark.truth("paper", "Fig. 5: the penalty (eq. 11) keeps the gyro limit that the controller without it exceeds")
def test_without_the_penalty_the_rate_limit_is_violated_where_the_proposed_keeps_it(flights):
    _, proposed = flights["proposed"]
    _, no_penalty = flights["no-des-no-penalty"]
    assert no_penalty["time_above_rate_limit_s"] > 1.0
    assert proposed["time_above_rate_limit_s"] < 0.05


def test_non_finite_telemetry_raises_a_named_error_and_keeps_the_controller_usable():
    ctrl = FaultTolerantController.build("no-des", progress=False)
    ctrl.engage(np.array([0.0, 0.0, 1.0]))
    q = np.array([1.0, 0, 0, 0])
    imu = ImuSample(0.0, np.array([0, 0, 9.81]), np.zeros(3))
    att = AttitudeSample(0.0, q, np.zeros(3))
    pos = PositionSample(0.0, np.array([0.0, 0.0, 1.0]), np.zeros(3))
    u0 = ctrl.update(imu, att, pos)
    with pytest.raises(MeasurementError, match="position is not finite"):
        ctrl.update(ImuSample(0.005, imu.specific_force_mps2, imu.rate_radps), att,
                    PositionSample(0.005, np.array([0.0, np.nan, 1.0]), np.zeros(3)))
    imu1 = ImuSample(0.005, imu.specific_force_mps2, imu.rate_radps)
    u1 = ctrl.update(imu1, att, PositionSample(0.005, pos.position_m, np.zeros(3)))
    assert np.all(np.isfinite(u0)) and np.all(np.isfinite(u1))
    np.testing.assert_allclose(u1, ctrl.vehicle.hover_thrust_n, atol=0.05)


def test_update_before_engage_is_refused():
    ctrl = FaultTolerantController.build("no-des", progress=False)
    with pytest.raises(RuntimeError, match="before engage"):
        ctrl.update(None, None, None)


@pytest.mark.slow
@pytest.mark.truth("regression", "no false alarm in a noisy hover on the project's own model")
def test_no_false_alarm_in_a_minute_of_noisy_healthy_hover():
    scenario = load_scenario("hover_healthy_noisy")
    assert scenario.duration_s == 60.0 and scenario.sensors.enabled
    run = run_scenario(scenario, FaultTolerantController.build("proposed", progress=False))
    m = run_metrics(run)
    assert not m["diverged"]
    assert run.fault_events == ()
    assert np.max(np.abs(run.effectiveness_hat - 1.0)) < load_controller().diagnosis.fault_threshold
    for axis in "xyz":
        assert m["rmse_m"][axis] < 2e-3
    assert np.all(np.isfinite(run.residual))


@pytest.mark.truth("regression", "the budget's plumbing, not a flight figure")
def test_cycle_budget_defaults_to_the_solver_fraction_and_the_simulator_turns_it_off(scenario):
    ctrl = FaultTolerantController.build("no-des", progress=False)
    assert ctrl.cycle_budget_s == pytest.approx(0.6 * load_controller().sampling_period_s)
    with pytest.raises(ValueError, match="cycle_budget_s"):
        ctrl.cycle_budget_s = float("nan")
    short = dataclasses.replace(scenario, duration_s=0.05, faults=())
    seen = []
    update = ctrl.update
    ctrl.update = lambda *a: (seen.append(ctrl.cycle_budget_s), update(*a))[1]
    run_scenario(short, ctrl)
    run_scenario(short, ctrl, wall_clock_budget=True)
    assert set(seen[: len(seen) // 2]) == {0.0} and set(seen[len(seen) // 2 :]) == {ctrl.cycle_budget_s}
    assert ctrl.cycle_budget_s == pytest.approx(0.003)  # restored


def _fly_cycles(name, until_s):
    """Fly ``name`` in process through FaultTolerantController.cycle (noise-free sensors at 200 Hz) until
    ``until_s``; the controller and every (thrust, report) pair."""
    from companion.controller import CycleInputs
    from sim.plant import Plant
    from sim.sensors import SensorModel

    sc = load_scenario(name)
    plant = Plant(sc.vehicle, faults=sc.faults)
    plant.reset(0.0, sc.initial_state)
    sensors = SensorModel(dataclasses.replace(sc.sensors, enabled=False))
    ctrl = FaultTolerantController.build("proposed", vehicle=sc.vehicle, progress=False)
    ctrl.cycle_budget_s = 0.0
    ctrl.engage(sc.initial_state[:3])
    out = []
    for k in range(round(until_s / 0.005)):
        t, x = 0.005 * k, plant.state
        imu = sensors.imu(t, x, plant.specific_force_mps2)
        u, report = ctrl.cycle(imu, sensors.attitude(t, x), sensors.position(t, x), CycleInputs())
        out.append((u, report))
        plant.step(u, 0.005)
    return ctrl, out


def test_each_cycle_reports_mode_m_hat_equilibrium_solver_health_and_the_fault_once():
    from companion.controller import FaultDiagnosed, Mode

    ctrl, cycles = _fly_cycles("single_fault", 1.6)
    reports = [r for _, r in cycles]
    last = reports[-1]
    np.testing.assert_array_equal(last.m_hat, ctrl.last.effectiveness)
    assert last.equilibrium == ctrl.last.class_letter != "-" and last.mass_kg == ctrl.diagnosis.mass_kg
    assert last.solver.active and last.solver.accepted and last.solver.residual == ctrl.last.residual
    assert {r.mode for r in reports} == {Mode.NMPC} and last.rotor_thrust_n is None  # no motor lag in this scenario
    events = [e for r in reports for e in r.events]
    assert events == [FaultDiagnosed(e.time_s, e.rotor, e.effectiveness) for e in ctrl.diagnosis.events]
    assert [e.rotor for e in events] == [1] and 1.0 < events[0].time_s < 1.6
    # the event is in the report of the cycle that diagnosed it, and in no other
    (at,) = [r.time_s for r in reports if r.events]
    assert at == pytest.approx(events[0].time_s)


def test_the_degraded_modes_lqr_is_designed_after_the_command_not_in_the_nmpcs_budget():
    """A fault's first samples move m_hat, which makes the degraded mode's LQR due (a Riccati equation,
    0.5-4 ms); it is designed in after_command, once the command has left, so it costs the NMPC's update
    nothing in the cycles that need it most. A caller that never calls after_command still gets it, at
    the start of the next update."""
    from companion.controller import CycleInputs
    from sim.plant import Plant
    from sim.sensors import SensorModel

    sc = load_scenario("single_fault")  # rotor 1 at 0.6 from 1 s
    sensors = SensorModel(dataclasses.replace(sc.sensors, enabled=False))
    for call_after in (True, False):
        plant = Plant(sc.vehicle, faults=sc.faults)
        plant.reset(0.0, sc.initial_state)
        ctrl = FaultTolerantController.build("proposed", vehicle=sc.vehicle, progress=False)
        ctrl.cycle_budget_s = 0.0
        ctrl.engage(sc.initial_state[:3])
        in_cycle = after = 0
        for k in range(round(1.4 / 0.005)):
            t, x = 0.005 * k, plant.state
            before = ctrl.degraded_mode.designs
            u, report = ctrl.cycle(sensors.imu(t, x, plant.specific_force_mps2), sensors.attitude(t, x),
                                   sensors.position(t, x), CycleInputs())
            assert report.solver.accepted
            in_cycle += ctrl.degraded_mode.designs - before
            if call_after:
                before = ctrl.degraded_mode.designs
                ctrl.after_command()
                after += ctrl.degraded_mode.designs - before
            plant.step(u, 0.005)
        m_designed = ctrl.degraded_mode.lqr.design_point[0]
        # the LQR follows the fault either way (designed again once m_hat moves 0.2 from its point: measured 0.79)
        assert m_designed[0] < 0.81 and np.all(m_designed[1:] > 0.95), m_designed
        if call_after:
            assert in_cycle == 0 and after >= 2, (in_cycle, after)  # the engagement's and the fault's
        else:
            assert in_cycle >= 2


def test_the_motors_cut_is_reported_once_with_the_mode_from_then_on():
    from companion.controller import Mode, MotorsCut

    ctrl, cycles = _fly_cycles("no_equilibrium_front_pair", 1.4)
    reports = [r for _, r in cycles]
    cuts = [e for r in reports for e in r.events if isinstance(e, MotorsCut)]
    assert cuts == [MotorsCut(ctrl.motors_cut_s)] and 1.05 < ctrl.motors_cut_s < 1.2
    after = [r for r in reports if r.time_s >= ctrl.motors_cut_s]
    assert after and all(r.mode is Mode.MOTORS_CUT and r.motors_cut_s == ctrl.motors_cut_s for r in after)
    assert all(r.mode is not Mode.MOTORS_CUT for r in reports if r.time_s < ctrl.motors_cut_s)
