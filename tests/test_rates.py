"""Telemetry at the rates a real link carries: schedules, the measured dt downstream, the minimum IMU rate."""

import dataclasses
import io
import threading

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion import model
from companion.app import AppSettings, CompanionApp
from companion.config import ConfigError, load_vehicle
from companion.controller import ThrustOnly
from companion.ftc import FaultTolerantController
from firmware_bridge import telemetry
from firmware_bridge.contract import px4_custom_mode
from firmware_bridge.link import MavlinkLink, free_udp_port
from firmware_bridge.motors import ThrustModel, decode_actuator_message
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample
from sim.autopilot import AutopilotCore, AutopilotSettings
from sim.metrics import run_metrics
from sim.runner import run_scenario
from sim.scenario import load_scenario
from sim.streams import TelemetrySchedule

VEHICLE = load_vehicle()
SCENARIO = """schema: scenario
version: 1
name: rates
duration_s: 1.0
telemetry: {telemetry}
"""


def _scenario(tmp_path, telemetry_yaml):
    path = tmp_path / "rates.yaml"
    path.write_text(SCENARIO.format(telemetry=telemetry_yaml))
    return load_scenario(path)


def _times(schedule, name, count):
    out = []
    while len(out) < count:
        t = schedule.next_us()
        if name in schedule.pop_due(t):
            out.append(t)
    return np.array(out)


# ----------------------------------------------------------------------------- scenario and schedule
def test_telemetry_keys_are_validated_by_name(tmp_path):
    with pytest.raises(ConfigError, match=r"rates.yaml: key 'telemetry.imu_rate_hz': must be in \(0, 1000\] Hz"):
        _scenario(tmp_path, "{imu_rate_hz: 0}")
    with pytest.raises(ConfigError, match="key 'telemetry.jitter_s': must be >= 0"):
        _scenario(tmp_path, "{jitter_s: -0.001}")
    with pytest.raises(ConfigError, match="key 'telemetry.jitter_s': must be below half the shortest interval"):
        _scenario(tmp_path, "{imu_rate_hz: 200, jitter_s: 0.003}")
    with pytest.raises(ConfigError, match=r"key 'telemetry.send_delay_max_s': must be in \[0, 0.05\] s"):
        _scenario(tmp_path, "{send_delay_max_s: -0.001}")
    with pytest.raises(ConfigError, match="key 'telemetry.imu_rate': unknown key"):
        _scenario(tmp_path, "{imu_rate: 100}")
    assert _scenario(tmp_path, "{send_delay_max_s: 0.002}").telemetry.send_delay_max_s == 0.002


def test_default_telemetry_is_every_message_once_per_control_period(tmp_path):
    sc = _scenario(tmp_path, "{}")
    assert sc.stream_rates_hz == {"LOCAL_POSITION_NED": 200.0, "ATTITUDE_QUATERNION": 200.0, "HIGHRES_IMU": 200.0}
    assert sc.link_rates_hz == {} and sc.sensors.imu_rate_hz == 200.0
    s = TelemetrySchedule.for_scenario(sc)
    for k in range(5):
        assert s.next_us() == 5000 * k
        assert s.pop_due(5000 * k) == ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")


def test_rates_and_jitter_of_each_stream(tmp_path):
    sc = _scenario(tmp_path, "{imu_rate_hz: 160, attitude_rate_hz: 50, position_rate_hz: 30, jitter_s: 0.001}")
    assert sc.sensors.imu_rate_hz == 160  # the discrete IMU noise follows the rate
    imu = _times(TelemetrySchedule.for_scenario(sc), "HIGHRES_IMU", 1600)
    offsets_us = imu - np.round(np.arange(1600) * 1e6 / 160)
    assert np.all(np.abs(offsets_us) <= 1000) and np.std(offsets_us) > 400  # uniform in +-1 ms: sd 577 us
    dt = np.diff(imu) * 1e-6
    assert np.mean(dt) == pytest.approx(1 / 160, rel=1e-3) and dt.min() < 0.0055 and dt.max() > 0.0070
    position = _times(TelemetrySchedule.for_scenario(sc), "LOCAL_POSITION_NED", 300)
    assert np.all(position % 1000 == 0)  # stamped in whole ms (time_boot_ms): sampled on the ms
    assert np.mean(np.diff(position)) * 1e-6 == pytest.approx(1 / 30, rel=1e-2)
    # seeded: the runner and the mock autopilot sample at the same times
    np.testing.assert_array_equal(imu, _times(TelemetrySchedule.for_scenario(sc), "HIGHRES_IMU", 1600))


