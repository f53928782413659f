"""Mock autopilot and companion loop.

The autopilot core is tested without sockets (commands, heartbeats, failsafe, the plant
under known commands); then an end-to-end lockstep flight with the autopilot and the
companion as separate processes over real UDP sockets, read back with pymavlink's
mavlogdump.py; then MAVSDK, a third-party MAVLink client, discovers the mock autopilot
and reads its attitude, position and armed state.

The hover controller below is this test's own (a PD position / geometric attitude
controller); the fault-tolerant controller is tested elsewhere. Subprocesses are
started with this folder on PYTHONPATH so the companion can load it.
"""

import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.app import AppSettings, CompanionApp
from companion.config import load_controller, load_vehicle
from companion.controller import ThrustOnly
from firmware_bridge import contract, telemetry
from firmware_bridge.contract import px4_custom_mode
from firmware_bridge.link import MavlinkLink, free_udp_port
from firmware_bridge.logs import read_tlog
from firmware_bridge.motors import ThrustModel, actuator_message, decode_actuator_message
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample
from sim.autopilot import AutopilotCore, AutopilotSettings, FailsafeSettings, MockAutopilot, geometric_thrusts
from sim.scenario import load_scenario

HERE = Path(__file__).resolve().parent
VEHICLE = load_vehicle()
G = VEHICLE.gravity_mps2
PERIOD = 0.005
PROCESS_TIMEOUT_S = 60


# ----------------------------------------------------------------------------- test controller
class HoverPD(ThrustOnly):
    """PD hover: position PD -> desired acceleration; geometric attitude PD -> torque; exact allocation."""

    def __init__(self, vehicle):
        self.vehicle = vehicle
        self.reference = None
        self.updates = 0

    def engage(self, position_m, keep_diagnosis=False):
        self.reference = np.array(position_m, dtype=float)

    def update(self, imu, attitude, position):
        accel = -4.0 * (position.position_m - self.reference) - 3.2 * position.velocity_mps + np.array([0.0, 0.0, G])
        self.updates += 1
        return geometric_thrusts(self.vehicle, attitude.quaternion, imu.rate_radps, accel)

    def status(self):
        return {"updates": self.updates}


def make_hover_controller(vehicle):
    """Controller factory for ``--controller test_autopilot:make_hover_controller``."""
    return HoverPD(vehicle)


# ----------------------------------------------------------------------------- helpers


def write_scenario(folder: Path, duration_s=2.0, noise=True, faults="[]", z=1.0) -> Path:
    path = folder / "hover.yaml"
    path.write_text(textwrap.dedent(f"""\
        schema: scenario
        version: 1
        name: hover_test
        duration_s: {duration_s}
        seed: 11
        initial: {{position_m: [0.0, 0.0, {z}]}}
        faults: {faults}
        sensors: {{enabled: {str(noise).lower()}}}
        """))
    return path


def core(tmp_path, **settings) -> AutopilotCore:
    return AutopilotCore(load_scenario(write_scenario(tmp_path, noise=False)), AutopilotSettings(**settings))


def command_long(command, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(1, 1, command, 0, *p)


def hover_command():
    return ThrustModel(VEHICLE.thrust_max_n, VEHICLE.thrust_model_factor).command(np.full(4, VEHICLE.hover_thrust_n))


def env_with_tests_on_path():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


# ----------------------------------------------------------------------------- core, no sockets
def test_heartbeat_is_a_px4_quadrotor_and_reports_arming_and_offboard(tmp_path):
    ap = core(tmp_path, auto_engage=False)
    hb = ap.heartbeat()
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
    assert hb.base_mode == mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and (hb.custom_mode >> 16) & 0xFF != 6
    ap.accept_command(actuator_message(hover_command(), 0))
    assert ap.handle(command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))[0].result == mavlink.MAV_RESULT_ACCEPTED
    ack = ap.handle(command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6))[0]
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    hb = ap.heartbeat()
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 6 << 16


