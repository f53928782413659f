"""Thrust estimation and fault diagnosis (Sec. III-B)."""

import dataclasses

import numpy as np
import pytest

from companion import model
from companion.config import load_controller, load_vehicle
from companion.diagnosis import FaultDiagnosis, ThrustEstimator
from firmware_bridge.samples import ImuSample, MeasurementError
from sim.plant import Fault, Plant

VEHICLE = load_vehicle()
SETTINGS = load_controller().diagnosis


def test_estimator_recovers_exact_effective_thrusts():
    rng = np.random.default_rng(2)
    est = ThrustEstimator(VEHICLE)
    for _ in range(100):
        w = rng.normal(0, 3, 3)
        u = rng.uniform(0.141, 10.1, 4)
        m = rng.uniform(0, 1.3, 4)
        fz = model.specific_force_body(u, m, VEHICLE)[2]
        wdot = model.angular_acceleration(w, u, m, VEHICLE)
        np.testing.assert_allclose(est.estimate(fz, w, wdot), m * u, rtol=0, atol=1e-9)


def test_without_a_lost_rotor_the_other_three_are_exact_and_an_extra_yaw_torque_is_its_remainder():
    """Analytic: three rotors at three corners are fixed by the specific-force, roll and pitch rows alone;
    a yaw torque the model lacks moves none of them and is returned whole."""
    rng = np.random.default_rng(4)
    est = ThrustEstimator(VEHICLE)
    jz = VEHICLE.inertia_diag[2]
    for lost in range(4):
        for _ in range(20):
            w = rng.normal(0, 3, 3)
            u = rng.uniform(0.141, 10.1, 4)
            m = np.ones(4)
            m[lost] = 0.0
            extra_nm = rng.normal(0, 0.03)
            fz = model.specific_force_body(u, m, VEHICLE)[2]
            wdot = model.angular_acceleration(w, u, m, VEHICLE)
            wdot[2] += extra_nm / jz  # an unmodelled yaw torque (rotor drag, say) spins the vehicle up
            f, unexplained = est.estimate_without(lost, fz, w, wdot)
            np.testing.assert_allclose(f, m * u, rtol=0, atol=1e-9)
            assert unexplained == pytest.approx(extra_nm, abs=1e-9)
            # the four-row fit reads the same torque as thrust: the failure the three-row fit removes
            assert np.abs(est.estimate(fz, w, wdot) - m * u).max() > 5.0 * abs(extra_nm)


def test_an_external_torque_given_is_left_out_of_the_rotors_fit_with_four_rotors_and_with_three():
    """Analytic: the rows J omega_dot + D omega + omega x J omega carry an external torque tau beside the
    rotors'; told tau, both fits return the rotors' thrusts exactly, not told, they read it as thrust."""
    rng = np.random.default_rng(5)
    est = ThrustEstimator(VEHICLE)
    for lost in (None, 0, 1, 2, 3):
        for _ in range(10):
            w, u, m = rng.normal(0, 3, 3), rng.uniform(0.141, 10.1, 4), np.ones(4)
            if lost is not None:
                m[lost] = 0.0
            tau = rng.normal(0, 0.03, 3)
            fz = model.specific_force_body(u, m, VEHICLE)[2]
            wdot = model.angular_acceleration(w, u, m, VEHICLE) + tau / np.array(VEHICLE.inertia_diag)
            if lost is None:
                np.testing.assert_allclose(est.estimate(fz, w, wdot, None, tau), m * u, rtol=0, atol=1e-9)
                assert np.abs(est.estimate(fz, w, wdot) - m * u).max() > 1.0 * np.abs(tau).max()
            else:
                f, unexplained = est.estimate_without(lost, fz, w, wdot, None, tau)
                np.testing.assert_allclose(f, m * u, rtol=0, atol=1e-9)
                assert unexplained == pytest.approx(0.0, abs=1e-9)


