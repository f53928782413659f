"""Bad input on the companion's port never moves the vehicle.

The link hears only the autopilot (its ids, at its pinned address) and sends to it alone;
decoded telemetry is checked against physical limits and time order; a refused sample
leaves the controller's state alone; every command is finite and in [0, 1]. Then the bar:
a hostile sender with its own socket at ~500 frames/s during a SITL flight of a rotor
fault, and Hypothesis driving generated frames through the real input path.
"""

import io
import json
import random
import socket
import time

import hostile
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from companion.app import AppSettings, CompanionApp
from companion.config import load_vehicle
from firmware_bridge import contract, telemetry
from firmware_bridge.link import MavlinkLink, companion_heartbeat, free_udp_port
from firmware_bridge.logs import read_tlog
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample
from firmware_bridge.validation import TelemetryLimits, TelemetryValidator
from sim.sitl import fly_sitl

VEHICLE = load_vehicle()
G = VEHICLE.gravity_mps2


# ----------------------------------------------------------------------------- identity
def test_the_companion_is_an_onboard_computer_not_a_ground_station():
    hb = companion_heartbeat()
    assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER != mavlink.MAV_TYPE_GCS
    assert (contract.COMPANION_SYSTEM_ID, contract.COMPANION_COMPONENT_ID) == (1, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER) == (1, 191)


# ----------------------------------------------------------------------------- the link, real sockets
def _udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    return s


def _imu_frame(t, system=1, component=1):
    return hostile.pack(telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, G]), np.zeros(3))), system, component)


def _received(sock):
    got = []
    while True:
        try:
            got.append(sock.recvfrom(65535)[0])
        except (TimeoutError, BlockingIOError):
            return got


def _collect(link, seconds=0.2):
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        msg = link.recv(0.01)
        if msg is not None:
            out.append(msg)
    return out


def test_only_the_pinned_autopilot_is_heard_and_answered():
    port = free_udp_port()
    autopilot, stranger = _udp(), _udp()
    to = ("127.0.0.1", port)
    try:
        with MavlinkLink(f"udpin:127.0.0.1:{port}") as link:
            # before the autopilot's HEARTBEAT nothing is heard, and nothing leaves
            stranger.sendto(_imu_frame(0.001), to)
            autopilot.sendto(_imu_frame(0.002), to)
            assert _collect(link, 0.1) == [] and link.stats.wrong_source == 2 and link.peer_address is None
            stranger.sendto(hostile.pack(hostile.heartbeat(), system=77), to)  # a foreign system's heartbeat pins nothing
            autopilot.sendto(hostile.pack(hostile.heartbeat()), to)
            got = _collect(link, 0.1)
            assert [m.get_type() for m in got] == ["HEARTBEAT"] and link.peer_address == autopilot.getsockname()
            # the autopilot's ids from another address, other ids from the pinned address: refused
            stranger.sendto(hostile.pack(hostile.heartbeat(armed=False)), to)
            stranger.sendto(_imu_frame(0.003), to)
            autopilot.sendto(_imu_frame(0.004, system=77), to)
            autopilot.sendto(_imu_frame(0.005), to)
            got = _collect(link, 0.1)
            assert [m.time_usec for m in got] == [5000] and link.peer.armed  # the pin did not move
            assert link.stats.wrong_source == 2 + 1 + 3
            link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
            time.sleep(0.05)
            assert _received(stranger) == []
            answers = _received(autopilot)
            assert answers and all(b[5:7] == bytes([1, 191]) for b in answers)  # the companion's heartbeat and command
    finally:
        autopilot.close()
        stranger.close()


def test_corrupt_bytes_are_counted_and_do_not_eat_the_next_datagram():
    port = free_udp_port()
    autopilot = _udp()
    to = ("127.0.0.1", port)
    try:
        with MavlinkLink(f"udpin:127.0.0.1:{port}", heartbeat=None) as link:
            autopilot.sendto(hostile.pack(hostile.heartbeat()), to)
            good = _imu_frame(0.01)
            autopilot.sendto(good[:20], to)  # truncated
            autopilot.sendto(good[:-1] + bytes([good[-1] ^ 0x5A]), to)  # wrong CRC
            autopilot.sendto(b"\xfd\xff" + bytes(range(40)), to)  # a header promising 255 bytes
            autopilot.sendto(_imu_frame(0.02), to)
            got = [m for m in _collect(link, 0.15) if m.get_type() == "HIGHRES_IMU"]
            assert [m.time_usec for m in got] == [20000]
            assert link.stats.bad_frame == 3
    finally:
        autopilot.close()


