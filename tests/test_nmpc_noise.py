"""C/GMRES NMPC under gyro noise: the start at a noisy state and the update safeguard."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion import model
from companion.config import load_controller, load_solver
from companion.ftc import FaultTolerantController
from companion.nmpc import NmpcController, NmpcParameters
from sim.plant import Plant
from sim.runner import run_scenario
from sim.scenario import load_scenario

# ADIS16448 class gyro (sim.sensors defaults): 0.000339 rad/s/sqrt(Hz) sampled at 200 Hz
GYRO_SIGMA_RADPS = 0.000339198 * np.sqrt(200.0)
PERIOD_S = 0.005


@pytest.mark.parametrize("reference_z_m", [1.0, 0.0])
@pytest.mark.parametrize("rate_radps", [0.005, 0.02, 0.1])
def test_reset_at_a_body_rate_off_the_reference_converges_inside_the_bounds(
    nmpc, vehicle, controller_config, rate_radps, reference_z_m
):
    # The zero-horizon start is on the thrust bounds for any of these rates (|u - u_ref| ~ 2e3 N
    # per rad/s); the initial horizon's solution is not, and the reset must find it, also
    # 1 m away from the position reference (which then enters through the reference filter).
    params = NmpcParameters.hover(vehicle, controller_config, (0.0, 0.0, reference_z_m))
    x = model.hover_state((0.0, 0.0, 1.0))
    x[6:9] = rate_radps * np.array([1.0, -1.0, 0.5])
    u = nmpc.reset(0.0, x, params)
    assert not nmpc.last.unsolved
    assert nmpc.last.residual < 1e-6
    # small rates need small corrections: well inside (u_min, u_max), none saturated
    margin = 0.5 * (vehicle.thrust_max_n - vehicle.thrust_min_n) * 0.5
    assert np.all(np.abs(u - vehicle.hover_thrust_n) < margin)


def test_hover_with_realistic_gyro_noise_keeps_the_residual_bounded(nmpc, vehicle, controller_config):
    rng = np.random.default_rng(3)
    params = NmpcParameters.hover(vehicle, controller_config, (0.0, 0.0, 1.0))
    plant = Plant(vehicle, 1000.0)
    plant.reset(0.0, model.hover_state((0.0, 0.0, 1.0)))
    residuals = []
    for k in range(200):  # 1 s
        x = plant.state.copy()
        x[6:9] += rng.normal(0.0, GYRO_SIGMA_RADPS, 3)
        u = nmpc.reset(0.0, x, params) if k == 0 else nmpc.update(k * PERIOD_S, x, params)
        assert np.all(np.isfinite(u)) and np.all(u >= vehicle.thrust_min_n) and np.all(u <= vehicle.thrust_max_n)
        assert not nmpc.last.unsolved and nmpc.last.recovery == ""
        residuals.append(nmpc.last.residual)
        plant.step(u, PERIOD_S)
    # measured: median 0.13, max 0.55 over 2 s (seed 3); noise-free hover: 1e-5
    assert np.max(residuals) < 2.0
    assert np.max(np.abs(plant.state[6:9])) < 0.1


def _saturated_solution(nmpc, vehicle):
    """The current horizon with every thrust 0.01 % above u_min: far from the KKT point."""
    u, x, lmd = nmpc.solution()
    ubar = 0.5 * (vehicle.thrust_max_n + vehicle.thrust_min_n)
    half = 0.5 * (vehicle.thrust_max_n - vehicle.thrust_min_n)
    u[:, 0:4] = vehicle.thrust_min_n * 1.0001
    u[:, 4:8] = np.sqrt(half**2 - (u[:, 0:4] - ubar) ** 2)
    u[:, 8:12] = np.asarray(nmpc.controller.weights.dummy) / (2.0 * u[:, 4:8])
    return u, x, lmd


def _update_from_a_saturated_solution(nmpc, vehicle, controller_config):
    """A hover solved for 10 ms, its solution then thrown onto u_min, and the update at 15 ms from there:
    the update's thrusts, the horizon before it, the hover state and the parameters."""
    params = NmpcParameters.hover(vehicle, controller_config)
    x = model.hover_state()
    nmpc.reset(0.0, x, params)
    for t in (0.005, 0.01):
        nmpc.update(t, x, params)
    horizon_before = nmpc.last.horizon_s
    nmpc._c.set_solution(*_saturated_solution(nmpc, vehicle))
    return nmpc.update(0.015, x, params), horizon_before, x, params


@pytest.mark.parametrize("corrector_iterations, expected", [(10, "corrector"), (0, "re-initialised")])
def test_an_update_far_from_the_solution_is_rejected_and_replaced(
    nmpc_build, vehicle, controller_config, solver_config, corrector_iterations, expected
):
    # the correction off: it would bring this update back before the bound rejects it (next test)
    solver = dataclasses.replace(solver_config, corrector_iterations=corrector_iterations, correction_residual=0.0)
    nmpc = NmpcController(nmpc_build, vehicle, controller_config, solver)
    u, horizon_before, x, params = _update_from_a_saturated_solution(nmpc, vehicle, controller_config)
    info = nmpc.last
    assert info.recovery == expected and not info.unsolved and info.status == "ok"
    assert info.residual < 1e-4  # the corrector / reset converges at the hover state
    np.testing.assert_allclose(u, vehicle.hover_thrust_n, atol=1e-3)
    if expected == "re-initialised":  # the horizon restarts at T0 from (t, x)
        assert info.horizon_s == pytest.approx(solver.horizon_initial_s)
    else:
        assert info.horizon_s > horizon_before
    nmpc.update(0.02, x, params)
    assert nmpc.last.recovery == "" and nmpc.last.residual < 1e-3