def test_the_effectiveness_faults_explain_is_m_hat_only_for_a_reported_or_lost_rotor():
    command = np.full(4, VEHICLE.hover_thrust_n)
    diag, history = _open_loop((Fault(0.2, 2, 0.45),), command, 0.6)
    assert [e.rotor for e in diag.events] == [2]
    m_hat = history[-1][1]
    assert diag.fault_effectiveness == [1.0, pytest.approx(m_hat[1]), 1.0, 1.0]
    diag.declare_lost(4)
    assert diag.fault_effectiveness == [1.0, pytest.approx(m_hat[1]), 1.0, 0.0]
    diag.reset()
    assert diag.fault_effectiveness == [1.0] * 4


@pytest.mark.parametrize("quiet_s", [0.0, 0.4])
def test_no_fault_is_confirmed_in_the_quiet_time_after_the_first_sample_and_it_is_after(quiet_s):
    """_open_loop's rotor-2 fault at 0.2 s, the diagnosis reset with ``quiet_s``: confirmed after the
    confirmation time, or, inside the quiet time, once it ends."""
    wide = dataclasses.replace(VEHICLE, gyro_limit_radps=100.0)
    plant = Plant(wide, faults=(Fault(0.2, 2, 0.45),))
    plant.reset(0.0, model.hover_state((0, 0, 1)))
    diag, command = FaultDiagnosis(wide, SETTINGS), np.full(4, VEHICLE.hover_thrust_n)
    diag.reset(quiet_s)
    for k in range(int(round(0.7 / 0.005)) + 1):
        diag.update(ImuSample(k * 0.005, plant.specific_force_mps2, plant.state[model.RATE]), command)
        plant.step(command, 0.005)
    assert [e.rotor for e in diag.events] == [2]
    first = max(0.2 + SETTINGS.fault_confirm_s, quiet_s + SETTINGS.fault_confirm_s)
    assert first <= diag.events[0].time_s <= first + 0.05


def _second_fault_confirmed_s(second_at_s: float, torque_held, first_at_s: float = 0.2) -> list[float]:
    """Event times of rotor 2's fault at ``first_at_s`` and rotor 3's at ``second_at_s``, the diagnosis reset
    with a 0.3 s quiet and told the disturbance estimate's torque is held when ``torque_held(t)``."""
    wide = dataclasses.replace(VEHICLE, gyro_limit_radps=100.0)
    plant = Plant(wide, faults=(Fault(first_at_s, 2, 0.45), Fault(second_at_s, 3, 0.5)))
    plant.reset(0.0, model.hover_state((0, 0, 1)))
    diag, command = FaultDiagnosis(wide, SETTINGS), np.full(4, VEHICLE.hover_thrust_n)
    diag.reset(0.3)
    for k in range(int(round((second_at_s + 0.6) / 0.005)) + 1):
        t = k * 0.005
        diag.update(ImuSample(t, plant.specific_force_mps2, plant.state[model.RATE]), command, (0.0, 0.0, 0.0), torque_held(t))
        plant.step(command, 0.005)
    assert [e.rotor for e in diag.events] == [2, 3]
    return [e.time_s for e in diag.events]


def test_after_a_fault_event_no_other_fault_is_confirmed_until_the_quiet_after_the_torques_hold():
    """Rotor 3's fault 0.1 s after rotor 2's event: confirmed on time while the torque estimate learns,
    and only 0.3 s (the quiet) after its last held sample while it is held; a fault after that settling
    is confirmed on time whether the estimate is held or not (a fault's own onset holds it), and so is
    one that came with the first."""
    confirm = SETTINGS.fault_confirm_s
    first, second = _second_fault_confirmed_s(0.45, lambda t: False)
    assert 0.3 + confirm <= first <= 0.3 + confirm + 0.05 and 0.45 + confirm <= second <= 0.45 + confirm + 0.05
    _, second = _second_fault_confirmed_s(0.45, lambda t: t <= 0.6)
    assert 0.6 + 0.3 + confirm <= second <= 0.6 + 0.3 + confirm + 0.05
    _, second = _second_fault_confirmed_s(1.2, lambda t: t <= 0.6 or t >= 1.2)
    assert 1.2 + confirm <= second <= 1.2 + confirm + 0.05
    # faults 10 ms apart are one change of the operating point: the second is confirmed with the first
    first, second = _second_fault_confirmed_s(0.41, lambda t: True, first_at_s=0.4)
    assert 0.4 + confirm <= first <= 0.4 + confirm + 0.05 and first < second <= 0.41 + confirm + 0.05