# ----------------------------------------------------------------------------- values and time
class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _imu(t, force=(0.0, 0.0, 9.81), rate=(0.0, 0.0, 0.0)):
    return ImuSample(t, np.array(force), np.array(rate))


def _kind(validator, sample):
    try:
        validator.check(sample)
    except telemetry.TelemetryError as exc:
        return exc.kind
    return None


def test_values_outside_the_vehicle_limits_are_refused():
    v = TelemetryValidator(TelemetryLimits(position_min_m=(-10, -10, -1), position_max_m=(10, 10, 20)))
    assert _kind(v, _imu(0.0)) is None
    assert _kind(v, _imu(0.1, force=(0.0, 0.0, 16.1 * 9.80665))) == "out_of_range"
    assert _kind(v, _imu(0.1, force=(0.0, 0.0, 15.9 * 9.80665))) is None
    assert _kind(v, _imu(0.2, rate=(0.0, 35.0, 0.0))) == "out_of_range"  # above 2000 deg/s
    assert _kind(v, _imu(0.2, rate=(0.0, 34.8, 0.0))) is None
    att = AttitudeSample(0.0, np.array([1.0, 0, 0, 0]), np.array([0.0, 0.0, -40.0]))
    assert _kind(v, att) == "out_of_range"
    pos = PositionSample(0.0, np.array([0.0, 10.5, 1.0]), np.zeros(3))
    assert _kind(v, pos) == "out_of_range"
    assert _kind(v, PositionSample(0.0, np.array([0.0, 9.5, 1.0]), np.array([0.0, 0.0, 101.0]))) == "out_of_range"
    assert _kind(v, PositionSample(0.0, np.array([0.0, 9.5, 1.0]), np.zeros(3))) is None
    with pytest.raises(ValueError, match="position box"):
        TelemetryLimits(position_min_m=(0, 0, 0), position_max_m=(1, 1, 0))


def test_quaternion_norm_nan_and_missing_bits_are_refused_by_the_decoders():
    def quat(*q):
        return mavlink.MAVLink_attitude_quaternion_message(0, *q, 0, 0, 0, [0] * 4)

    with pytest.raises(telemetry.TelemetryError) as exc:
        telemetry.decode(quat(3.0, 0, 0, 0))
    assert exc.value.kind == "quaternion_norm"
    with pytest.raises(telemetry.TelemetryError, match="norm 1.011"):
        telemetry.decode(quat(1.011, 0, 0, 0))
    telemetry.decode(quat(1.009, 0, 0, 0))  # within 1 %: float round-off, renormalised
    with pytest.raises(telemetry.TelemetryError) as exc:
        telemetry.decode(quat(float("nan"), 0, 0, 0))
    assert exc.value.kind == "non_finite"
    imu = telemetry.encode_highres_imu(_imu(0.0))
    imu.fields_updated = 0b111
    with pytest.raises(telemetry.TelemetryError) as exc:
        telemetry.decode(imu)
    assert exc.value.kind == "incomplete"


def test_time_stamps_must_advance_and_not_leap_ahead_and_a_stream_can_restart():
    clock = _Clock()
    v = TelemetryValidator(clock=clock)
    assert _kind(v, _imu(10.000)) is None
    assert _kind(v, _imu(10.000)) == "duplicate"
    assert _kind(v, _imu(9.995)) == "time_backwards"
    assert _kind(v, _imu(11.5)) == "time_future"  # 1.5 s ahead after no wall time: more than 1 s
    clock.t += 0.5
    assert _kind(v, _imu(11.5)) is None  # 1.5 s ahead after 0.5 s of wall time: within 1 s + 2 x 0.5 s
    assert _kind(v, _imu(1e6)) == "time_future"
    # the streams are separate: an attitude sample has its own time line
    assert _kind(v, AttitudeSample(0.5, np.array([1.0, 0, 0, 0]), np.zeros(3))) is None
    # an autopilot that restarts its clock: refused for resync_after_s, then followed
    for _ in range(4):  # 0.9 s of refusals (the first, of 1e6, counts as well)
        assert _kind(v, _imu(0.005)) == "time_backwards"
        clock.t += 0.3
    assert _kind(v, _imu(0.010)) is None and v.resyncs == 1
    assert _kind(v, _imu(0.015)) is None