def test_lockstep_autopilot_streams_the_scenario_rates_and_holds_the_command(tmp_path):
    sc = _scenario(tmp_path, "{imu_rate_hz: 100, attitude_rate_hz: 50, position_rate_hz: 25, jitter_s: 0.001}")
    ap = AutopilotCore(sc, AutopilotSettings(auto_engage_after_s=0.0, tlog_path=None))
    sent = {"HIGHRES_IMU": [], "ATTITUDE_QUATERNION": [], "LOCAL_POSITION_NED": []}
    while (t_us := ap.schedule.next_us()) < 500_000:
        ap.advance_to_us(t_us)
        for name, msg in ap.telemetry(ap.schedule.pop_due(t_us)).items():
            sent[name].append(msg)
    stamps = np.array([m.time_usec for m in sent["HIGHRES_IMU"]])
    assert len(stamps) == pytest.approx(50, abs=1) and np.all(np.abs(np.diff(stamps) - 10_000) <= 2000)
    assert len(sent["ATTITUDE_QUATERNION"]) == pytest.approx(25, abs=1)
    assert len(sent["LOCAL_POSITION_NED"]) == pytest.approx(12.5, abs=1)
    assert ap.now_us >= stamps[-1] and ap.time_s == pytest.approx(ap.now_us * 1e-6, abs=1e-9)


# ----------------------------------------------------------------------------- the measured dt downstream
def test_motor_lag_model_and_diagnosis_integrate_the_measured_interval_not_the_configured_period():
    """IMU at 100 Hz with +-1 ms jitter against a configured 5 ms period, motors lagging 30 ms."""
    vehicle = dataclasses.replace(VEHICLE, motor_time_constant_s=0.03)
    ftc = FaultTolerantController.build("no-des", vehicle=vehicle, progress=False)
    seen = []
    update = ftc.diagnosis.update

    def spy(imu, expected_thrust_n, *disturbance):
        seen.append((imu.time_s, np.array(expected_thrust_n)))
        return update(imu, expected_thrust_n, *disturbance)

    ftc.diagnosis.update = spy
    ftc.engage([0.0, 0.0, 1.0])
    assert ftc.settings.sampling_period_s == 0.005
    rng = np.random.default_rng(3)
    times = np.arange(30) * 0.010 + rng.uniform(-0.001, 0.001, 30)
    commands = []
    for k, t in enumerate(times):
        rate = np.array([0.0, 0.0, 0.05 * k])  # a yaw rate building up: the NMPC's commands move
        imu = ImuSample(float(t), np.array([0.0, 0.0, vehicle.gravity_mps2]), rate)
        att = AttitudeSample(float(t), np.array([1.0, 0.0, 0.0, 0.0]), rate)
        pos = PositionSample(float(t), np.array([0.0, 0.0, 1.0]), np.zeros(3))
        commands.append(ftc.update(imu, att, pos))
    rotor, command = np.full(4, vehicle.hover_thrust_n), commands[0]  # the first sample has no interval
    errors_measured, errors_configured = [], []
    for k in range(1, len(times)):
        dt = times[k] - times[k - 1]
        expected = model.mean_lagged_thrust(rotor, command, dt, 0.03)
        configured = model.mean_lagged_thrust(rotor, command, 0.005, 0.03)
        errors_measured.append(np.max(np.abs(seen[k][1] - expected)))
        errors_configured.append(np.max(np.abs(seen[k][1] - configured)))
        rotor = model.lagged_thrust(rotor, command, dt, 0.03)
        command = commands[k]
    assert max(errors_measured) < 1e-12
    assert max(errors_configured) > 1e-4  # the test can tell the two apart
    assert ftc.diagnosis.sample_interval_s == pytest.approx(times[-1] - times[-2], abs=1e-12)


