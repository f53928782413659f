"""The companion loop's handling of sample timing: propagation and stale-sample skipping."""

import argparse
import io
import math
from pathlib import Path

import numpy as np
import pytest
from fakes import RecordingLink

from companion.app import AppSettings, CompanionApp
from companion.config import load_vehicle
from companion.controller import ThrustOnly
from companion.gap_prediction import ImuHistory
from companion.run_command import add_run_arguments, tlog_path
from firmware_bridge import telemetry
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample

VEHICLE = load_vehicle()


def test_attitude_and_position_are_carried_to_the_imu_time():
    att = AttitudeSample(1.000, np.array([1.0, 0, 0, 0]), np.zeros(3))
    pos = PositionSample(0.990, np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.0, -1.0]))
    # yawing at 2 rad/s, level, thrusting 2 m/s^2 more than gravity
    imu = ImuSample(1.010, np.array([0, 0, 9.81 + 2.0]), np.array([0.0, 0.0, 2.0]))
    a, p = ImuHistory(9.81).carried(att, pos, imu)
    # 10 ms at 2 rad/s about body z: yaw 0.02 rad
    np.testing.assert_allclose(a.quaternion, [math.cos(0.01), 0, 0, math.sin(0.01)], atol=1e-15)
    # 20 ms: v_z = -1 + 2 * 0.02; z = 3 - 1 * 0.02 + 0.5 * 2 * 0.02^2
    np.testing.assert_allclose(p.velocity_mps, [0.5, 0.0, -0.96], atol=1e-12)
    np.testing.assert_allclose(p.position_m, [1.01, 2.0, 3.0 - 0.02 + 0.0004], atol=1e-12)
    assert a.time_s == p.time_s == 1.010
    # a newer or much older sample is passed on unchanged
    a2, p2 = ImuHistory(9.81).carried(att, pos, ImuSample(0.5, imu.specific_force_mps2, imu.rate_radps))
    assert a2 is att and p2 is pos


def test_each_imu_sample_since_the_position_carries_its_own_interval():
    """Each accelerometer sample stands for the interval back to the one before it: a step in the newest
    sample moves the velocity by the step times one IMU period, not times the position sample's age."""
    g = 9.81
    att = AttitudeSample(0.0, np.array([1.0, 0, 0, 0]), np.zeros(3))
    pos = PositionSample(0.0, np.zeros(3), np.zeros(3))
    history = ImuHistory(g)
    hover = np.array([0.0, 0.0, g])
    for k in (1, 2):  # two samples at hover (a = 0), 10 ms apart
        history.carried(att, pos, ImuSample(0.01 * k, hover, np.zeros(3)))
    _, p = history.carried(att, pos, ImuSample(0.03, hover + [0.0, 0.0, 30.0], np.array([0.0, 0.0, 1.0])))
    np.testing.assert_allclose(p.velocity_mps, [0.0, 0.0, 30.0 * 0.01], atol=1e-12)  # not 30 * 0.03
    np.testing.assert_allclose(p.position_m, [0.0, 0.0, 0.5 * 30.0 * 0.01**2], atol=1e-12)
    # the same sample again replaces itself; the gyro too carries only its own interval
    a, p2 = history.carried(att, pos, ImuSample(0.03, hover + [0.0, 0.0, 30.0], np.array([0.0, 0.0, 1.0])))
    np.testing.assert_allclose(p2.velocity_mps, p.velocity_mps, atol=1e-15)
    np.testing.assert_allclose(a.quaternion, [math.cos(0.005), 0, 0, math.sin(0.005)], atol=1e-15)


