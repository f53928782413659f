"""Real actuators: motors that lag their commands, and a vehicle heavier or lighter than configured.

The plant's lag and mass are its own (``plant.vehicle_overrides``); the controller flies on
the vehicle's configured values, so these tests measure both the lag model and the
in-flight mass estimate.
"""

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from companion import model
from companion.config import ConfigError, load_vehicle
from companion.ftc import FaultTolerantController
from sim.metrics import run_metrics
from sim.runner import run_scenario
from sim.scenario import load_scenario

HOVER = """schema: scenario
version: 1
name: hover_{tag}
duration_s: {duration}
seed: 3
vehicle_overrides: {{motor_time_constant_s: {lag}}}
plant: {{vehicle_overrides: {{mass_kg: {mass}}}}}
initial: {{position_m: [0.0, 0.0, 1.0]}}
sensors: {{enabled: true}}
"""


def test_lagged_thrust_is_the_exact_solution_of_the_rotor_speed_lag_and_its_interval_mean():
    tau, dt = 0.03, 0.005
    f0, u = np.array([1.0, 2.0, 3.0, 4.0]), np.array([4.0, 1.0, 3.0, 0.5])
    # the rotor's speed lags (dOmega/dt = (Omega_cmd - Omega) / tau) and its thrust is k Omega^2
    sol = solve_ivp(lambda t, f: 2.0 * (np.sqrt(f * u) - f) / tau, (0.0, dt), f0, rtol=1e-12, atol=1e-12, dense_output=True)
    np.testing.assert_allclose(model.lagged_thrust(f0, u, dt, tau), sol.y[:, -1], atol=1e-9)
    ts = np.linspace(0.0, dt, 2001)
    mean = np.trapezoid(sol.sol(ts), ts, axis=1) / dt
    np.testing.assert_allclose(model.mean_lagged_thrust(f0, u, dt, tau), mean, atol=1e-8)
    np.testing.assert_array_equal(model.lagged_thrust(f0, u, dt, 0.0), u)  # no lag: the command


def test_a_command_that_arrives_late_is_averaged_from_its_arrival():
    tau, dt, delay = 0.03, 0.005, 0.0018
    f0, before, u = np.array([1.0, 2.0, 3.0, 4.0]), np.array([2.0, 2.0, 2.0, 2.0]), np.array([4.0, 1.0, 3.0, 0.5])

    def rhs(t, f):
        return 2.0 * (np.sqrt(f * (before if t < delay else u)) - f) / tau

    sol = solve_ivp(rhs, (0.0, dt), f0, rtol=1e-12, atol=1e-12, dense_output=True, max_step=1e-5)
    ts = np.linspace(0.0, dt, 5001)
    mean, end = model.mean_delayed_thrust(f0, before, u, dt, delay, tau)
    np.testing.assert_allclose(mean, np.trapezoid(sol.sol(ts), ts, axis=1) / dt, atol=1e-6)
    np.testing.assert_allclose(end, sol.y[:, -1], atol=1e-9)
    # no lag: the zero-order hold of each command for its share of the interval
    np.testing.assert_allclose(model.mean_delayed_thrust(f0, before, u, dt, delay, 0.0)[0], (delay * before + (dt - delay) * u) / dt)
    # no delay: mean_lagged_thrust; a delay past the interval: the command before it throughout
    np.testing.assert_allclose(model.mean_delayed_thrust(f0, before, u, dt, 0.0, tau)[0], model.mean_lagged_thrust(f0, u, dt, tau))
    np.testing.assert_allclose(model.mean_delayed_thrust(f0, before, u, dt, 1.0, tau)[0], model.mean_lagged_thrust(f0, before, dt, tau))


@pytest.mark.truth("analytic", "a zero delay gives the undelayed flight bit for bit; the delayed command acts exactly until its time")
def test_an_in_process_command_delay_leaves_the_previous_command_acting_until_it():
    """``run_scenario(..., command_delay=...)``: a zero delay is the flight without one, bit for bit;
    a 3 ms delay changes the flight, which holds its position."""
    scenario = dataclasses.replace(load_scenario("hover_healthy_noisy"), duration_s=2.0)
    runs = [run_scenario(scenario, FaultTolerantController.build("no-des", progress=False), command_delay=delay)
            for delay in (None, lambda t: 0.0, lambda t: 0.003)]
    np.testing.assert_array_equal(runs[0].state, runs[1].state)
    assert np.abs(runs[2].state - runs[0].state).max() > 1e-6
    assert np.linalg.norm(runs[2].state[:, :3] - runs[2].target_position_m, axis=1).max() < 0.005


def test_actuated_model_drives_the_body_by_the_rotor_thrusts_not_the_command():
    vehicle = dataclasses.replace(load_vehicle(), motor_time_constant_s=0.04)
    x = np.concatenate([model.hover_state(), np.full(4, vehicle.hover_thrust_n)])
    command = np.array([9.0, 9.0, 0.5, 0.5])
    xdot = model.actuated_state_derivative(x, command, np.ones(4), vehicle)
    np.testing.assert_allclose(xdot[: model.STATE_SIZE], 0.0, atol=1e-12)  # still hovering on f
    # the rotor's speed lags its command: df/dt = 2 (sqrt(f u) - f) / tau, thrust f = k Omega^2
    f = vehicle.hover_thrust_n
    np.testing.assert_allclose(xdot[model.THRUST], 2.0 * (np.sqrt(f * command) - f) / 0.04)
    with pytest.raises(ValueError, match="motor_time_constant_s"):
        model.actuated_state_derivative(x, command, np.ones(4), load_vehicle())