def test_both_ends_read_the_one_contract(tmp_path):
    """The companion requests exactly the rates the autopilot serves, both from firmware_bridge.contract."""
    companion = AppSettings(vehicle=VEHICLE)
    assert dict(companion.stream_rates_hz) == dict(AutopilotSettings().rates_hz) == contract.STREAM_RATES_HZ
    assert contract.STREAM_RATES_HZ["HIGHRES_IMU"] == pytest.approx(1.0 / load_controller().sampling_period_s)
    assert min(contract.STREAM_RATES_HZ[n] for n in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")) >= 50.0
    assert companion.control_period_s == load_controller().sampling_period_s == core(tmp_path).period_s


def test_offboard_is_refused_without_a_setpoint_stream(tmp_path):
    ap = core(tmp_path, auto_engage=False)
    ack = ap.handle(command_long(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6))[0]
    assert ack.result == mavlink.MAV_RESULT_DENIED and not ap.offboard


def test_message_interval_requests_set_the_rates(tmp_path):
    ap = core(tmp_path)
    ack = ap.handle(command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 2500))[0]
    assert (ack.command, ack.result) == (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED)
    assert ap.rates_hz["HIGHRES_IMU"] == pytest.approx(400.0)
    ap.handle(command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1))
    assert ap.rates_hz["LOCAL_POSITION_NED"] == 0.0
    ack = ap.handle(command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 1e5))[0]
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED


def test_answers_what_a_ground_station_asks_on_discovery(tmp_path):
    ap = core(tmp_path)
    ack, version = ap.handle(command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert version.get_type() == "AUTOPILOT_VERSION" and version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    params = ap.handle(mavlink.MAVLink_param_request_list_message(1, 1))
    names = [p.param_id for p in params]
    assert "COM_OF_LOSS_T" in names and all(p.param_count == len(params) for p in params)
    (one,) = ap.handle(mavlink.MAVLink_param_request_read_message(1, 1, b"COM_OF_LOSS_T", -1))
    assert one.param_value == pytest.approx(1.0)
    assert ap.handle(command_long(31999))[0].result == mavlink.MAV_RESULT_UNSUPPORTED


def test_telemetry_at_rest_in_px4_frames(tmp_path):
    ap = core(tmp_path)
    msgs = ap.telemetry()
    assert list(msgs) == ["LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "HIGHRES_IMU"]
    assert msgs["LOCAL_POSITION_NED"].z == pytest.approx(-1.0)  # 1 m up
    assert msgs["HIGHRES_IMU"].zacc == pytest.approx(-G)
    q = msgs["ATTITUDE_QUATERNION"]
    assert (q.q1, q.q2, q.q3, q.q4) == pytest.approx((1.0, 0.0, 0.0, 0.0))


def test_auto_engage_after_the_stream_runs_and_the_stand_holds_the_vehicle_until_then(tmp_path):
    ap = core(tmp_path, auto_engage_after_s=0.1)
    zero = np.zeros(4)
    for k in range(30):
        ap.accept_command(actuator_message(zero, k))  # motors off: would fall if it flew
        if ap.engaged_at_s is None:
            np.testing.assert_array_equal(ap.plant.state[:3], [0.0, 0.0, 1.0])
        ap.step()
    assert ap.engaged_at_s == pytest.approx(0.1, abs=1e-9) and ap.armed and ap.offboard
    assert ap.plant.state[2] < 1.0  # flying free since then, with the motors at their minimum


def test_applied_commands_move_the_plant_as_the_thrust_model_says(tmp_path):
    ap = core(tmp_path, auto_engage_after_s=0.0)
    for k in range(100):  # hover command: the vehicle stays where it is
        ap.accept_command(actuator_message(hover_command(), k))
        ap.step()
    np.testing.assert_allclose(ap.plant.state[:3], [0.0, 0.0, 1.0], atol=1e-9)
    z0, t = ap.plant.state[2], 0.0
    for k in range(40):  # c = 0: thrust 0, clipped by the plant to u_min on each rotor
        ap.accept_command(actuator_message(np.zeros(4), k))
        ap.step()
        t += PERIOD
    accel = 4 * VEHICLE.thrust_min_n / VEHICLE.mass_kg - G
    assert ap.plant.state[2] - z0 == pytest.approx(0.5 * accel * t * t, rel=1e-6)


@pytest.mark.parametrize("action", ["hover", "cut"])
def test_offboard_loss_holds_the_last_command_then_applies_the_failsafe(tmp_path, action):
    ap = core(tmp_path, auto_engage_after_s=0.0, failsafe=FailsafeSettings(loss_timeout_s=0.05, action=action))
    last = np.array([0.3, 0.1, 0.2, 0.25])
    ap.accept_command(actuator_message(last, 0))
    ap.step()
    assert ap.offboard
    thrust = []
    for _ in range(20):  # no more commands
        thrust.append(ap.applied_thrust_n())
        ap.step()
    held = [k for k, u in enumerate(thrust) if np.allclose(u, ThrustModel(VEHICLE.thrust_max_n, VEHICLE.thrust_model_factor).thrust_n(last))]
    # held while its age is <= 0.05 s: the periods starting at 0.005, 0.010, ..., 0.050 s
    assert held == list(range(len(held))) and len(held) == 10
    after = np.zeros(4) if action == "cut" else np.full(4, VEHICLE.hover_thrust_n)
    np.testing.assert_allclose(thrust[len(held):], [after] * (len(thrust) - len(held)))
    assert not ap.offboard and ap.failsafe_at_s == pytest.approx(0.055, abs=1e-9)
    assert ap.armed == (action == "hover")


def test_corrupt_commands_are_rejected_and_the_previous_one_kept(tmp_path):
    ap = core(tmp_path)
    ap.accept_command(actuator_message(hover_command(), 0))
    bad = mavlink.MAVLink_set_actuator_control_target_message(5000, 0, 1, 1, [float("nan")] + [0.0] * 7)
    assert not ap.accept_command(bad)
    assert ap.counts["commands_rejected"] == 1
    np.testing.assert_allclose(ap.last_command, hover_command())


# ----------------------------------------------------------------------------- separate processes
def run_processes(autopilot_args, companion_args, tmp_path):
    """Start autopilot then companion; wait for the autopilot, SIGTERM the companion."""
    env = env_with_tests_on_path()
    ap = subprocess.Popen([sys.executable, "-m", "sim", "run", *autopilot_args], cwd=tmp_path, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    comp = subprocess.Popen([sys.executable, "-m", "companion", "run", *companion_args], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ap_out, ap_err = ap.communicate(timeout=PROCESS_TIMEOUT_S)
        comp.send_signal(signal.SIGTERM)
        comp_out, comp_err = comp.communicate(timeout=15)
    finally:
        for p in (ap, comp):
            if p.poll() is None:
                p.kill()
                p.wait()
    return (ap.returncode, ap_out, ap_err), (comp.returncode, comp_out, comp_err)


@pytest.mark.slow
def test_end_to_end_lockstep_flight_between_separate_processes(tmp_path):
    port = free_udp_port()
    scenario = write_scenario(tmp_path, duration_s=2.0, noise=True)
    (ap_rc, _, ap_err), (comp_rc, comp_out, comp_err) = run_processes(
        ["--scenario", str(scenario), "--lockstep", "--connect", f"udpout:127.0.0.1:{port}",
         "--tlog", "autopilot.tlog", "--summary-json", "summary.json", "--wait-for-companion", "30"],
        ["--connect", f"udpin:127.0.0.1:{port}", "--lockstep", "--controller", "test_autopilot:make_hover_controller",
         "--tlog", "companion.tlog", "--status-period", "0.5"],
        tmp_path,
    )
    assert ap_rc == 0, ap_err
    assert comp_rc == 0, comp_err  # SIGTERM is a clean shutdown
    summary = json.loads((tmp_path / "summary.json").read_text())
    cycles = round(2.0 / PERIOD)
    assert summary["sim_time_s"] == pytest.approx(2.0) and summary["cycles"] == cycles
    assert summary["lockstep_timeouts"] == 0 and summary["commands_rejected"] == 0
    assert summary["engaged_at_s"] == pytest.approx(0.1, abs=1e-9) and summary["failsafe_at_s"] is None
    assert summary["max_position_error_m"] < 0.02  # hover with noisy sensors under the PD
    assert "engaged at" in comp_out and "cycles" in comp_out and "latency_median_ms" in comp_out

    # the companion's tlog: every command answers one IMU sample, with its time stamp
    flight = read_tlog(tmp_path / "companion.tlog")
    imu_times = {round(s.time_s * 1e6) for s in flight.imu}
    command_times = [round(s.time_s * 1e6) for s in flight.motors]
    assert len(flight.imu) >= cycles and len(command_times) >= cycles
    assert set(command_times) <= imu_times
    assert flight.dropped == {}

    # pymavlink's own tool reads both tlogs
    mavlogdump = Path(sys.executable).parent / "mavlogdump.py"
    for name, wanted in (("companion.tlog", "SET_ACTUATOR_CONTROL_TARGET"), ("autopilot.tlog", "HIGHRES_IMU")):
        out = subprocess.run([sys.executable, str(mavlogdump), "--types", wanted, str(tmp_path / name)],
                             capture_output=True, text=True, timeout=60, check=True).stdout
        lines = [line for line in out.splitlines() if wanted in line]
        assert len(lines) >= cycles, out[-2000:]
    out = subprocess.run([sys.executable, str(mavlogdump), "--types", "HEARTBEAT", str(tmp_path / "companion.tlog")],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    assert "MAV_TYPE_ONBOARD_CONTROLLER" in out or "type : 18" in out
    assert "MAV_TYPE_QUADROTOR" in out or "type : 2," in out


def test_a_companion_slow_to_start_sees_the_same_complete_first_sample_however_long_it_takes(tmp_path):
    """Until the first command the lockstep autopilot repeats its first sample: one sample, sampled once,
    so that the sensors' seeded noise, and the flight after it, do not depend on the companion's start-up;
    and all three streams of it, also when a jittered schedule starts one of them later (at this seed the
    attitude is not due at 0 s: without it the companion never answered; at others the IMU is not)."""
    port = free_udp_port()
    path = write_scenario(tmp_path, noise=True)
    path.write_text(path.read_text().replace("seed: 11", "seed: 2")
                    + "telemetry: {imu_rate_hz: 160, attitude_rate_hz: 50, position_rate_hz: 50, jitter_s: 0.001}\n")
    settings = AutopilotSettings(url=f"udpout:127.0.0.1:{port}", wait_for_companion_s=1.0)
    autopilot = MockAutopilot(load_scenario(path), settings)
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=contract.COMPANION_SYSTEM_ID)
    runner = threading.Thread(target=autopilot.run)  # gives up after 1 s unanswered
    runner.start()
    samples = {name: [] for name in contract.TELEMETRY_MESSAGES}
    while runner.is_alive():
        msg = listener.recv_match(type=list(samples), blocking=True, timeout=0.3)
        if msg is not None:
            samples[msg.get_type()].append(msg.to_dict())
    runner.join()
    listener.close()
    for name, repeats in samples.items():
        assert len(repeats) >= 4, name  # re-sent every 0.2 s over the second
        assert all(s == repeats[0] for s in repeats), name


MAVSDK_CLIENT = """
import json, math, sys, time
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action.action import Action
from mavsdk.plugins.telemetry.telemetry import Telemetry

port = int(sys.argv[1])
sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
system = sdk.first_autopilot(20.0)
if system is None:
    print(json.dumps({"error": "no autopilot discovered"})); sys.exit(1)
telemetry = Telemetry(system)
out = {"connected": system.is_connected(), "armed_before": None}
deadline = time.monotonic() + 15
while time.monotonic() < deadline:
    q = telemetry.attitude_quaternion()
    pv = telemetry.position_velocity_ned()
    if q.timestamp_us and math.isfinite(pv.position.down_m) and pv.position.down_m != 0.0:
        break  # MAVSDK reports NaN until the first LOCAL_POSITION_NED
    time.sleep(0.1)
out["quaternion"] = [q.w, q.x, q.y, q.z]
out["position_ned"] = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
out["armed_before"] = telemetry.armed()
Action(system).arm()
deadline = time.monotonic() + 5
while time.monotonic() < deadline and not telemetry.armed():
    time.sleep(0.05)
out["armed_after"] = telemetry.armed()
print(json.dumps(out))
sys.stdout.flush()
sdk.destroy()
"""


@pytest.mark.slow
def test_mavsdk_discovers_the_mock_autopilot_and_reads_attitude_position_and_arming(tmp_path):
    port = free_udp_port()
    scenario = write_scenario(tmp_path, duration_s=30.0, noise=False, z=2.5)
    ap = subprocess.Popen(
        [sys.executable, "-m", "sim", "run", "--scenario", str(scenario), "--realtime", "--no-auto-engage",
         "--connect", f"udpout:127.0.0.1:{port}"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        client = subprocess.run([sys.executable, "-c", MAVSDK_CLIENT, str(port)], capture_output=True, text=True,
                                timeout=PROCESS_TIMEOUT_S, cwd=tmp_path)
    finally:
        ap.send_signal(signal.SIGTERM)
        try:
            ap.communicate(timeout=15)
        finally:
            if ap.poll() is None:
                ap.kill()
                ap.wait()
    assert client.returncode == 0, client.stdout + client.stderr
    result = json.loads(client.stdout.strip().splitlines()[-1])
    assert result["connected"]
    np.testing.assert_allclose(result["quaternion"], [1.0, 0.0, 0.0, 0.0], atol=1e-6)  # level, facing north
    np.testing.assert_allclose(result["position_ned"], [0.0, 0.0, -2.5], atol=1e-6)  # 2.5 m up
    assert result["armed_before"] is False and result["armed_after"] is True


# ----------------------------------------------------------------------------- companion loop, wire isolated
class ScriptedController(ThrustOnly):
    """Returns hover thrust, except NaN on the cycles listed in ``bad``; records engagements."""

    def __init__(self, vehicle, bad=()):
        self.hover = np.full(4, vehicle.hover_thrust_n)
        self.bad = set(bad)
        self.calls = 0
        self.engaged_at = []

    def engage(self, position_m, keep_diagnosis=False):
        self.engaged_at.append(np.array(position_m))

    def update(self, imu, attitude, position):
        self.calls += 1
        return np.full(4, np.nan) if self.calls in self.bad else self.hover * (1.0 + 0.01 * self.calls)

    def status(self):
        return {"residual_norm": 1e-6, "effectiveness": [1, 1, 1, 1], "equilibrium": "hover"}


def test_companion_engages_on_offboard_holds_on_bad_output_and_disengages():
    port = free_udp_port()
    controller = ScriptedController(VEHICLE, bad={2})
    app = CompanionApp(AppSettings(vehicle=VEHICLE, connect_url=f"udpin:127.0.0.1:{port}", status_period_s=0.0,
                                   max_duration_s=20.0, min_imu_rate_hz=0.0), controller, out=io.StringIO())
    worker = threading.Thread(target=app.run)
    worker.start()
    for _ in range(500):  # until the companion has bound its port (UDP sent before that is lost)
        if app.link.is_open:
            break
        worker.join(0.01)
    assert app.link.is_open
    autopilot = MavlinkLink(f"udpout:127.0.0.1:{port}", component_id=1, peer_component=191, heartbeat=None)

    def heartbeat(armed, offboard):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        autopilot.send(mavlink.MAVLink_heartbeat_message(2, 12, base, px4_custom_mode(6 if offboard else 3), 4, 3))

    def cycle(k, z=1.0):
        t = 0.005 * k
        autopilot.send(telemetry_msgs["pos"](PositionSample(t, np.array([0.5, -0.25, z]), np.zeros(3))))
        autopilot.send(telemetry_msgs["att"](AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.zeros(3))))
        autopilot.send(telemetry_msgs["imu"](ImuSample(t, np.array([0, 0, G]), np.zeros(3))))
        for _ in range(200):
            msg = autopilot.recv(0.01)
            if msg is not None and msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                assert msg.time_usec == round(t * 1e6)
                return decode_actuator_message(msg)
        raise AssertionError(f"no command for cycle {k}")

    telemetry_msgs = {"pos": telemetry.encode_local_position_ned, "att": telemetry.encode_attitude_quaternion,
                      "imu": telemetry.encode_highres_imu}
    model = ThrustModel(VEHICLE.thrust_max_n, VEHICLE.thrust_model_factor)
    try:
        with autopilot:
            heartbeat(armed=False, offboard=False)
            standby = cycle(0)
            np.testing.assert_allclose(standby, hover_command(), rtol=1e-6)  # streams before engaging
            assert controller.calls == 0
            heartbeat(armed=True, offboard=True)
            first = cycle(1)
            np.testing.assert_allclose(model.thrust_n(first), controller.hover * 1.01, rtol=1e-5)
            np.testing.assert_allclose(controller.engaged_at[0], [0.5, -0.25, 1.0], rtol=1e-6)  # reference = position now
            np.testing.assert_allclose(cycle(2), first, rtol=1e-7)  # NaN output: the last command is re-sent
            np.testing.assert_allclose(model.thrust_n(cycle(3)), controller.hover * 1.03, rtol=1e-5)
            heartbeat(armed=True, offboard=False)  # one heartbeat changes nothing: a change needs confirming
            np.testing.assert_allclose(model.thrust_n(cycle(4)), controller.hover * 1.04, rtol=1e-5)
            for k in (100, 200, 300, 400):  # 2 s on the autopilot's clock: the next heartbeat confirms it
                cycle(k)
            heartbeat(armed=True, offboard=False)
            np.testing.assert_allclose(cycle(401), hover_command(), rtol=1e-6)  # left offboard: disengaged
            heartbeat(armed=True, offboard=True)
            cycle(402, z=2.0)
            assert len(controller.engaged_at) == 2 and controller.engaged_at[1][2] == pytest.approx(2.0)
    finally:
        app.stop()
        worker.join(timeout=10)
    assert not worker.is_alive()
    assert app.summary.commands_held == 1 and app.summary.engagements == 2 and app.summary.cycles == 11
