"""The disturbance observer (companion/disturbance.py): offset-free control in wind.

Truths: the model's own integration with a known force and torque (analytic convergence time
from the observer's poles), the paper backend with a wind's frame drag of closed form c |w| w, and
RotorPy's multirotor with its aerodynamics (the independent plant), whose 30 ms motor lag the
controller is told (as ``benchmarks/independent_plant.py --controller-lag plant``; an untold 30 ms
lag loses the hover on either backend, observer or not).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion import model
from companion.config import Aerodynamics, ConfigError, load_controller, load_vehicle, override_vehicle
from companion.disturbance import DisturbanceObserver, disturbed_reference, settling_time_s, thrust_per_torque
from companion.ftc import FaultTolerantController
from sim.metrics import run_metrics
from sim.runner import run_scenario
from sim.scenario import load_scenario
from sim.wind import WindSettings

VEHICLE = load_vehicle()
SETTINGS = dataclasses.replace(load_controller().disturbance, enabled=True)  # as packaged; explicit, so these tests do not depend on it
MM = 1e-3


def test_settling_time_is_the_double_pole_s_step_response():
    w = 10.0
    t = settling_time_s(w)
    assert (1.0 + w * t) * np.exp(-w * t) == pytest.approx(0.05, abs=1e-9)
    assert t == pytest.approx(0.4744, abs=1e-3)


def test_config_errors_name_the_key(tmp_path):
    from companion.config import default_path

    text = default_path("controller").read_text().replace("force_bandwidth_radps: 20.0", "force_bandwidth_radps: -1.0")
    path = tmp_path / "controller.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"disturbance\.force_bandwidth_radps"):
        load_controller(path)


def test_zero_force_leaves_the_references_and_the_model_unchanged():
    thrust = (2.0, 2.1, 1.9, 2.0)
    assert disturbed_reference(thrust, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), VEHICLE.mass_kg, VEHICLE.gravity_mps2) == (thrust, 0.0)
    x = model.hover_state((0.0, 0.0, 1.0))
    u, m = np.full(4, 2.0), np.ones(4)
    np.testing.assert_array_equal(model.state_derivative(x, u, m, VEHICLE),
                                  model.state_derivative(x, u, m, VEHICLE, None, np.zeros(3), np.zeros(3)))


def test_a_horizontal_force_tilts_a_still_hover_and_a_vertical_one_scales_its_thrust():
    mg = VEHICLE.mass_kg * VEHICLE.gravity_mps2
    thrust = (mg / 4,) * 4
    up, tilt = disturbed_reference(thrust, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.1 * mg), VEHICLE.mass_kg, VEHICLE.gravity_mps2)
    assert sum(up) == pytest.approx(0.9 * mg) and tilt == 0.0
    side, tilt = disturbed_reference(thrust, 0.0, (0.0, 0.0, 0.0), (0.2 * mg, 0.0, 0.0), VEHICLE.mass_kg, VEHICLE.gravity_mps2)
    assert sum(side) == pytest.approx(mg * np.hypot(1.0, 0.2))
    assert tilt == pytest.approx(0.5 * (1.0 - 1.0 / np.hypot(1.0, 0.2)))
    # a spinning equilibrium keeps its tilt; only the vertical part enters
    spin, tilt = disturbed_reference(thrust, 0.01, (0.0, 0.0, 10.0), (0.2 * mg, 0.0, 0.0), VEHICLE.mass_kg, VEHICLE.gravity_mps2)
    assert spin == pytest.approx(thrust) and tilt == 0.01


def test_a_torque_rebalances_a_still_hovers_thrust_reference_and_leaves_a_spinning_ones():
    """Analytic: for a still hover the commands change by du with T diag(m_hat) du = -tau and sum(m_hat du) = 0;
    a spinning equilibrium keeps the table's thrusts."""
    thrust, m = (2.6, 2.0, 2.0, 2.0), np.array([0.6, 1.0, 1.0, 1.0])
    tau = np.array([0.01, -0.02, 0.003])
    t_map, per_torque = np.array(VEHICLE.torque_map()), thrust_per_torque(VEHICLE)
    g, mass = VEHICLE.gravity_mps2, VEHICLE.mass_kg
    still, tilt = disturbed_reference(thrust, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), mass, g, tau, m, per_torque)
    du = np.array(still) - np.array(thrust)
    np.testing.assert_allclose(t_map @ (m * du), -tau, atol=1e-12)
    assert (m * du).sum() == pytest.approx(0.0, abs=1e-12) and tilt == 0.0
    spin, _ = disturbed_reference(thrust, 0.01, (0.0, 0.0, 3.5), (0.0, 0.0, 0.0), mass, g, tau, m, per_torque)
    assert spin == thrust