def _spinning_without_rotor_1(declared: bool, extra_nm=-0.03, seconds: float = 0.5):
    """The diagnosis fed a vehicle with rotor 1 lost and ``extra_nm`` of yaw torque its model lacks (N m,
    or a function of time s -> N m; rotor drag of a spinning vehicle, say), the rates integrated from
    both (a gyro range they stay in)."""
    wide = dataclasses.replace(VEHICLE, gyro_limit_radps=100.0)
    diag = FaultDiagnosis(wide, SETTINGS)
    if declared:
        diag.declare_lost(1)
    u = np.array([0.141, 3.0, 4.2, 3.0])
    m = np.array([0.0, 1.0, 1.0, 1.0])
    w, dt = np.array([0.1, -0.2, 5.0]), 0.005
    fz = model.specific_force_body(u, m, wide)[2]
    extra = extra_nm if callable(extra_nm) else (lambda _t: extra_nm)
    for k in range(round(seconds / dt)):
        m_hat = diag.update(ImuSample(k * dt, (0.0, 0.0, fz), tuple(w)), u)
        w_dot = model.angular_acceleration(w, u, m, wide) + np.array([0.0, 0.0, extra(k * dt) / wide.inertia_diag[2]])
        w = w + dt * w_dot  # Euler steps: the difference quotient is then exact
    return diag, m_hat


def test_a_rotor_declared_lost_stays_at_zero_and_the_others_read_healthy_beside_an_unmodelled_yaw_torque():
    diag, m_hat = _spinning_without_rotor_1(declared=True)
    assert m_hat[0] == 0.0 and diag.lost == 0
    np.testing.assert_allclose(m_hat[1:], 1.0, atol=0.01)
    # the torque is evaluated at the interval's midpoint rate, the Euler step at its start: O(dt) apart
    assert diag.unexplained_yaw_torque_nm == pytest.approx(-0.03, abs=2e-3)
    diag.reset()
    assert diag.lost is None and np.all(diag.effectiveness == 1.0)


def test_without_the_declaration_the_same_torque_is_read_as_faults_of_healthy_rotors():
    """Negative control: the four-row fit books the yaw torque as thrust."""
    _, m_hat = _spinning_without_rotor_1(declared=False)
    assert np.abs(m_hat[1:] - 1.0).max() > 0.1


def _toggling_roll_torque(declared=None, seconds=4.0, torque_nm=0.08):
    """The diagnosis fed a hover at the hover thrust with an unmodelled roll torque (N m) that switches
    on and off every 0.3 s, read as faults of the rotors that roll (the rates integrated, Euler steps)."""
    wide = dataclasses.replace(VEHICLE, gyro_limit_radps=100.0)
    diag = FaultDiagnosis(wide, SETTINGS)
    if declared is not None:
        diag.declare_lost(declared)
    u, m = np.full(4, wide.hover_thrust_n), np.ones(4)
    fz = model.specific_force_body(u, m, wide)[2]
    w, dt = np.zeros(3), 0.005
    for k in range(round(seconds / dt)):
        diag.update(ImuSample(k * dt, (0.0, 0.0, fz), tuple(w)), u)
        on = int(k * dt / 0.3) % 2 == 0
        w = w + dt * (model.angular_acceleration(w, u, m, wide) + np.array([torque_nm * on / wide.inertia_diag[0], 0.0, 0.0]))
    return {r: sum(e.rotor == r for e in diag.events) for r in range(1, 5)}


def test_a_rotor_read_across_the_threshold_again_and_again_is_one_alarm_and_a_lost_one_is_announced_once():
    events = _toggling_roll_torque()
    assert sum(events.values()) >= 1 and max(events.values()) == 1, events
    lost = max(events, key=events.get)  # declared lost before any evidence: the declaration's event, and no other
    assert _toggling_roll_torque(declared=lost)[lost] == 1


def test_without_the_rearm_time_the_same_readings_alarm_at_every_crossing(monkeypatch):
    """Negative control of the test above."""
    monkeypatch.setattr("companion.diagnosis.REARM_S", 0.0)
    events = _toggling_roll_torque()
    assert max(events.values()) >= 3, events