class _QueueLink:
    """The app's link without sockets: records what is sent."""

    def __init__(self):
        self.sent = []
        self.last_arrival_perf_s = 0.0
        self.stats = type("S", (), {"wrong_source": 0, "bad_frame": 0})()

        class Peer:
            armed = offboard = True

            def describe(self):
                return "armed offboard"

        self.peer = Peer()

    def send(self, msg):
        self.sent.append(msg)


class _Recording:
    def __init__(self, output=None):
        self.seen = []
        self.output = output

    def engage(self, position_m):
        pass

    def update(self, imu, attitude, position):
        self.seen.append((imu, attitude, position))
        out = self.output(len(self.seen)) if self.output else np.full(4, VEHICLE.hover_thrust_n)
        if isinstance(out, Exception):
            raise out
        return out


def _app(controller):
    app = CompanionApp(AppSettings(vehicle=VEHICLE, engage_immediately=True, status_period_s=0.0, control_period_s=0.005, min_imu_rate_hz=0.0),
                       controller, out=io.StringIO())
    app.link = _QueueLink()
    return app


def _period(app, t, position=(0.0, 0.0, 1.0), quaternion=(1.0, 0, 0, 0), force=(0, 0, 9.81)):
    app._on_message(telemetry.encode_local_position_ned(PositionSample(t, np.array(position), np.zeros(3))), 0.0)
    app._on_message(mavlink.MAVLink_attitude_quaternion_message(round(t * 1e3), *quaternion, 0, 0, 0, [0] * 4), 0.0)  # NED
    app._on_message(telemetry.encode_highres_imu(_imu(t, force=force)), 0.0)


def test_a_refused_sample_leaves_the_controller_state_alone_and_the_previous_command_is_held():
    controller = _Recording(output=lambda n: np.full(4, VEHICLE.hover_thrust_n * (1.0 + 0.01 * n)))
    app = _app(controller)
    _period(app, 0.005)
    assert len(controller.seen) == 1
    first = app.link.sent[-1].controls[:4]
    _period(app, 0.010, position=(0.0, 0.0, 5000.0), quaternion=(3.0, 0, 0, 0), force=(0, 0, 1e4))
    assert len(controller.seen) == 1  # the IMU sample was refused: no cycle
    assert app.link.sent[-1].controls[:4] == first and app.link.sent[-1].time_usec == 10000  # held, answering it
    _period(app, 0.015)
    _, attitude, position = controller.seen[-1]
    assert position.position_m[2] == pytest.approx(1.0) and attitude.time_s == pytest.approx(0.015)
    assert app.rejections()["out_of_range"] == 2 and app.rejections()["quaternion_norm"] == 1
    assert app.summary.imu_rejected_held == 1 and app.summary.telemetry_rejected == 3