@pytest.mark.truth("analytic", "the observer's double pole at -w: a step estimated to 95 % after 4.74 / w")
def test_the_observer_converges_to_a_constant_force_and_torque_within_its_settling_time():
    """The model integrated with a known force (N, inertial) and torque (N m, body), the observer fed
    the true m * u: within 5 % (and 1 % for the discretisation) at the settling time of each channel,
    within 1 % at twice it."""
    force, torque = np.array([0.5, -0.3, 0.2]), np.array([4e-4, -3e-4, 1e-4])
    obs = DisturbanceObserver(VEHICLE, SETTINGS)
    dt, x = 0.005, model.hover_state((0.0, 0.0, 1.0))
    u = np.full(4, VEHICLE.hover_thrust_n)  # level: the force and torque alone move the vehicle
    m = np.array([1.0, 0.9, 1.0, 1.0])
    u = u / m
    t95_f, t95_t = settling_time_s(SETTINGS.force_bandwidth_radps), settling_time_s(SETTINGS.torque_bandwidth_radps)
    seen = {}
    for k in range(2 * int(np.ceil(max(t95_f, t95_t) / dt)) + 3):
        t = k * dt
        est = obs.update(t, x, u, m, VEHICLE.mass_kg)
        seen[k] = (np.array(est.force_n), np.array(est.torque_nm))
        for _ in range(5):
            x = model.rk4_step(x, u, m, dt / 5, VEHICLE, None, force, torque)
    for t95, i, truth in ((t95_f, 0, force), (t95_t, 1, torque)):
        k = int(np.ceil(t95 / dt)) + 1  # the first sample is the observer's start
        assert np.all(np.abs(seen[k][i] - truth) <= 0.06 * np.abs(truth)), (t95, seen[k][i], truth)
        assert np.all(np.abs(seen[2 * k][i] - truth) <= 0.01 * np.abs(truth)), (2 * t95, seen[2 * k][i], truth)


def test_the_estimate_is_clamped_and_held_while_m_hat_moves():
    obs = DisturbanceObserver(VEHICLE, SETTINGS)
    x = model.hover_state()
    u, m = np.full(4, VEHICLE.hover_thrust_n), np.ones(4)
    x[model.VELOCITY] = (0.0, 0.0, 0.0)
    for k in range(400):  # an implausible 100 m/s^2 pull: the velocity keeps growing, the estimate stops at the bound
        x[model.VELOCITY] = (0.5 * k * 0.005 * 100.0, 0.0, 0.0)
        est = obs.update(k * 0.005, x, u, m, VEHICLE.mass_kg)
    assert est.force_n[0] == pytest.approx(obs.force_limit_n(VEHICLE.mass_kg))
    held_force, held_torque = est.force_n, est.torque_nm
    m_fault = np.array([0.6, 1.0, 1.0, 1.0])  # a step of m_hat: a transient, held for hold_s
    for k in range(400, 400 + int(SETTINGS.hold_s / 0.005) - 2):
        est = obs.update(k * 0.005, x, u, m_fault, VEHICLE.mass_kg)
        # held: the torque and the force along the thrust (body z, level here); across it the force learns on
        assert est.held and est.force_n[2] == held_force[2] and est.torque_nm == held_torque
    assert est.force_n[0] < held_force[0]  # the velocity stopped growing: the pull is learnt down from the bound
    for k in range(400, 400 + int(SETTINGS.hold_s / 0.005) - 2):  # the caller's hold freezes everything
        est = obs.update(k * 0.005 + 10.0, x, u, m_fault, VEHICLE.mass_kg, hold=True)
        assert est.held and est.force_n == obs.force_n


@pytest.mark.parametrize(("thrust_fraction", "held"), [(1.0, True), (0.2, False)])
def test_a_step_of_m_hat_is_a_transient_by_the_thrust_it_moves(thrust_fraction, held):
    """A 0.3 step of one rotor's m_hat holds the estimate on a rotor at hover thrust (0.3 of the hover
    thrust moved), not on one at 0.2 of it (0.06: the ratio noise of a rotor near u_min is that large)."""
    obs = DisturbanceObserver(VEHICLE, SETTINGS)
    x = model.hover_state()
    u = np.full(4, VEHICLE.hover_thrust_n)
    u[1] *= thrust_fraction
    for k in range(100):
        est = obs.update(k * 0.005, x, u, np.ones(4), VEHICLE.mass_kg)
    assert not est.held
    est = obs.update(100 * 0.005, x, u, [1.0, 0.7, 1.0, 1.0], VEHICLE.mass_kg)
    assert est.held == held