# From gyro samples the angular acceleration is a difference quotient: while the vehicle
# tumbles it is exact only to O(dt^2 * d2omega/dt2); 1e-4 bounds that error here.
DIFFERENCING_TOL = 1e-4


def _open_loop(faults, command, seconds, imu_period_s=0.005):
    """Feed the diagnosis noise-free IMU samples of a plant held at constant commands. The samples are
    the plant's true rates, which an open-loop tumble takes past the paper's 4.36 rad/s gyro: the
    diagnosis is given a gyro range they stay within (saturated samples are not learnt from)."""
    wide = dataclasses.replace(VEHICLE, gyro_limit_radps=100.0)
    plant = Plant(wide, faults=faults)
    plant.reset(0.0, model.hover_state((0, 0, 1)))
    diag = FaultDiagnosis(wide, SETTINGS)
    history = []
    for k in range(int(round(seconds / imu_period_s)) + 1):
        t = k * imu_period_s
        imu = ImuSample(t, plant.specific_force_mps2, plant.state[model.RATE])
        history.append((t, diag.update(imu, command)))
        plant.step(command, imu_period_s)
    return diag, history


def test_noise_free_diagnosis_is_exact_in_a_steady_hover():
    # constant rates: the difference quotient is exact, so m_hat is exact
    command = np.full(4, VEHICLE.hover_thrust_n)
    _, history = _open_loop((), command, 0.5)
    np.testing.assert_allclose(history[-1][1], 1.0, atol=1e-12)


def test_noise_free_diagnosis_converges_to_the_true_effectiveness():
    command = np.full(4, VEHICLE.hover_thrust_n)
    diag, history = _open_loop((Fault(0.2, 2, 0.45),), command, 0.6)
    t, m_hat = history[-1]
    # the vehicle is yawing and rolling by now: the estimate must still be exact
    np.testing.assert_allclose(m_hat, [1.0, 0.45, 1.0, 1.0], atol=DIFFERENCING_TOL)
    assert [e.rotor for e in diag.events] == [2]
    event = diag.events[0]
    assert 0.2 + SETTINGS.fault_confirm_s <= event.time_s <= 0.2 + SETTINGS.fault_confirm_s + 0.1


def _open_loop_telling(tell, every, seconds=0.6):
    """_open_loop's rotor-2 fault at 0.2 s, ``tell(diag)`` before every ``every``-th sample after it."""
    wide = dataclasses.replace(VEHICLE, gyro_limit_radps=100.0)
    plant = Plant(wide, faults=(Fault(0.2, 2, 0.45),))
    plant.reset(0.0, model.hover_state((0, 0, 1)))
    diag, command = FaultDiagnosis(wide, SETTINGS), np.full(4, VEHICLE.hover_thrust_n)
    for k in range(int(round(seconds / 0.005)) + 1):
        if k * 0.005 > 0.2 and k % every == 0:
            tell(diag)
        diag.update(ImuSample(k * 0.005, plant.specific_force_mps2, plant.state[model.RATE]), command)
        plant.step(command, 0.005)
    return diag


def test_a_sample_after_a_late_command_is_skipped_and_the_fault_is_still_confirmed_on_time():
    """Every third command sent late (a loaded machine): those samples are not learnt from, but the
    confirmation runs on; a gap every third sample would restart it each time and never confirm."""
    diag = _open_loop_telling(FaultDiagnosis.skip_next, every=3)
    assert diag.skipped >= 25 and diag.gaps == 0
    assert [e.rotor for e in diag.events] == [2]
    assert 0.2 + SETTINGS.fault_confirm_s <= diag.events[0].time_s <= 0.2 + SETTINGS.fault_confirm_s + 0.1
    np.testing.assert_allclose(diag.effectiveness, [1.0, 0.45, 1.0, 1.0], atol=DIFFERENCING_TOL)
    gapped = _open_loop_telling(FaultDiagnosis.mark_gap, every=3)
    assert gapped.gaps >= 25 and gapped.events == []