def test_slow_position_stream_does_not_destabilise_the_controller():
    """Position at 50 Hz, attitude at 100 Hz, IMU at 200 Hz (PX4-like), through propagation."""
    import dataclasses

    from companion.ftc import FaultTolerantController
    from sim.plant import Plant
    from sim.scenario import load_scenario
    from sim.sensors import SensorModel

    sc = load_scenario("single_fault")
    plant = Plant(sc.vehicle, faults=sc.faults)
    plant.reset(0.0, sc.initial_state)
    sensors = SensorModel(dataclasses.replace(sc.sensors, enabled=False))
    ctrl = FaultTolerantController.build("proposed", vehicle=sc.vehicle, progress=False)
    ctrl.engage(sc.initial_state[:3])
    worst = 0.0
    history = ImuHistory(sc.vehicle.gravity_mps2)
    for k in range(400):  # 2 s, the fault at 1 s
        t, x = 0.005 * k, plant.state
        if k % 2 == 0:
            att = sensors.attitude(t, x)
        if k % 4 == 0:
            pos = sensors.position(t, x)
        imu = sensors.imu(t, x, plant.specific_force_mps2)
        u = ctrl.update(imu, *history.carried(att, pos, imu))
        worst = max(worst, ctrl.last.residual)
        assert ctrl.nmpc.last.recovery == ""
        plant.step(u, 0.005)
    assert worst < 20.0
    assert np.linalg.norm(plant.state[:3] - sc.initial_state[:3]) < 2e-3


class QueueLink(RecordingLink):
    """Stands in for the link: hands out queued messages, records what is sent."""

    def __init__(self, messages):
        super().__init__()
        self.queue = list(messages)

    def recv(self, timeout_s=0.0):
        return self.queue.pop(0) if self.queue else None


class CountingController(ThrustOnly):
    def __init__(self):
        self.seen = []

    def engage(self, position_m, keep_diagnosis=False):
        pass

    def update(self, imu, attitude, position):
        self.seen.append((imu.time_s, attitude.time_s, position.time_s))
        return np.full(4, VEHICLE.hover_thrust_n)

    def status(self):
        return {}


def _msgs(t):
    return [
        telemetry.encode_local_position_ned(PositionSample(t, np.array([0.0, 0.0, 1.0]), np.zeros(3))),
        telemetry.encode_attitude_quaternion(AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.zeros(3))),
        telemetry.encode_highres_imu(ImuSample(t, np.array([0, 0, 9.81]), np.zeros(3))),
    ]


def test_a_backlog_gets_one_cycle_on_the_newest_imu_sample():
    controller = CountingController()
    app = CompanionApp(AppSettings(vehicle=VEHICLE, engage_immediately=True, status_period_s=0.0), controller, out=io.StringIO())
    backlog = _msgs(0.000) + _msgs(0.005) + _msgs(0.010)
    link = QueueLink(backlog[1:])
    app.link = link
    app._drain(backlog[0])
    assert [round(t, 3) for t, _, _ in controller.seen] == [0.010]  # attitude and position of 0.010 too
    assert controller.seen[0][1] == pytest.approx(0.010) and controller.seen[0][2] == pytest.approx(0.010)
    assert app.summary.imu_skipped == 2
    commands = [m for m in link.sent if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"]
    assert [m.time_usec for m in commands] == [10000]
    # in steady operation (one sample at a time) nothing is skipped
    link.queue = _msgs(0.015)[1:]
    app._drain(_msgs(0.015)[0])
    assert app.summary.imu_skipped == 2 and len(controller.seen) == 2


def test_companion_run_records_into_the_log_folder_by_default():
    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    t = 1700000000.0  # 2023-11-14 22:13:20 UTC
    assert tlog_path(parser.parse_args([]), t) == Path("logs/companion-20231114T221320Z.tlog")
    assert tlog_path(parser.parse_args(["--log-dir", "/data/flights"]), t) == Path("/data/flights/companion-20231114T221320Z.tlog")
    assert tlog_path(parser.parse_args(["--tlog", "out/x.tlog", "--log-dir", "elsewhere"]), t) == Path("out/x.tlog")
    assert tlog_path(parser.parse_args(["--no-tlog"]), t) is None