def test_a_fault_transient_on_a_tilted_vehicle_is_not_learnt_as_a_force():
    """m_hat lagging a fault of rotor 1 (1 -> 0.6) on a vehicle tilted 0.2 rad, its velocity the model's
    own (no external force): the thrust deficit, along the tilted body z axis, has a horizontal share
    that an observer learning the inertial horizontal force through the transient would take up; its
    innovation is along the thrust axis alone, so nothing is learnt while the transient is held."""
    obs = DisturbanceObserver(VEHICLE, SETTINGS)
    x = model.hover_state((0.0, 0.0, 1.0))
    x[model.QUATERNION] = (np.cos(0.1), np.sin(0.1), 0.0, 0.0)  # 0.2 rad about body x, held (no rates)
    u, dt = np.full(4, VEHICLE.hover_thrust_n), 0.005
    m_true, m_hat = np.array([0.6, 1.0, 1.0, 1.0]), np.ones(4)
    held, largest = [], 0.0
    for k in range(120):
        m = m_true if k >= 20 else np.ones(4)  # the fault at 0.1 s; m_hat follows it through a 50 ms low-pass
        if k >= 20:
            m_hat = m_hat + (1.0 - np.exp(-dt / 0.05)) * (m_true - m_hat)
        est = obs.update(k * dt, x, u, m_hat, VEHICLE.mass_kg)
        held.append(est.held)
        largest = max(largest, float(np.max(np.abs(est.force_n))))
        x[model.VELOCITY] += dt * model.state_derivative(x, u, m, VEHICLE)[3:6]
    assert not any(held[1:20]) and all(held[25:])
    # N: what the samples before the transient is detected take up (about (w t)^2 / 2 of it, module
    # docstring; measured 0.014 N at 20 rad/s, 0.0038 N at 10); the deficit is 0.4 x the hover thrust
    # = 0.8 N, 0.16 N of it horizontal, and an observer never held takes up 0.18 N
    assert largest < 0.025


def _fly(scenario, enabled=True, separate=True):
    """``scenario`` flown by the proposed controller; the run and the estimate (t, F (3), tau (3)) per cycle."""
    settings = load_controller()
    settings = dataclasses.replace(settings, disturbance=dataclasses.replace(
        settings.disturbance, enabled=enabled, separate_torque_from_faults=separate))
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, controller=settings, progress=False)
    log = []
    update = controller.update

    def logged(*args):
        u = update(*args)
        d = controller.disturbance.estimate
        log.append((controller.last.time_s, *d.force_n, *d.torque_nm))
        return u

    controller.update = logged
    return run_scenario(scenario, controller), np.array(log)


def _error_m(run):
    return np.linalg.norm(run.state[:, model.POSITION] - run.target_position_m, axis=1)


@pytest.mark.truth("analytic", "the thrust's moment about a centre of mass off the rotors' centre, m g (-r_y, r_x, 0)")
def test_a_centre_of_mass_off_the_rotors_centre_is_estimated_as_a_torque_and_not_reported_as_a_fault():
    """The centre of mass 1 cm ahead of the rotors' centre (a battery pushed forward): in hover the thrust
    pitches the nose down with m g r_x = 0.080 N m, and the front rotors must each give 0.4 N more than the
    rear ones. Told from the faults, the torque is estimated to 1 % from 2 s on, m_hat stays within 0.01
    of 1 and no fault is reported; not told, the diagnosis reads the front rotors at 0.89 and the rear at
    1.14 and reports rotors 1 and 3 (the two front ones) as faulty."""
    base = load_scenario("fig4")
    r = (0.01, 0.0, 0.0)
    scenario = dataclasses.replace(base, duration_s=4.0, faults=(), plant=dataclasses.replace(base.plant, centre_of_mass_offset_m=r))
    torque = (0.0, r[0] * VEHICLE.mass_kg * VEHICLE.gravity_mps2, 0.0)
    run, log = _fly(scenario)
    late = run.time_s >= 2.0
    assert not run.diverged and run.fault_events == ()
    assert np.abs(run.effectiveness_hat[late] - 1.0).max() < 0.01
    np.testing.assert_allclose(log[log[:, 0] >= 2.0, 4:7].mean(axis=0), torque, atol=0.01 * torque[1])
    assert _error_m(run)[late].max() < 1.0 * MM
    run, log = _fly(scenario, separate=False)
    assert sorted(e.rotor for e in run.fault_events) == [1, 3]
    assert np.abs(run.effectiveness_hat[late] - 1.0).max() > 0.1
    assert np.abs(log[:, 4:7]).max() < 0.1 * torque[1]  # the diagnosis took it all: nothing is left to the observer