def test_commands_that_reach_the_motors_late_read_healthy_when_the_delay_is_modelled():
    """Each command acts from 1.8 ms after its sample (a companion's cycle latency), the one before
    until then, while the commands rock the vehicle at 10 Hz: compared with the command alone the
    healthy rotors' m_hat moves by up to 0.1 (the fault threshold); with the interval's mean over
    the delay it stays at 1."""
    hover, period, delay = VEHICLE.hover_thrust_n, 0.005, 0.0018
    roll = np.array([1.0, -1.0, -1.0, 1.0]) * 0.8 * hover  # right rotors against left: no yaw torque

    def worst_departure(modelled):
        plant = Plant(VEHICLE)
        plant.reset(0.0, model.hover_state((0, 0, 1)))
        diag = FaultDiagnosis(VEHICLE, SETTINGS)
        before = command = np.full(4, hover)
        worst = 0.0
        for k in range(200):
            expected = model.mean_delayed_thrust(before, before, command, period, delay if modelled else 0.0, 0.0)[0]
            m_hat = diag.update(ImuSample(k * period, plant.specific_force_mps2, plant.state[model.RATE]), expected)
            worst = max(worst, float(np.max(np.abs(m_hat - 1.0))))
            before, command = command, hover + roll * np.sin(2.0 * np.pi * 10.0 * (k + 1) * period)
            plant.step(before, delay)  # the previous command until this one arrives
            plant.step(command, period - delay)
        return worst

    assert worst_departure(modelled=True) < 1e-3
    assert worst_departure(modelled=False) > 0.05  # measured 0.097


def test_diagnosis_measures_the_sample_interval_at_a_50_hz_imu():
    command = np.full(4, VEHICLE.hover_thrust_n)
    diag, history = _open_loop((Fault(0.2, 3, 0.7),), command, 1.0, imu_period_s=0.02)
    assert diag.sample_interval_s == pytest.approx(0.02)
    np.testing.assert_allclose(history[-1][1], [1.0, 1.0, 0.7, 1.0], atol=DIFFERENCING_TOL)


def test_diagnosis_allows_effectiveness_above_one_and_keeps_it_non_negative():
    command = np.full(4, 3.0)
    _, history = _open_loop((Fault(0.0, 1, 1.25), Fault(0.0, 4, 0.0)), command, 0.5)
    m_hat = history[-1][1]
    np.testing.assert_allclose(m_hat, [1.25, 1.0, 1.0, 0.0], atol=DIFFERENCING_TOL)
    assert all(np.all(m >= 0) for _, m in history)


def test_non_finite_imu_is_rejected_by_name_and_loses_nothing():
    diag = FaultDiagnosis(VEHICLE, SETTINGS)
    u = np.full(4, VEHICLE.hover_thrust_n)
    diag.update(ImuSample(0.0, np.array([0, 0, 9.81]), np.zeros(3)), u)
    diag.update(ImuSample(0.005, np.array([0, 0, 9.81]), np.zeros(3)), u)
    before = diag.effectiveness
    with pytest.raises(MeasurementError, match="IMU body rate is not finite"):
        diag.update(ImuSample(0.010, np.array([0, 0, 9.81]), np.array([0, np.nan, 0])), u)
    np.testing.assert_array_equal(diag.effectiveness, before)
    m = diag.update(ImuSample(0.010, np.array([0, 0, 9.81]), np.zeros(3)), u)
    np.testing.assert_allclose(m, 1.0, atol=1e-12)


def test_short_departures_below_the_confirmation_time_raise_no_event():
    settings = dataclasses.replace(SETTINGS, fault_confirm_s=10.0)
    diag = FaultDiagnosis(VEHICLE, settings)
    command = np.full(4, VEHICLE.hover_thrust_n)
    plant = Plant(VEHICLE, faults=(Fault(0.1, 1, 0.5),))
    plant.reset(0.0, model.hover_state())
    for k in range(100):
        diag.update(ImuSample(k * 0.005, plant.specific_force_mps2, plant.state[model.RATE]), command)
        plant.step(command, 0.005)
    assert diag.effectiveness[0] == pytest.approx(0.5, abs=1e-3) and diag.events == []