def test_a_drifted_update_is_newton_corrected_from_its_own_result_before_the_bound_rejects_it(
    nmpc_build, vehicle, controller_config, solver_config
):
    """The solution thrown onto u_min (as above): the continuation step from it ends with ||F|| above
    correction_residual, and correction_iterations Newton iterations from that result bring it within
    the bound, so it is accepted as "corrected" (not rejected: the horizon keeps growing), and the
    next update continues from it."""
    assert 0.0 < solver_config.correction_residual < solver_config.residual_bound
    nmpc = NmpcController(nmpc_build, vehicle, controller_config, solver_config)
    u, horizon_before, x, params = _update_from_a_saturated_solution(nmpc, vehicle, controller_config)
    info = nmpc.last
    assert info.recovery == "corrected" and not info.unsolved and info.status == "ok"
    assert info.residual < solver_config.correction_residual and info.horizon_s > horizon_before
    assert nmpc.correction_count == 1 and nmpc.recovery_count == 0
    np.testing.assert_allclose(u, vehicle.hover_thrust_n, atol=1e-2)
    nmpc.update(0.02, x, params)
    assert nmpc.last.recovery == "" and nmpc.last.residual < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("change, within", [({}, True), ({"parameter_motor_lag_fraction": 0.0}, True),
                                            ({"horizon_regrowth_per_s": 2.0}, False)],
                         ids=["packaged", "unfiltered", "regrowth at alpha"])
@pytest.mark.truth("regression", "a severe fault's onset flown with a 30 ms motor lag in the model")
def test_with_a_motor_lag_the_second_faults_onset_is_flown_on_a_horizon_that_grows_back_quickly(change, within):
    """fig4_lag30 at seed 1 (noise; rotor 3 -> 10 % at 10 s, the lag in the model). The continuation does
    not follow the fault's onset: the update is rejected and the solver re-initialised on the short
    initial horizon. Grown back at horizon_regrowth_per_s, no update goes unsolved and the vehicle stays
    within 22 mm after the fault, with m_hat and the references low-passed or not (measured 18.7 and
    16.5 mm); grown back at the paper's alpha of 2 /s, the short horizon lasts through the transient
    (measured 26.9 mm)."""
    scenario = dataclasses.replace(load_scenario("fig4_lag30"), seed=1)
    solver = dataclasses.replace(load_solver(), **change)
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, solver=solver, progress=False)
    run = run_scenario(scenario, controller)
    after = run.time_s >= 10.0
    error = float(np.linalg.norm(run.state[after, 0:3] - run.target_position_m, axis=1).max())
    assert not run.diverged and controller.nmpc.recovery_count > 0
    assert (controller.nmpc.unsolved_count == 0 and error < 0.022) == within, (controller.nmpc.unsolved_count, error)


@pytest.mark.slow
@pytest.mark.truth("regression", "a restart in flight at body rates the initial horizon cannot solve")
def test_a_restart_in_flight_that_the_initial_horizon_cannot_solve_begins_on_a_longer_one():
    """With a 30 ms motor lag in the model, Newton on the 0.03 s initial horizon from the thrust reference
    converges for body rates up to about 0.5 rad/s and ends above the residual bound at 0.7-1.5 rad/s
    (measured ||F|| 1.4e3-8.8e3; a second fault's onset reaches 0.7, and its 10 updates on the plan put
    a RotorPy flight 42 mm off). A restart in flight then begins once more on three times that horizon,
    which converges there; an engagement keeps the initial horizon. The reference rows (Python) follow
    the horizon the C solver began on."""
    vehicle = load_scenario("fig4_lag30").vehicle
    controller = load_controller()
    nmpc = NmpcController.build(vehicle, controller)
    nmpc.set_cycle_budget(0.0)  # the horizon's logic, not the machine's speed: a loaded machine cut the solve
    params = NmpcParameters.hover(vehicle, controller)
    initial = nmpc.solver.horizon_initial_s
    for rate in (0.7, 1.0, 1.5):
        x = np.concatenate([model.hover_state((0.0, 0.0, 1.0)), np.full(4, vehicle.hover_thrust_n)])
        x[model.RATE] = (-rate, rate, -0.2)
        nmpc.reset(0.0, x, params)
        assert nmpc.last.unsolved and nmpc.last.horizon_s == pytest.approx(initial), rate
        nmpc.reset(0.0, x, params, resumed=True)
        assert not nmpc.last.unsolved and nmpc.last.residual < 1e-6, (rate, nmpc.last)
        assert nmpc.last.horizon_s == pytest.approx(3 * initial), rate
        assert nmpc.horizon_s(0.0) == pytest.approx(3 * initial), rate
        nmpc.update(0.005, x, params)
        assert nmpc.horizon_s(0.005) == pytest.approx(nmpc.last.horizon_s, rel=1e-12), (rate, nmpc.last)