@pytest.mark.truth("analytic", "a wind's frame drag of closed form c |w| w on the paper backend, the vehicle at rest")
def test_a_known_force_on_the_paper_backend_is_estimated_and_its_offset_removed():
    """A 4 m/s wind on a frame drag c = 0.05 N s^2/m^2 pushes 0.8 N (+x) on the vehicle at rest; no
    noise. Estimated within 3 % from 1.5 s on (three settling times), and the position within 0.5 mm
    from 2.5 s on (the NMPC's own position loop is the slower part); without the observer the same flight sits ~0.8 N / 9 N/m ~ 9 cm off."""
    c = 0.05
    base = load_scenario("fig4")
    plant_vehicle = dataclasses.replace(base.plant_vehicle, aerodynamics=Aerodynamics(3000.0, (c, c, c)))
    scenario = dataclasses.replace(base, duration_s=3.0, faults=(), plant_vehicle=plant_vehicle,
                                   wind=WindSettings(mean_mps=(4.0, 0.0, 0.0)))
    run, log = _fly(scenario)
    assert not run.diverged and run.fault_events == ()
    late = log[:, 0] >= 1.5
    # horizontally; the drag's share along the tilted body z (0.8 N x sin(tilt)) reaches the accelerometer,
    # so the diagnosis' thrust (eq. 6) carries it and F_z the rest: the model's sum is the true force
    np.testing.assert_allclose(log[late, 1:3].mean(axis=0), (c * 16.0, 0.0), atol=0.03 * c * 16.0)
    assert _error_m(run)[run.time_s >= 2.5].max() < 0.5 * MM  # measured 4 mm at 1.5 s, 0.1 mm at 3 s
    off, _ = _fly(scenario, enabled=False)
    assert _error_m(off)[off.time_s >= 2.5].mean() > 30 * MM


@pytest.mark.truth("regression", "on the paper backend with noise and no disturbance the estimate stays near zero")
def test_noise_alone_leaves_the_estimate_near_zero():
    """hover_healthy_noisy (IMU and estimate noise, the controller's own model): |F| < 2 % of the
    weight, |tau| < 2 % of the limit, on every cycle after the first second."""
    scenario = dataclasses.replace(load_scenario("hover_healthy_noisy"), duration_s=4.0)
    run, log = _fly(scenario)
    late = log[:, 0] >= 1.0
    weight = VEHICLE.mass_kg * VEHICLE.gravity_mps2
    assert np.abs(log[late, 1:4]).max() < 0.02 * weight
    limit = DisturbanceObserver(VEHICLE, SETTINGS).torque_limit_nm
    assert np.all(np.abs(log[late, 4:7]).max(axis=0) < 0.02 * limit)


def _rotorpy_wind(name, duration_s, mean_mps=(2.0, 0.0, 0.0), gust_sigma_mps=0.0):
    """The packaged RotorPy scenario ``name`` in a wind, the controller told the plant's motor lag."""
    s = load_scenario(name)
    lag = {"motor_time_constant_s": s.plant_vehicle.motor_time_constant_s}
    s = dataclasses.replace(s, duration_s=duration_s, vehicle=override_vehicle(s.vehicle, lag, "test"),
                            wind=WindSettings(mean_mps=mean_mps, gust_sigma_mps=gust_sigma_mps, gust_time_constant_s=2.0))
    return s


@pytest.mark.slow
@pytest.mark.truth("independent_plant", "a steady wind's offset on RotorPy with aerodynamics: < 1 cm RMS over 1-3 s")
def test_a_steady_wind_on_rotorpy_leaves_under_a_centimetre_and_the_observer_off_does_not():
    """RotorPy (rotor drag, frame drag, inflow...), a steady 2 m/s wind from t = 0, noise: RMS |e|
    over 1-3 s < 1 cm with the observer (measured 6-8 mm), > 3 cm without it (measured ~8 cm)."""
    scenario = _rotorpy_wind("rotorpy_fig4_wind", 3.0)
    window = None
    for enabled, check in ((True, lambda rms: rms < 10 * MM), (False, lambda rms: rms > 30 * MM)):
        run, _ = _fly(scenario, enabled)
        window = (run.time_s >= 1.0) & (run.time_s <= 3.0)
        rms = float(np.sqrt(np.mean(_error_m(run)[window] ** 2)))
        assert not run.diverged and check(rms), (enabled, rms)