@pytest.mark.parametrize("output", [
    np.full(4, np.nan), np.array([1e9, -5.0, 1e300, -1e300]), np.ones(3), RuntimeError("solver blew up"), "thrust",
])
def test_every_command_sent_is_finite_and_in_range_whatever_the_controller_returns(output):
    app = _app(_Recording(output=lambda n: output if n % 2 == 0 else np.full(4, VEHICLE.hover_thrust_n)))
    for k in range(1, 7):
        _period(app, 0.005 * k)
    commands = [m for m in app.link.sent if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"]
    assert len(commands) == 6
    for m in commands:
        c = np.array(m.controls[:4])
        assert np.all(np.isfinite(c)) and np.all((c >= 0.0) & (c <= 1.0))
    clamped = isinstance(output, np.ndarray) and output.shape == (4,) and np.isfinite(output).all()
    assert app.summary.commands_held == (0 if clamped else 3)


# ----------------------------------------------------------------------------- the bar: an attacker during a SITL flight
def _max_position_error_m(out):
    truth = np.load(out / "truth.npz")
    return float(np.max(np.linalg.norm(truth["state"][:, :3] - truth["reference_position_m"], axis=1)))


@pytest.mark.slow
def test_a_hostile_sender_during_a_rotor_fault_does_not_move_the_vehicle(tmp_path):
    quiet = fly_sitl("single_fault", tmp_path / "quiet", echo=lambda *_: None, timeout_s=60.0)
    port = free_udp_port()
    attacker = hostile.HostileSender(port, rate_hz=500.0)
    attacker.start()
    try:
        attacked = fly_sitl("single_fault", tmp_path / "attacked", port=port, echo=lambda *_: None, timeout_s=60.0)
    finally:
        attacker.stop()
    flight_s = attacked["sitl"]["autopilot"]["wall_time_s"]
    assert attacker.sent >= 400 * flight_s, (attacker.sent, flight_s)
    assert attacker.received == 0  # the companion answered the autopilot alone
    for m in (quiet, attacked):
        assert not m["diverged"]
        a = m["sitl"]["autopilot"]
        assert a["lockstep_timeouts"] == 0 and a["commands_rejected"] == 0
    extra = _max_position_error_m(tmp_path / "attacked") - _max_position_error_m(tmp_path / "quiet")
    assert abs(extra) < 0.01
    assert attacked["rmse_m"] == pytest.approx(quiet["rmse_m"], abs=1e-4)
    motors = read_tlog(tmp_path / "attacked" / "companion.tlog").motors
    c = np.array([s.command for s in motors])
    assert len(c) >= 600 and np.all(np.isfinite(c)) and np.all((c >= 0.0) & (c <= 1.0))
    summary = (tmp_path / "attacked" / "companion.log").read_text()
    line = next(x for x in summary.splitlines() if x.startswith("rejected_by_kind"))
    counts = dict(kv.split("=") for kv in line.split()[1:])
    assert int(counts["wrong_source"]) >= 400 * flight_s  # the attack while the companion listened: heard and refused
    print(json.dumps({"attack_frames_sent": attacker.sent, "flight_wall_s": flight_s, "refused": counts,
                      "max_position_error_quiet_m": _max_position_error_m(tmp_path / "quiet"), "extra_error_m": extra}))


# ----------------------------------------------------------------------------- fuzzing the real input path
FUZZ_FRAMES = 10_000


@pytest.mark.slow
def test_fuzzed_frames_through_the_input_path_raise_nothing_and_every_command_is_in_range():
    totals = {"frames": 0, "commands": 0, "rejected": {}}

    @settings(max_examples=FUZZ_FRAMES // 45, derandomize=True, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(st.lists(hostile.ITEMS, min_size=30, max_size=60))
    def drive(items):
        harness = hostile.FuzzHarness()
        hostile.run_items(harness, items)
        totals["frames"] += harness.frames
        totals["commands"] += harness.commands
        for k, n in harness.rejections().items():
            totals["rejected"][k] = totals["rejected"].get(k, 0) + n

    drive()
    print(json.dumps(totals))
    assert totals["frames"] >= 0.8 * FUZZ_FRAMES and totals["commands"] > 1000
    for kind in telemetry.REJECTION_KINDS:
        assert totals["rejected"][kind] > 0, kind  # every kind of refusal was exercised


def test_hostile_mix_is_what_the_attack_sends():
    """The bar test's mix, decoded: garbage, corrupt frames, NaN and (3, 0, 0, 0) from 1/1, system 77."""
    rng = random.Random(3)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    sources, bad, quats = set(), 0, 0
    for _ in range(600):
        for m in parser.parse_buffer(hostile.hostile_datagram(rng, 1.0)) or []:
            if m.get_type() == "BAD_DATA":
                bad += 1
                continue
            sources.add(m.get_srcSystem())
            quats += m.get_type() == "ATTITUDE_QUATERNION" and m.q1 == 3.0
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
    assert {1, 77} <= sources and bad > 50 and quats > 50