def test_vehicle_lag_and_plant_overrides_are_validated(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text(HOVER.format(tag="bad", duration=1.0, lag=-0.01, mass=0.817))
    with pytest.raises(ConfigError, match="motor_time_constant_s"):
        load_scenario(path)
    path.write_text(HOVER.format(tag="bad", duration=1.0, lag=0.02, mass=0.817).replace("mass_kg", "mass_g"))
    with pytest.raises(ConfigError, match="'mass_g': not a vehicle key"):
        load_scenario(path)


@pytest.mark.slow
@pytest.mark.parametrize("lag_s", [0.02, 0.05])
@pytest.mark.parametrize("mass_scale", [0.9, 1.1])
@pytest.mark.truth("regression", "no false alarm with a lag and a wrong mass, on the project's own model")
def test_noisy_hover_with_lag_and_wrong_mass_raises_no_fault(lag_s, mass_scale, tmp_path):
    """A minute of noisy hover: the mass error is estimated, not reported as rotor faults."""
    nominal = load_vehicle().mass_kg
    path = tmp_path / "hover.yaml"
    path.write_text(HOVER.format(tag="mm", duration=60.0, lag=lag_s, mass=round(nominal * mass_scale, 4)))
    scenario = load_scenario(path)
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    run = run_scenario(scenario, controller)
    m = run_metrics(run)
    assert not m["diverged"]
    assert m["false_alarms"] == [] and m["fault_events"] == []
    assert controller.diagnosis.mass_kg == pytest.approx(nominal * mass_scale, rel=0.02)
    assert max(m["rmse_m"].values()) < 1e-3, m["rmse_m"]
    # no bias left: the last 10 s of m_hat centre on 1 (its noise is a few per cent)
    assert np.all(np.abs(np.median(run.effectiveness_hat[-2000:], axis=0) - 1.0) < 0.01)


@pytest.mark.slow
@pytest.mark.truth("regression", "Fig. 4 with a known 30 ms lag, on the project's own model")
def test_fig4_with_a_30ms_lag_known_to_the_controller_is_flown():
    """Noisy Fig. 4 on motors lagging 30 ms (README "Real actuators")."""
    scenario = load_scenario("fig4_lag30")
    run = run_scenario(scenario, FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False))
    m = run_metrics(run)
    assert not m["diverged"]
    first, second = m["faults"]
    assert first["max_position_error_m"] < 0.01
    assert second["max_position_error_m"] < 0.05  # measured 16 mm: above the paper's 1 cm
    assert max(m["rmse_m"].values()) < 6e-3, m["rmse_m"]  # measured 2.0 / 1.7 / 0.6 mm
    assert math.isclose(second["steady_yaw_rate_radps"], -3.53, rel_tol=0.05)  # Table IV's -3.53
    assert m["false_alarms"] == []


def _fly_mismatched(name, plant_lag_s=None):
    scenario = load_scenario(name)
    if plant_lag_s is not None:
        from companion.config import override_vehicle

        plant = override_vehicle(scenario.plant_vehicle, {"motor_time_constant_s": plant_lag_s}, "test")
        scenario = dataclasses.replace(scenario, plant_vehicle=plant)
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    run = run_scenario(scenario, controller)
    return run_metrics(run), controller


@pytest.mark.slow
@pytest.mark.truth("regression", "Fig. 4 with a 50 ms lag, on the project's own model")
def test_fig4_with_a_50ms_lag_is_flown_through_the_degraded_mode():
    """The second fault's transient defeats the NMPC for a few dozen cycles; the LQR holds the vehicle meanwhile."""
    m, controller = _fly_mismatched("fig4_lag50")
    assert not m["diverged"]
    assert 0 < controller.degraded_cycles < 200 and not controller.degraded  # measured 10, and handed back
    first, second = m["faults"]
    assert first["max_position_error_m"] < 0.005  # measured 2.1 mm
    assert second["max_position_error_m"] < 0.15  # measured 53 mm (96 mm while the horizon grew back at the paper's alpha)
    assert math.isclose(second["steady_yaw_rate_radps"], -3.53, rel_tol=0.05)  # Table IV's -3.53


@pytest.mark.slow
@pytest.mark.truth("regression", "a plant lag the controller underestimates, on the project's own model")
def test_a_lag_50_percent_slower_than_believed_is_flown():
    m, _ = _fly_mismatched("fig4_lag30", plant_lag_s=0.045)
    assert not m["diverged"]
    assert max(f["max_position_error_m"] for f in m["faults"]) < 0.1  # measured 1.0 / 73 mm
    assert math.isclose(m["faults"][1]["steady_yaw_rate_radps"], -3.53, rel_tol=0.05)