def _noisy_run(settings, command, seconds=0.4, gyro_sigma_radps=4.8e-3, seed=3):
    """m_hat history for a plant held at ``command``, gyro white noise of PX4's SITL IMU model."""
    rng = np.random.default_rng(seed)
    plant = Plant(VEHICLE)
    plant.reset(0.0, model.hover_state((0, 0, 1)))
    diag = FaultDiagnosis(VEHICLE, settings)
    history = []
    for k in range(int(round(seconds / 0.005)) + 1):
        rate = plant.state[model.RATE] + rng.normal(0.0, gyro_sigma_radps, 3)
        history.append(diag.update(ImuSample(k * 0.005, plant.specific_force_mps2, rate), command))
        plant.step(command, 0.005)
    return np.array(history)


def test_a_rotor_run_near_u_min_keeps_its_m_hat_under_noise():
    """The ratio f_hat / u divides the estimate's noise by a small u: below the informative thrust a
    rotor learns at the rate weighted by (u / informative)^2, so a healthy rotor at u_min keeps m_hat
    near 1 (measured within 0.013 against 0.33 unweighted), while the rotors above it learn as without
    the weight (they differ by 1e-3 only through the common-mode mass estimate)."""
    command = np.array([VEHICLE.hover_thrust_n, VEHICLE.thrust_min_n, VEHICLE.hover_thrust_n, VEHICLE.hover_thrust_n])
    weighted = _noisy_run(SETTINGS, command)
    unweighted = _noisy_run(dataclasses.replace(SETTINGS, informative_thrust_fraction=1e-9), command)
    np.testing.assert_allclose(weighted[:, [0, 2, 3]], unweighted[:, [0, 2, 3]], atol=0.005)
    late = slice(len(weighted) // 2, None)
    spread_weighted = np.max(np.abs(weighted[late, 1] - 1.0))
    spread_unweighted = np.max(np.abs(unweighted[late, 1] - 1.0))
    assert spread_weighted < 0.05 and spread_weighted < 0.2 * spread_unweighted, (spread_weighted, spread_unweighted)



def test_an_interval_on_a_saturated_gyro_sample_is_not_learnt_from():
    """A gyro at the end of its range reads the range: the difference to it is no angular acceleration."""
    diag = FaultDiagnosis(VEHICLE, SETTINGS)
    hover = np.full(4, VEHICLE.hover_thrust_n)
    force = np.array([0.0, 0.0, VEHICLE.gravity_mps2])
    limit = VEHICLE.gyro_limit_radps
    for k in range(20):
        diag.update(ImuSample(k * 0.005, force, np.zeros(3)), hover)
    before = diag.effectiveness
    # a real roll acceleration would read as a large departure of the rotors' thrust: here the axis is clipped
    diag.update(ImuSample(20 * 0.005, force, np.array([limit, 0.0, 0.0])), hover)
    diag.update(ImuSample(21 * 0.005, force, np.array([limit, 0.0, 0.0])), hover)
    assert diag.saturated == 2
    np.testing.assert_array_equal(diag.effectiveness, before)
    diag.update(ImuSample(22 * 0.005, force, np.array([0.5 * limit, 0.0, 0.0])), hover)  # leaves the range end
    assert diag.saturated == 3
    diag.update(ImuSample(23 * 0.005, force, np.array([0.5 * limit, 0.0, 0.0])), hover)  # in range again: learnt from
    assert diag.saturated == 3 and diag.sample_interval_s == pytest.approx(0.005)


def test_a_departure_along_the_yaw_direction_alone_is_no_rotor_fault():
    """The yaw row amplifies torque errors tenfold: a plant whose yaw coefficient is 40 % below the
    model's, yawed by the commands, reads m_hat off by 0.11-0.27 on all four rotors (1 and 2 down, 3
    and 4 up) for the whole flight. Every rotor departs past the threshold, which the test on
    |m_hat - 1| alone reported as four faults; isolated from the yaw direction none is one. A rotor's
    fault in the same flight is still reported, as that rotor's alone (its neighbours' departures,
    which that fault explains, are not)."""
    weak_yaw = dataclasses.replace(VEHICLE, torque_coefficient_m=0.6 * VEHICLE.torque_coefficient_m)
    command = VEHICLE.hover_thrust_n + np.array([0.8, 0.8, -0.8, -0.8])  # rotors 1, 2 (ccw) yaw the vehicle

    def fly(faults):
        plant = Plant(weak_yaw, faults=faults)
        plant.reset(0.0, model.hover_state((0, 0, 1)))
        diag, history = FaultDiagnosis(VEHICLE, SETTINGS), []
        for k in range(121):
            history.append(diag.update(ImuSample(k * 0.005, plant.specific_force_mps2, plant.state[model.RATE]), command))
            plant.step(command, 0.005)
        return diag, np.array(history)

    diag, history = fly(())
    departed = np.all(np.abs(history - 1.0) > SETTINGS.fault_threshold, axis=1)
    assert departed[40:].all(), history[40]  # every rotor, from 0.2 s to the end (0.4 s: 8 confirmation times)
    assert np.all(history[-1, :2] < 0.9) and np.all(history[-1, 2:] > 1.1), history[-1]
    assert np.max(np.abs(diag.isolated_fault(history[-1], command))) < 0.02
    assert diag.events == []
    faulty, _ = fly((Fault(0.3, 4, 0.5),))
    assert [e.rotor for e in faulty.events] == [4]


@pytest.mark.parametrize(
    ("m_hat", "thrust_n", "depth"),
    [
        ((0.5, 1.0, 1.0, 1.0), (2.0, 2.0, 2.0, 2.0), (0.5, 0.0, 0.0, 0.0)),  # one rotor: exact, its partners not taken
        ((0.6, 1.0, 0.1, 1.0), (3.0, 2.0, 6.0, 2.0), (0.4, 0.0, 0.9, 0.0)),  # Fig. 4's pair, unequal thrusts
        ((0.5, 0.5, 1.0, 1.0), (2.0, 2.0, 2.0, 2.0), (0.5, 0.5, 0.0, 0.0)),  # a diagonal pair, fitted together
        ((0.86, 0.86, 1.0, 1.0), (2.0, 2.0, 2.0, 2.0), (0.0, 0.0, 0.0, 0.0)),  # ... but its first rotor alone reads 2d/3
        ((1.15, 1.15, 0.88, 0.88), (2.0, 2.0, 2.0, 2.0), (0.0, 0.0, 0.0, 0.0)),  # the yaw direction alone
        ((1.0, 1.0, 1.0, 1.25), (2.0, 2.0, 2.0, 2.0), (0.0, 0.0, 0.0, 0.0)),  # above healthy: no fault gives it
    ],
)
def test_isolation_fits_the_departed_rotors_faults_beside_the_yaw_direction(m_hat, thrust_n, depth):
    diag = FaultDiagnosis(VEHICLE, SETTINGS)
    np.testing.assert_allclose(diag.isolated_fault(np.array(m_hat), np.array(thrust_n)), depth, atol=1e-12)


def test_the_collective_scale_follows_the_healthy_rotors_beside_a_reported_fault():
    """Rotor 1 at 0.6 is reported; then the thrust per command of every rotor falls by 15 % over 1 s (the
    air's share of the thrust at a new operating point). Hovering, torque-balanced samples: the three
    healthy rotors agree, so the scale follows them and none is reported; rotor 1 reads 0.6 of them."""
    diag = FaultDiagnosis(VEHICLE, SETTINGS)
    f0 = VEHICLE.hover_thrust_n
    for k in range(401):
        t = 0.005 * k
        scale = 1.0 - 0.15 * min(max(t - 0.6, 0.0), 1.0)
        command = np.array([f0 / 0.6 if t > 0.2 else f0, f0, f0, f0])  # thrust f0 from each rotor, then x scale
        imu = ImuSample(t, np.array([0.0, 0.0, 4.0 * scale * f0 / VEHICLE.mass_kg]), np.zeros(3))
        m_hat = diag.update(imu, command)
    assert [e.rotor for e in diag.events] == [1]
    assert m_hat[0] / m_hat[1] == pytest.approx(0.6, abs=1e-3) and m_hat[1] == pytest.approx(m_hat[3], abs=1e-9)
    # 0.4 s after the ramp, inside the calibration window the fault reopened (time constant 0.5 s): 0.967
    assert m_hat[1] == pytest.approx(1.0, abs=0.05) and diag.mass_scale == pytest.approx(m_hat[1] / 0.85, rel=1e-3)  # thrust per command over mass