# ----------------------------------------------------------------------------- minimum IMU rate
@pytest.mark.parametrize("rate_hz, engages", [(30.0, False), (100.0, True)])
def test_companion_refuses_to_engage_below_the_minimum_imu_rate(rate_hz, engages):
    port = free_udp_port()
    out = io.StringIO()

    class Hover(ThrustOnly):
        calls = 0

        def engage(self, position_m, keep_diagnosis=False):
            pass

        def update(self, imu, attitude, position):
            Hover.calls += 1
            return np.full(4, VEHICLE.hover_thrust_n * 1.05)

        def status(self):
            return {}

    app = CompanionApp(AppSettings(vehicle=VEHICLE, connect_url=f"udpin:127.0.0.1:{port}", status_period_s=0.0,
                                   max_duration_s=20.0), Hover(), out=out)
    assert app.settings.min_imu_rate_hz == 50.0
    worker = threading.Thread(target=app.run)
    worker.start()
    for _ in range(500):
        if app.link.is_open:
            break
        worker.join(0.01)
    autopilot = MavlinkLink(f"udpout:127.0.0.1:{port}", component_id=1, peer_component=191, heartbeat=None)
    model_ = ThrustModel(VEHICLE.thrust_max_n, VEHICLE.thrust_model_factor)
    commands = []
    try:
        with autopilot:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            autopilot.send(mavlink.MAVLink_heartbeat_message(2, 12, base, px4_custom_mode(6), 4, 3))  # armed, offboard
            for k in range(12):
                t = k / rate_hz
                autopilot.send(telemetry.encode_local_position_ned(PositionSample(t, np.array([0.0, 0.0, 1.0]), np.zeros(3))))
                autopilot.send(telemetry.encode_attitude_quaternion(AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.zeros(3))))
                autopilot.send(telemetry.encode_highres_imu(ImuSample(t, np.array([0, 0, 9.81]), np.zeros(3))))
                for _ in range(200):
                    msg = autopilot.recv(0.01)
                    if msg is not None and msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                        commands.append(model_.thrust_n(decode_actuator_message(msg)))
                        break
                else:
                    raise AssertionError(f"no command for sample {k}")
    finally:
        app.stop()
        worker.join(timeout=10)
    summary = app.summary
    assert summary.imu_rate_hz == pytest.approx(rate_hz, rel=1e-3)
    text = out.getvalue()
    if engages:
        assert summary.engagements == 1 and summary.engage_refusals == 0 and "refusing" not in text
        np.testing.assert_allclose(commands[-1], VEHICLE.hover_thrust_n * 1.05, rtol=1e-5)
    else:
        assert summary.engagements == 0 and Hover.calls == 0
        assert summary.engage_refusals == 11  # every sample after the first (which measures nothing yet)
        assert text.count("refusing to engage") == 1  # at most once per second
        assert "30.0 Hz" in text and "mavlink stream" in text and "MAV_x_RATE" in text and "SER_TELx_BAUD" in text
        np.testing.assert_allclose(commands[-1], VEHICLE.hover_thrust_n, rtol=1e-5)  # standby hover thrust


# ----------------------------------------------------------------------------- flights at link rates
@pytest.mark.slow
@pytest.mark.parametrize("seed", [7, 8])
@pytest.mark.truth("regression", "Fig. 4 on a 100 Hz jittered IMU, on the project's own model")
def test_fig4_with_a_100hz_imu_jitter_and_noise_is_flown(seed):
    """fig4_imu100 as packaged (noise, IMU 100 Hz, attitude 50 Hz, position 30 Hz, +-1 ms), two noise seeds.

    On the paper's uniform 3.3 ms grid it diverged at 2.4 s, before any fault; the first stage lasting
    the mean interval (the command's hold) flies it, and the slower streams carried through every IMU
    sample since them keep the thrust from chattering (with the last interval and the newest sample
    alone: 2 / 15-17 mm after the faults, RMSE 3.9 mm)."""
    scenario = dataclasses.replace(load_scenario("fig4_imu100"), seed=seed)
    run = run_scenario(scenario, FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False))
    m = run_metrics(run)
    assert not m["diverged"]
    assert len(run.time_s) == pytest.approx(2000, abs=2)  # one cycle per IMU sample
    first, second = m["faults"]
    assert first["max_position_error_m"] < 0.005 and second["max_position_error_m"] < 0.008  # measured 2.0 / 3.2-4.3 mm
    assert max(m["rmse_m"].values()) < 2.5e-3, m["rmse_m"]  # measured 1.2-1.4 mm
    assert second["steady_yaw_rate_radps"] == pytest.approx(-3.53, rel=0.03)
    assert m["false_alarms"] == []