@pytest.mark.slow
@pytest.mark.truth("independent_plant", "RotorPy with aerodynamics, the centre of mass 1 cm ahead: a torque, not a fault")
def test_on_rotorpy_a_centre_of_mass_off_the_rotors_centre_is_a_torque_not_a_fault():
    """rotorpy_fig4 (aerodynamics, noise, the lag told) without faults, 5 s, the centre of mass 1 cm ahead of
    the rotors' centre: told from the faults, no fault event, m_hat within 0.02 of 1 on average and the
    pitch torque within 5 % of m g r_x from 2 s on (measured 0.0777 of 0.0801 N m: RotorPy's air carries
    part of the thrust); not told, rotors 1 and 3 (the front ones) are reported, read at 0.88."""
    base = load_scenario("rotorpy_fig4")
    lag = {"motor_time_constant_s": base.plant_vehicle.motor_time_constant_s}
    r = (0.01, 0.0, 0.0)
    scenario = dataclasses.replace(base, duration_s=5.0, faults=(), vehicle=override_vehicle(base.vehicle, lag, "test"),
                                   plant=dataclasses.replace(base.plant, centre_of_mass_offset_m=r))
    pitch = r[0] * VEHICLE.mass_kg * VEHICLE.gravity_mps2
    run, log = _fly(scenario)
    late = run.time_s >= 2.0
    assert not run.diverged and run.fault_events == ()
    assert np.abs(run.effectiveness_hat[late].mean(axis=0) - 1.0).max() < 0.02
    assert log[log[:, 0] >= 2.0, 5].mean() == pytest.approx(pitch, rel=0.05)
    run, _ = _fly(scenario, separate=False)
    assert sorted(e.rotor for e in run.fault_events) == [1, 3]


@pytest.mark.slow
@pytest.mark.truth("independent_plant", "no false fault event in a 20 s noisy hover in wind on RotorPy")
def test_no_false_fault_event_in_a_noisy_hover_in_wind():
    """rotorpy_hover_wind (3 m/s, 0.5 m/s gusts, noise) for 20 s: no fault event, the offset held."""
    run, _ = _fly(_rotorpy_wind("rotorpy_hover_wind", 20.0, (3.0, 0.0, 0.0), 0.5))
    assert not run.diverged and run.fault_events == ()
    assert float(np.sqrt(np.mean(_error_m(run)[run.time_s >= 1.0] ** 2))) < 10 * MM


@pytest.mark.slow
@pytest.mark.parametrize("mean_mps", [(2.0, 0.0, 0.0), (-1.5, 2.5, 0.0)], ids=["packaged", "other"])
@pytest.mark.truth("independent_plant", "Fig. 4's faults in a gusty wind on RotorPy: < 3 cm after each fault")
def test_fig4_in_a_gusty_wind_on_rotorpy_stays_within_3_cm_after_each_fault(mean_mps):
    """rotorpy_fig4_wind (0.5 m/s gusts, noise, its seed) in its own 2 m/s wind and in a 2.9 m/s one from
    another direction: the max |e| after each fault < 3 cm. Measured 9.5 / 20.6 mm and 10.7 / 20.1 mm.
    After the second fault rotor 4 runs near half the hover thrust and its m_hat flickers across the
    observer's transient step; an observer that froze its whole estimate then (rather than the torque
    and the force along the thrust axis) left the other wind's gusts unestimated: 51.7 mm. No false
    fault event in either wind: a diagnosis whose collective scale froze while a fault was present
    raised three on the healthy rotors of the packaged wind (reading 0.87-0.91 after the first fault),
    and one that reported rotors read above 1 a fourth (rotor 4 at 1.13 in the second fault's spin)."""
    run, _ = _fly(_rotorpy_wind("rotorpy_fig4_wind", 20.0, mean_mps, 0.5))
    assert not run.diverged and run.time_s[-1] == pytest.approx(20.0, abs=0.01)
    assert run_metrics(run)["false_alarms"] == []
    t, e = run.time_s, _error_m(run)
    for start, end in ((3.0, 10.0), (10.0, 20.0)):
        after = (t >= start) & (t < end)
        assert float(e[after].max()) < 30 * MM, (start, float(e[after].max()))
