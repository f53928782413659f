"""Reliability: MAVLink 2 signing, link loss both ways, gaps in the IMU, solver health.

Signing is checked by the link itself (a forged frame moves no stream's time stamp); the
companion predicts over short telemetry gaps, stops commanding past the limit so that the
autopilot's failsafe acts, and re-engages with the diagnosis kept; the diagnosis does not
learn from the gyro difference over a gap; NMPC fallback episodes are counted and sent as
STATUSTEXT. The SITL tests cut and restore each direction, lose datagrams at random and in
bursts, in lockstep; one real-time flight shows the prediction over a short cut.
"""

import dataclasses
import io
import os
import socket
import struct
import threading
import time
from types import SimpleNamespace

import hostile
import numpy as np
import pytest
from fakes import RecordingLink
from pymavlink.dialects.v20 import common as mavlink
from test_bridge import verified_signature

from companion import model
from companion.app import AppSettings, CompanionApp, failsafe_problems
from companion.config import load_controller, load_vehicle
from companion.controller import CycleReport, Mode, SolverHealth
from companion.diagnosis import FaultDiagnosis
from firmware_bridge import telemetry
from firmware_bridge.link import MavlinkLink, SigningKeyError, free_udp_port, load_signing_key, signing_timestamp
from firmware_bridge.link_protocol import ParameterReader
from firmware_bridge.logs import read_tlog
from firmware_bridge.motors import ThrustModel, actuator_message
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample
from sim.autopilot import AutopilotCore, AutopilotSettings, FailsafeSettings, LinkFaults, LinkFaultSettings
from sim.scenario import load_scenario
from sim.sitl import fly_sitl

VEHICLE = load_vehicle()
G = VEHICLE.gravity_mps2
PERIOD = 0.005


@pytest.fixture
def key_file(tmp_path):
    path = tmp_path / "signing.key"
    path.write_bytes(os.urandom(32))
    path.chmod(0o600)
    return path


# ----------------------------------------------------------------------------- signing, the link
def test_signing_keys_are_32_bytes_raw_or_hex_and_a_bad_file_is_named(tmp_path):
    raw = os.urandom(32)
    (tmp_path / "raw.key").write_bytes(raw)
    (tmp_path / "hex.key").write_text(raw.hex() + "\n")
    assert load_signing_key(tmp_path / "raw.key") == raw == load_signing_key(tmp_path / "hex.key")
    (tmp_path / "short.key").write_bytes(b"x" * 31)
    with pytest.raises(SigningKeyError, match="short.key.*32 raw bytes or 64 hex digits"):
        load_signing_key(tmp_path / "short.key")
    (tmp_path / "zero.key").write_bytes(bytes(32))
    with pytest.raises(SigningKeyError, match="all zero"):
        load_signing_key(tmp_path / "zero.key")
    with pytest.raises(SigningKeyError, match="missing.key: cannot read"):
        load_signing_key(tmp_path / "missing.key")
    assert isinstance(SigningKeyError("x"), ValueError)  # the command lines report it in one line


class _Pipe:
    """A datagram transport that hands out queued (bytes, address) with an arrival stamp and records what is sent."""

    datagrams = True

    def __init__(self, address=("127.0.0.1", 14580)):
        self.peer_address = None
        self.queue, self.out, self.address = [], [], address

    def pin(self, address):
        self.peer_address = address

    def recv(self, timeout_s):
        if not self.queue:
            return None
        data, address = self.queue.pop(0)
        return data, address, time.time_ns()

    def send(self, buf):
        self.out.append(bytes(buf))
        return True

    def close(self):
        pass


def _signed(msg, key, system=1, component=1, timestamp=None, link_id=0):
    enc = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    enc.signing.secret_key, enc.signing.link_id, enc.signing.sign_outgoing = key, link_id, True
    enc.signing.timestamp = signing_timestamp() if timestamp is None else timestamp
    return bytes(msg.pack(enc))


def _imu(t):
    return telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, G]), np.zeros(3)))


def _companion_link(key):
    pipe = _Pipe()
    link = MavlinkLink("udpin:127.0.0.1:1", signing_key=key, heartbeat=None).connect(pipe)
    return link, pipe


def _heard(link, pipe, frames):
    for f in frames:
        pipe.queue.append((f, pipe.address))
    out = []
    while pipe.queue or link._inbox:
        m = link.recv(0.0)
        if m is not None:
            out.append(m)
    return out


def test_a_signing_link_hears_only_signed_frames_and_an_unsigned_heartbeat_changes_nothing():
    key, other = os.urandom(32), os.urandom(32)
    link, pipe = _companion_link(key)
    # unsigned telemetry, a wrongly signed heartbeat and an unsigned armed + offboard heartbeat: nothing pins
    got = _heard(link, pipe, [hostile.pack(_imu(0.001)), _signed(hostile.heartbeat(), other), hostile.pack(hostile.heartbeat())])
    assert got == [] and link.peer_address is None and link.peer.heartbeats == 0 and not link.peer.armed
    assert (link.stats.unsigned, link.stats.bad_signature, link.stats.unsigned_accepted) == (1, 1, 1)
    # the genuine, signed heartbeat (disarmed) pins; a later unsigned armed one does not change the view
    got = _heard(link, pipe, [_signed(hostile.heartbeat(armed=False), key), hostile.pack(hostile.heartbeat(armed=True))])
    assert [m._signed for m in got] == [True, False]  # both delivered, the unsigned one changes nothing:
    assert link.peer_address == pipe.address and link.peer.heartbeats == 1 and not link.peer.armed
    genuine = _signed(_imu(0.002), key)
    got = _heard(link, pipe, [genuine, genuine, _signed(_imu(0.003), other), hostile.pack(_imu(0.004))])
    assert [m.time_usec for m in got if m.get_type() == "HIGHRES_IMU"] == [2000]
    assert (link.stats.replayed, link.stats.bad_signature, link.stats.unsigned) == (1, 2, 2)
    # what the link sends is signed, and the genuine peer's key verifies it
    link.send(actuator_message(np.full(4, 0.5), 2000))
    frame = pipe.out[-1]
    assert frame[2] & 0x01
    parser = mavlink.MAVLink(None)
    parser.signing.secret_key = key
    assert parser.parse_char(frame).get_type() == "SET_ACTUATOR_CONTROL_TARGET" and parser.signing.goodsig_count == 1


def test_a_forged_frame_with_a_huge_time_stamp_does_not_lock_out_the_genuine_stream():
    key = os.urandom(32)
    now = signing_timestamp()
    forged = _signed(_imu(0.010), os.urandom(32), timestamp=2**48 - 1)  # the genuine stream's ids and link id
    genuine = [_signed(_imu(0.010 + 0.005 * k), key, timestamp=now + 10 * k) for k in range(1, 4)]
    beat = _signed(hostile.heartbeat(), key, timestamp=now)
    link, pipe = _companion_link(key)
    got = _heard(link, pipe, [beat, forged, *genuine])
    assert [m.time_usec for m in got if m.get_type() == "HIGHRES_IMU"] == [15000, 20000, 25000]
    assert link.stats.bad_signature == 1 and link.stats.replayed == 0
    # why the link checks signatures itself: pymavlink's own check records the forged time stamp
    # first, and then refuses every genuine frame of that stream as a replay
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    parser.signing.secret_key = key
    types = [m.get_type() for f in (beat, forged, *genuine) for m in (parser.parse_buffer(f) or [])]
    assert types.count("HIGHRES_IMU") == 0


def test_a_replayed_stream_older_than_a_minute_is_refused_and_a_new_one_accepted():
    key = os.urandom(32)
    link, pipe = _companion_link(key)
    old = signing_timestamp() - 61 * 100_000
    got = _heard(link, pipe, [_signed(hostile.heartbeat(), key, timestamp=old), _signed(hostile.heartbeat(), key)])
    assert link.stats.replayed == 1 and link.peer.heartbeats == 1 and len(got) == 1


# ----------------------------------------------------------------------------- signing, a SITL flight
class _Forger(threading.Thread):
    """A third party with its own socket: forged telemetry and heartbeats (unsigned, wrong key) to
    ``telemetry_to``, forged zero-thrust SET_ACTUATOR_CONTROL_TARGET to ``commands_to``."""

    def __init__(self, telemetry_to=None, commands_to=None, rate_hz=400.0):
        super().__init__(daemon=True)
        self.telemetry_to, self.commands_to, self.rate_hz = telemetry_to, commands_to, rate_hz
        self.key = os.urandom(32)
        self.sent = 0
        self._stop_event = threading.Event()

    def run(self):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        k = 0
        try:
            while not self._stop_event.is_set():
                k += 1
                t = 0.005 * k
                if self.telemetry_to is not None:
                    pos = telemetry.encode_local_position_ned(PositionSample(t, np.array([5.0, 0.0, 1.0]), np.zeros(3)))
                    for frame in (hostile.pack(hostile.heartbeat()), hostile.pack(_imu(t)), hostile.pack(pos),
                                  _signed(pos, self.key), _signed(hostile.heartbeat(), self.key)):
                        sock.sendto(frame, self.telemetry_to)
                        self.sent += 1
                if self.commands_to is not None:
                    off = actuator_message(np.zeros(4), int(t * 1e6))
                    beat = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
                    for frame in (hostile.pack(beat, 1, 191), hostile.pack(off, 1, 191), _signed(off, self.key, 1, 191)):
                        sock.sendto(frame, self.commands_to)
                        self.sent += 1
                time.sleep(1.0 / self.rate_hz)
        finally:
            sock.close()

    def stop(self):
        self._stop_event.set()
        self.join(timeout=5)


def _truth_error_m(folder):
    truth = np.load(folder / "truth.npz")
    return float(np.max(np.linalg.norm(truth["state"][:, :3] - truth["reference_position_m"], axis=1)))


def _summary(folder):
    """The companion's end-of-run summary (its log's last table) as {key: text}."""
    rows = {}
    for line in (folder / "companion.log").read_text().splitlines():
        parts = line.split(None, 1)
        if len(parts) == 2 and parts[0].isidentifier() and not line.startswith(("INFO", "WARNING", "ERROR")):
            rows[parts[0]] = parts[1].strip()
    return rows


@pytest.mark.slow
@pytest.mark.truth("regression", "a signed flight under forged frames equals the quiet flight")
def test_forged_commands_and_telemetry_during_a_signed_flight_are_refused_and_change_nothing(tmp_path, key_file):
    quiet = fly_sitl("single_fault", tmp_path / "quiet", echo=lambda *_: None, timeout_s=60.0, signing_key=key_file)
    # the forger speaks before the autopilot and all through the flight: without signing its
    # heartbeat would pin it (telemetry) or the autopilot would apply its zero thrust (commands)
    results = {}
    for name, listens in (("telemetry", False), ("commands", True)):
        port = free_udp_port()
        target = ("127.0.0.1", port)
        forger = _Forger(telemetry_to=None if listens else target, commands_to=target if listens else None)
        forger.start()
        try:
            results[name] = fly_sitl("single_fault", tmp_path / name, port=port, echo=lambda *_: None, timeout_s=60.0,
                                     signing_key=key_file, autopilot_listens=listens)
        finally:
            forger.stop()
        assert forger.sent > 1000, forger.sent
    for name, m in (("quiet", quiet), *results.items()):
        assert not m["diverged"], name
        a = m["sitl"]["autopilot"]
        assert a["lockstep_timeouts"] == 0 and a["failsafe_at_s"] is None, name
        assert abs(_truth_error_m(tmp_path / name) - _truth_error_m(tmp_path / "quiet")) < 1e-3, name
        assert m["rmse_m"] == pytest.approx(quiet["rmse_m"], abs=1e-4), name
    rejected = results["commands"]["sitl"]["autopilot"]["rejected_by_signing"]
    assert rejected["unsigned"] > 100 and rejected["bad_signature"] > 50
    counts = {k: int(v) for k, v in (kv.split("=") for kv in _summary(tmp_path / "telemetry")["rejected_by_kind"].split())}
    # unsigned and wrongly signed frames are refused as such until the autopilot is heard and pinned
    # (how long that takes varies: 74 .. 492 of each measured), from another address afterwards
    assert counts["unsigned"] > 0 and counts["bad_signature"] > 0, counts
    assert counts["unsigned"] + counts["bad_signature"] + counts["wrong_source"] > 1000, counts
    # every frame either side sent was signed, with the key: each record's signed flag, signature block and
    # signature (pymavlink's algorithm, recomputed in tests/test_bridge.py)
    key = load_signing_key(key_file)
    for name in ("companion.tlog", "autopilot.tlog"):
        path = tmp_path / "quiet" / name
        assert read_tlog(path).motors or name == "autopilot.tlog"
        frames = _tlog_frames(path.read_bytes())
        assert len(frames) > 100
        sent = [f for f in frames if (f[5], f[6]) == ((1, 191) if name == "companion.tlog" else (1, 1))]
        assert sent and all(verified_signature(f, key) for f in sent), name


def _tlog_frames(data: bytes) -> list[bytes]:
    """The MAVLink 2 frames of a tlog (8-byte time stamp, then the frame), each with its signature block."""
    frames, i = [], 0
    while i < len(data):
        frame_start = i + 8
        assert data[frame_start] == 0xFD, f"byte {frame_start}: not a MAVLink 2 frame"
        length = 12 + data[frame_start + 1] + (13 if data[frame_start + 2] & 0x01 else 0)
        frames.append(data[frame_start:frame_start + length])
        i = frame_start + length
    return frames


# ----------------------------------------------------------------------------- the diagnosis across a gap
def test_a_gap_in_the_imu_is_not_an_angular_acceleration():
    diagnosis = FaultDiagnosis(VEHICLE, load_controller().diagnosis)
    hover = np.full(4, VEHICLE.hover_thrust_n)
    force = np.array([0.0, 0.0, G])
    t = 0.0
    for _ in range(100):
        t += PERIOD
        diagnosis.update(ImuSample(t, force, np.zeros(3)), hover)
    before = diagnosis.effectiveness
    # 0.2 s without samples, during which the vehicle turned: the rates differ by 1 rad/s across the
    # gap (0.2 s later: 5 rad/s^2, a 6e-3 N m roll torque read as a rotor fault if taken as one)
    t += 0.2
    m = diagnosis.update(ImuSample(t, force, np.array([1.0, -0.5, 0.3])), hover)
    np.testing.assert_array_equal(m, before)
    assert diagnosis.gaps == 1
    for _ in range(200):
        t += PERIOD
        diagnosis.update(ImuSample(t, force, np.array([1.0, -0.5, 0.3])), hover)
    assert diagnosis.events == []
    # one lost sample (twice the interval) is no gap: it is learnt from
    t += 2 * PERIOD
    diagnosis.update(ImuSample(t, force, np.array([1.0, -0.5, 0.3])), hover)
    assert diagnosis.gaps == 1 and diagnosis.sample_interval_s == pytest.approx(2 * PERIOD)
    # a gap the caller marks (the samples before were predicted): one period, yet not learnt from
    before = diagnosis.effectiveness
    diagnosis.mark_gap()
    t += PERIOD
    m = diagnosis.update(ImuSample(t, force, np.array([0.0, 0.0, 0.0])), hover)
    np.testing.assert_array_equal(m, before)
    assert diagnosis.gaps == 2


def test_one_short_imu_interval_does_not_freeze_the_diagnosis():
    """A sample stamped late and the next on time give one short interval (1 ms of 5): judged
    against it, every later 5 ms interval would be a gap and m_hat would never move again."""
    diagnosis = FaultDiagnosis(VEHICLE, load_controller().diagnosis)
    hover = np.full(4, VEHICLE.hover_thrust_n)
    t = 0.0
    for _ in range(100):
        t += PERIOD
        diagnosis.update(ImuSample(t, np.array([0.0, 0.0, G]), np.zeros(3)), hover)
    t += 0.001
    diagnosis.update(ImuSample(t, np.array([0.0, 0.0, G]), np.zeros(3)), hover)
    # rotor 1 at 0.6 from here on: the specific force and the roll/pitch acceleration of the lost thrust
    m_true = np.array([0.6, 1.0, 1.0, 1.0])
    rate = np.zeros(3)
    for _ in range(100):
        t += PERIOD
        rate = rate + PERIOD * np.asarray(model.angular_acceleration(rate, hover, m_true, VEHICLE))
        force = np.asarray(model.specific_force_body(hover, m_true, VEHICLE))
        diagnosis.update(ImuSample(t, force, rate), hover)
    assert diagnosis.gaps == 1  # the 5 ms interval after the 1 ms one, and no more
    assert diagnosis.sample_interval_s == pytest.approx(PERIOD)
    assert diagnosis.effectiveness[0] == pytest.approx(0.6, abs=0.05)
    assert [e.rotor for e in diagnosis.events] == [1]


# ----------------------------------------------------------------------------- the companion, no sockets
class _Controller:
    """Hover thrust; records engagements (with their keywords), the samples it is given and what the loop
    told it with them (gaps, skips, the command delay); reports the NMPC health it is set to."""

    def __init__(self):
        self.engagements, self.seen, self.gaps_marked, self.skips_marked = [], [], [], []
        self.command_delay_s = None  # the command delay the companion told the last cycle
        self.nmpc = SimpleNamespace(last=SimpleNamespace(unsolved=False), budget_count=0)  # the health to report
        self.rotor_thrust_n = None  # the lagged rotor thrusts to report (N; None: no motor lag)

    def engage(self, position_m, keep_diagnosis=False):
        self.engagements.append(keep_diagnosis)

    command = np.full(4, VEHICLE.hover_thrust_n)  # what every update returns, N

    def update(self, imu, attitude, position):
        self.seen.append((imu, attitude, position))
        return self.command.copy()

    def after_command(self):
        pass

    def cycle(self, imu, attitude, position, inputs):
        if inputs.after_gap:
            self.gaps_marked.append(len(self.seen))
        if not inputs.learn:
            self.skips_marked.append(len(self.seen))
        self.command_delay_s = inputs.command_delay_s
        u = self.update(imu, attitude, position)
        health = SolverHealth(active=True, accepted=not self.nmpc.last.unsolved, budget_cuts=self.nmpc.budget_count)
        return u, CycleReport(imu.time_s, Mode.NMPC, m_hat=(1.0, 1.0, 1.0, 1.0), mass_kg=VEHICLE.mass_kg, solver=health,
                              rotor_thrust_n=self.rotor_thrust_n)


def _app(controller, min_imu_rate_hz=0.0, vehicle=VEHICLE, lockstep=False):
    app = CompanionApp(AppSettings(vehicle=vehicle, engage_immediately=True, status_period_s=0.0, control_period_s=PERIOD,
                                   min_imu_rate_hz=min_imu_rate_hz, read_failsafe_params=False, lockstep=lockstep),
                       controller, out=io.StringIO())
    app.link = RecordingLink()
    return app


def _period(app, t, arrival_s=None):
    """One period of telemetry stamped ``t`` (s), arrived at ``arrival_s`` (perf_counter s; default now)."""
    for msg in (telemetry.encode_local_position_ned(PositionSample(t, np.array([0.0, 0.0, 1.0]), np.zeros(3))),
                telemetry.encode_attitude_quaternion(AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.zeros(3))),
                telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, G]), np.zeros(3)))):
        arrival = time.perf_counter() if arrival_s is None else arrival_s
        if msg.get_type() == "HIGHRES_IMU":
            app._note_imu_stamp(t, arrival)
        app._on_message(msg, arrival)


def _fly_real_time(app, seconds, t0=0.0):
    """Feed one period of telemetry per period of wall time (the autopilot's clock at wall pace)."""
    t = t0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t += PERIOD
        _period(app, t)
        time.sleep(PERIOD)
    return t


@pytest.mark.realtime
def test_a_short_gap_is_flown_on_the_prediction_and_a_long_one_stops_the_commands_until_telemetry_returns():
    controller = _Controller()
    app = _app(controller)
    t = _fly_real_time(app, 0.2)
    assert app.engaged and controller.engagements == [False]
    n = len(app.link.commands())
    last = app._last_imu_wall_s
    app._watch_telemetry(last + 0.0149)  # under three periods: nothing yet
    assert len(app.link.commands()) == n
    # woken five periods on: one predicted cycle, at t + 5 periods on the autopilot's time line (the periods
    # this loop slept through get none: their commands would reach the motors only now), then one per period
    app._watch_telemetry(last + 0.0251)
    app._watch_telemetry(last + 0.0301)
    app._watch_telemetry(last + 0.0302)
    predicted = app.link.commands()[n:]
    assert [c.time_usec for c in predicted] == [round((t + PERIOD * k) * 1e6) for k in (5, 6)]
    assert app.summary.predicted_cycles == 2 and [s[0].time_s for s in controller.seen[-2:]] == pytest.approx(
        [t + PERIOD * k for k in (5, 6)])
    imu, attitude, position = controller.seen[-1]
    assert position.position_m[2] == pytest.approx(1.0, abs=1e-6)  # hover thrust: the model holds the hover
    assert controller.gaps_marked == []
    # the diagnosis learns nothing from a predicted sample: each is a skip
    assert controller.skips_marked[-2:] == list(range(len(controller.seen) - 2, len(controller.seen)))
    # a measured sample after the predicted ones is a gap for the diagnosis
    _period(app, t + 7 * PERIOD)
    assert controller.gaps_marked == [len(controller.seen) - 1]
    last = app._last_imu_wall_s
    app._watch_telemetry(last + 0.101)  # past the limit: commanding stops
    assert not app.engaged and app.summary.telemetry_losses == 1
    n = len(app.link.commands())
    app._watch_telemetry(last + 0.5)
    assert len(app.link.commands()) == n
    texts = [m.text for m in app.link.sent if m.get_type() == "STATUSTEXT"]
    assert any("telemetry lost" in x for x in texts)
    # telemetry back: re-engaged with a fresh reference, the diagnosis kept
    _fly_real_time(app, 0.05, t + 0.5)
    assert app.engaged and controller.engagements == [False, True] and app.summary.engagements == 2
    assert "telemetry back" in app.out.getvalue()


@pytest.mark.realtime
def test_a_gap_is_predicted_with_the_command_the_motors_flew_meanwhile():
    """The loop wakes five periods into a gap: no command has reached the motors since the last
    sample's. The prediction flies that one over the whole span; predicting with commands sent only
    now put it 0.74 rad/s off the measured roll rate after a 20 ms autopilot stall (stall-burst
    records), and the NMPC's answer to the step rocked the vehicle."""
    controller = _Controller()
    roll = VEHICLE.hover_thrust_n + np.array([-0.2, 0.2, 0.2, -0.2])  # left rotors (2, 3) up: +x torque
    controller.command = roll
    app = _app(controller)
    t = _fly_real_time(app, 0.2)
    controller.command = np.full(4, VEHICLE.hover_thrust_n)  # what the predicted cycles answer
    app._watch_telemetry(app._last_imu_wall_s + 0.0251)
    x = np.concatenate([[0.0, 0.0, 1.0], np.zeros(6), [1.0, 0.0, 0.0, 0.0]])
    for _ in range(5):
        x = np.asarray(model.rk4_step(x, roll, np.ones(4), PERIOD, VEHICLE), dtype=float).ravel()
    imu, attitude, position = controller.seen[-1]
    assert imu.time_s == pytest.approx(t + 5 * PERIOD)
    assert x[6] > 0.3  # 25 ms of 0.066 N m about x
    np.testing.assert_allclose(imu.rate_radps, x[model.RATE], rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(attitude.quaternion, x[model.QUATERNION], atol=1e-6)


@pytest.mark.realtime
def test_a_lagged_vehicle_is_predicted_from_the_controllers_rotor_thrusts():
    """With a motor lag the rotors fly toward the last command from the thrusts the controller's lag
    model gives (its cycle report's rotor_thrust_n), as the controller itself models them."""
    lagged = dataclasses.replace(VEHICLE, motor_time_constant_s=0.03)
    controller = _Controller()
    roll = lagged.hover_thrust_n + np.array([-0.2, 0.2, 0.2, -0.2])
    controller.command = roll
    hover = np.full(4, lagged.hover_thrust_n)
    controller.rotor_thrust_n = tuple(hover.tolist())
    app = _app(controller, vehicle=lagged)
    t = _fly_real_time(app, 0.2)
    app._watch_telemetry(app._last_imu_wall_s + 0.0251)
    x = np.concatenate([[0.0, 0.0, 1.0], np.zeros(6), [1.0, 0.0, 0.0, 0.0], hover])
    for _ in range(5):
        x = np.asarray(model.actuated_rk4_step(x, roll, np.ones(4), PERIOD, lagged), dtype=float).ravel()
    imu = controller.seen[-1][0]
    assert imu.time_s == pytest.approx(t + 5 * PERIOD)
    assert 0.05 < x[6] < 0.2  # the rotors only part of the way to the roll command
    np.testing.assert_allclose(imu.rate_radps, x[model.RATE], rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(imu.specific_force_mps2, model.specific_force_body(x[13:], np.ones(4), lagged), rtol=1e-6)


@pytest.mark.realtime
def test_a_sample_older_than_the_prediction_is_held_and_the_prediction_goes_on_from_where_it_was():
    """A starved autopilot catching up sends samples the prediction has already passed. Each is
    answered with the last command; a gap after it is predicted on from the prediction's own time,
    never from the older sample (measured in a soak: the NMPC refused the earlier time, 'time went
    backwards', and flew its fallback for 8 cycles)."""
    controller = _Controller()
    app = _app(controller)
    t = _fly_real_time(app, 0.2)
    app._watch_telemetry(app._last_imu_wall_s + 0.0251)  # a predicted cycle: the controller at t + 5 periods
    assert app.summary.predicted_cycles == 1 and controller.seen[-1][0].time_s == pytest.approx(t + 5 * PERIOD)
    _period(app, t + 2 * PERIOD)  # a measured sample from inside the predicted stretch
    assert app.summary.imu_held_after_prediction == 1
    app._watch_telemetry(app._last_imu_wall_s + 0.0251)  # another gap
    times = [s[0].time_s for s in controller.seen]
    assert all(b > a for a, b in zip(times, times[1:])), times[-8:]
    assert times[-1] == pytest.approx(t + 7 * PERIOD)  # on from t + 5 periods by the gap's age
    assert app.summary.predicted_cycles == 2


@pytest.mark.realtime
def test_after_a_loss_it_re_engages_at_once_on_the_first_sample_with_attitude_and_position_measured_after_the_gap():
    """No standby hover thrust to a flying vehicle meanwhile, no IMU rate judged across the gap (150 Hz
    minimum here: over the last second, gap included, the stamps give about 60 Hz), no stale state."""
    controller = _Controller()
    app = _app(controller, min_imu_rate_hz=150.0)
    t = _fly_real_time(app, 0.3)
    assert app.engaged and controller.engagements == [False]
    app._watch_telemetry(app._last_imu_wall_s + 0.101)
    assert not app.engaged and app.summary.telemetry_losses == 1
    n = len(app.link.commands())
    t += 0.7  # back 0.7 s later: first an IMU sample alone, attitude and position still from before the gap
    imu = telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, G]), np.zeros(3)))
    app._note_imu_stamp(t)
    app._on_message(imu, time.perf_counter())
    # answered all the same, with the standby command (not engaged yet): every valid sample gets an answer
    assert not app.engaged and len(app.link.commands()) == n + 1 and app.summary.reengage_waits == 1
    assert list(app.link.commands()[-1].controls[:4]) == pytest.approx(list(app._standby))
    assert app.imu_rate_hz() < 150.0
    # then the vehicle's attitude and position of after the gap, 0.3 m lower, and the next IMU sample
    t += PERIOD
    app._on_message(telemetry.encode_local_position_ned(PositionSample(t, np.array([0.0, 0.0, 0.7]), np.zeros(3))), time.perf_counter())
    app._on_message(telemetry.encode_attitude_quaternion(AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.zeros(3))), time.perf_counter())
    app._note_imu_stamp(t)
    app._on_message(telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, G]), np.zeros(3))), time.perf_counter())
    assert app.engaged and controller.engagements == [False, True]
    assert "engaged at [0.0, 0.0, 0.7] m" in app.out.getvalue()
    assert len(app.link.commands()) == n + 2 and controller.seen[-1][2].position_m[2] == pytest.approx(0.7)


class _StallingController(_Controller):
    """Its first update after ``stall_after`` samples takes ``stall_s`` of wall time, while the
    autopilot keeps sending (``arrivals`` fills the link's queue meanwhile)."""

    def __init__(self, stall_after, stall_s, arrivals):
        super().__init__()
        self.stall_after, self.stall_s, self.arrivals = stall_after, stall_s, arrivals

    def update(self, imu, attitude, position):
        if len(self.seen) == self.stall_after:
            time.sleep(self.stall_s)
            self.arrivals()
        return super().update(imu, attitude, position)


@pytest.mark.realtime
def test_a_stall_of_the_companion_while_telemetry_keeps_arriving_is_no_telemetry_loss():
    queue = []
    t = [0.0]

    def arrive(n=1):
        for _ in range(n):
            t[0] += PERIOD
            queue.extend((telemetry.encode_local_position_ned(PositionSample(t[0], np.array([0.0, 0.0, 1.0]), np.zeros(3))),
                          telemetry.encode_attitude_quaternion(AttitudeSample(t[0], np.array([1.0, 0, 0, 0]), np.zeros(3))),
                          telemetry.encode_highres_imu(ImuSample(t[0], np.array([0.0, 0.0, G]), np.zeros(3)))))

    controller = _StallingController(stall_after=30, stall_s=0.3, arrivals=lambda: arrive(60))
    app = _app(controller)
    app.link.recv = lambda timeout_s=0.0: queue.pop(0) if queue else None
    for _ in range(40):  # 0.2 s at wall pace, then a cycle that takes 0.3 s (0.3 s of telemetry queued meanwhile)
        arrive()
        app._drain_arrived()
        app._watch_telemetry(time.monotonic())
        time.sleep(PERIOD)
    assert app.engaged and app.summary.telemetry_losses == 0 and app.summary.predicted_cycles == 0
    assert app.summary.imu_skipped >= 50  # the queued samples: one cycle on the newest


@pytest.mark.realtime
@pytest.mark.parametrize("slow_periods, late", [(1.2, False), (2.4, True)])
def test_at_100_hz_telemetry_a_command_is_late_only_after_the_next_sample(slow_periods, late):
    """HIGHRES_IMU every two control periods (100 Hz at 5 ms): a command sent 1.2 periods (6 ms) after its
    sample still acts within the 10 ms interval, where the diagnosis models its delay, so nothing is
    skipped; one sent 2.4 periods (12 ms) after arrives after the next sample and is late."""

    class Slow(_Controller):
        def update(self, imu, attitude, position):
            if len(self.seen) == 20:
                time.sleep(slow_periods * PERIOD)
            return super().update(imu, attitude, position)

    controller = Slow()
    app = _app(controller)
    t, end = 0.0, time.monotonic() + 0.4
    while time.monotonic() < end:
        t += 2 * PERIOD
        _period(app, t)
        time.sleep(2 * PERIOD)
    assert ({21, 22} <= set(controller.skips_marked)) == late, controller.skips_marked
    if late:
        assert app.summary.late_commands >= 1


@pytest.mark.realtime
def test_a_command_sent_late_is_skipped_by_the_diagnosis():
    """A cycle that sends its command more than a period after its sample left the command before it
    acting over the whole next interval and into the one after, which the diagnosis' delay model (the
    previous command until the measured delay, within one interval) does not represent: neither
    sample is learnt from (a starved process read that as a fault before: m_hat up to 1.7 on healthy
    rotors in a 10-minute soak), but no evidence was lost, so they are skips, not a gap."""

    class Slow(_Controller):
        def update(self, imu, attitude, position):
            if len(self.seen) == 20:
                time.sleep(1.2 * PERIOD)
            return super().update(imu, attitude, position)

    controller = Slow()
    app = _app(controller)
    _fly_real_time(app, 0.3)  # a real-time autopilot, at wall pace
    # (a loaded machine may make another cycle late too: each skips up to two)
    assert {21, 22} <= set(controller.skips_marked)
    assert app.summary.late_commands >= 1
    assert len(controller.skips_marked) <= 2 * app.summary.late_commands + app.summary.predicted_cycles
    assert controller.gaps_marked == []
    # the last cycle's, for the diagnosis' next interval; this fake autopilot's clock stays 1.2 periods
    # behind the wall clock after the slow cycle, so later samples read late until the lateness floor follows
    assert 0.0 < app.command_delay_s < 2.5 * PERIOD
    app = _app(Slow(), lockstep=True)
    t = 0.0
    for _ in range(40):  # a declared lockstep simulator: its clock waits for the command, so none is late
        t += PERIOD
        _period(app, t)
    assert app.summary.late_commands == 0 and app.controller.skips_marked == []
    assert app.command_delay_s == 0.0 and app.controller.command_delay_s == 0.0  # a lockstep clock waits for the command


@pytest.mark.realtime
def test_a_sample_the_autopilot_sent_late_delays_its_command_by_as_much_for_the_diagnosis():
    """A HIGHRES_IMU time stamp is the sample's time. An autopilot that sends a sample late (its
    telemetry thread behind the sampling, a simulator's process starved) delays the command that
    answers it by as much on its own clock, however fast the companion: the diagnosis must model
    the previous command acting that much longer. The lateness is measured against the promptest
    sample of the last second (seen in a soak: samples sent 4-7 ms late, each command believed to act
    1.5 ms after its sample, the ratio read as m_hat 0.90 and 1.24 on healthy rotors)."""
    controller = _Controller()
    app = _app(controller)
    start = time.perf_counter()
    delays = []
    for k in range(1, 41):  # at wall pace; sample 30 arrives 3 ms late, the companion as fast as ever
        time.sleep(PERIOD)
        arrival = time.perf_counter()
        t = arrival - start - (0.6 * PERIOD if k == 30 else 0.0)
        _period(app, t, arrival)
        delays.append(app.command_delay_s)  # measured for this sample's command, told with the next
    assert delays[29] >= 0.6 * PERIOD
    # within the interval: the delay model covers it, and every skip would cost evidence
    assert 30 not in controller.skips_marked
    assert len(controller.skips_marked) <= 2 * app.summary.late_commands
    assert app._sample_lateness_s(t) == pytest.approx(0.0, abs=1e-4)  # the last, on time


@pytest.mark.realtime
def test_a_declared_lockstep_autopilot_gets_one_answer_per_sample_whatever_its_clock_speed():
    """Lockstep is declared (AppSettings.lockstep, --lockstep), never inferred: at 5 x and at 0.5 x the
    wall clock, and over a wall-clock gap far beyond the loss limit, each sample gets exactly one answer
    echoing its time, and nothing else is sent (no prediction, no delay modelled, no loss declared)."""
    app = _app(_Controller(), lockstep=True)
    t, stamps = 0.0, []
    for k in range(400):  # the autopilot's clock at 5 x, then 0.5 x the wall clock
        t += PERIOD
        stamps.append(round(t * 1e6))
        _period(app, t)
        time.sleep(PERIOD / 5 if k < 100 else 2 * PERIOD)
    assert app.autopilot_clock_ratio() < 1.0
    app._watch_telemetry(app._last_imu_wall_s + 10 * app.settings.telemetry_timeout_s)  # the simulator paused
    assert app.engaged and app.summary.telemetry_losses == 0 and app.summary.predicted_cycles == 0
    t += PERIOD
    stamps.append(round(t * 1e6))
    _period(app, t)  # answered after the pause
    assert [m.time_usec for m in app.link.commands()] == stamps
    assert app.command_delay_s == 0.0 and app.controller.command_delay_s == 0.0 and app.summary.late_commands == 0


@pytest.mark.realtime
def test_an_undeclared_autopilot_is_real_time_even_when_its_clock_runs_fast_and_the_mismatch_is_warned_of():
    app = _app(_Controller())
    t = 0.0
    for _ in range(100):  # a lockstep simulator at 5 x the wall clock, started without --lockstep
        t += PERIOD
        _period(app, t)
        time.sleep(PERIOD / 5)
    assert app.autopilot_clock_ratio() > 2.0 and app._autopilot_in_real_time()
    assert "run the companion with --lockstep" in app.out.getvalue()
    n = len(app.link.commands())
    app._watch_telemetry(app._last_imu_wall_s + 0.05)  # a gap of 10 periods: flown on the prediction
    assert len(app.link.commands()) > n and app.summary.predicted_cycles > 0


def test_the_failsafe_parameters_are_judged_and_integers_decoded_as_px4_sends_them(tmp_path):
    assert failsafe_problems({"COM_OF_LOSS_T": 0.5, "COM_OBL_RC_ACT": 4}) == []
    assert failsafe_problems({"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 5}) == []
    problems = failsafe_problems({"COM_OF_LOSS_T": 2.0, "COM_OBL_RC_ACT": 0})
    assert len(problems) == 2 and "COM_OF_LOSS_T = 2 s" in problems[0] and "COM_OBL_RC_ACT = 0" in problems[1]
    scenario = tmp_path / "s.yaml"
    scenario.write_text("schema: scenario\nversion: 1\nname: s\nduration_s: 1.0\ninitial: {position_m: [0, 0, 1]}\n")
    core = AutopilotCore(load_scenario(scenario), AutopilotSettings(failsafe=FailsafeSettings(2.0, "land")))
    app = _app(_Controller())
    # PX4's parameter protocol, as the links run it (firmware_bridge.link_protocol.ParameterReader): each
    # request the mock autopilot answers
    requests = []
    reader = ParameterReader(requests.append, 1, 1)
    reader.start(("COM_OF_LOSS_T", "COM_OBL_RC_ACT"), now_s=0.0)
    assert [m.param_id for m in requests] == ["COM_OF_LOSS_T", "COM_OBL_RC_ACT"] and not reader.readout().finished
    for request in requests:
        (reply,) = core.handle(request)
        assert reader.on_param_value(reply)
    readout = reader.readout()
    assert readout.finished and readout.unread == () and readout.values == {"COM_OF_LOSS_T": 2.0, "COM_OBL_RC_ACT": 4.0}
    app._judge_failsafe(readout)
    assert app.summary.autopilot_params == {"COM_OF_LOSS_T": 2.0, "COM_OBL_RC_ACT": 4.0}
    assert app.summary.failsafe_warnings == 1 and "COM_OF_LOSS_T = 2 s" in app.out.getvalue()
    # unanswered: asked again each second, given up after the fifth request, and said so
    silent = []
    reader = ParameterReader(silent.append, 1, 1)
    reader.start(("COM_OF_LOSS_T",), now_s=0.0)
    for k in range(1, 7):
        reader.service(now_s=k * 1.0)
    readout = reader.readout()
    assert len(silent) == 5 and readout.finished and readout.unread == ("COM_OF_LOSS_T",)
    app = _app(_Controller())
    app._judge_failsafe(readout)
    assert "could not read COM_OF_LOSS_T" in app.out.getvalue() and "unanswered after 5 requests" in app.out.getvalue()
    # a PARAM_SET of the integer, encoded bytewise, changes the mock's failsafe action
    value = struct.unpack("<f", struct.pack("<i", 6))[0]
    core.handle(mavlink.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", value, mavlink.MAV_PARAM_TYPE_INT32))
    assert core.failsafe_action == "cut"


def test_nmpc_fallback_episodes_are_counted_shown_and_sent_as_warnings():
    controller = _Controller()
    app = _app(controller)
    app.settings = app.settings  # noqa: PLW0127 - the settings above: no status lines
    pattern = [False] * 3 + [True] * 4 + [False] * 2 + [True] + [False]
    for k, fallback in enumerate(pattern):
        controller.nmpc.last = SimpleNamespace(unsolved=fallback)
        controller.nmpc.budget_count = k // 4
        _period(app, PERIOD * (k + 1))
    s = app.summary
    assert (s.nmpc_fallback_episodes, s.nmpc_fallback_cycles, s.nmpc_budget_cycles) == (2, 5, 2)
    texts = [(m.severity, m.text) for m in app.link.sent if m.get_type() == "STATUSTEXT"]
    assert [sev for sev, _ in texts] == [mavlink.MAV_SEVERITY_WARNING] * 4
    assert "fallback #1" in texts[0][1] and "after 4 fallback cycles" in texts[1][1] and "fallback #2" in texts[2][1]
    out = io.StringIO()
    app.out = out
    app._print_status()
    assert "NMPC fallback episodes 2 (5 cycles) budget cuts 2" in out.getvalue()


# ----------------------------------------------------------------------------- the mock autopilot
def test_the_land_failsafe_descends_and_disarms_and_the_link_faults_are_seeded(tmp_path):
    scenario = tmp_path / "s.yaml"
    scenario.write_text("schema: scenario\nversion: 1\nname: s\nduration_s: 6.0\ninitial: {position_m: [0.3, -0.2, 1.0]}\n")
    core = AutopilotCore(load_scenario(scenario), AutopilotSettings(auto_engage_after_s=0.0,
                                                                     failsafe=FailsafeSettings(0.2, "land")))
    hover = ThrustModel(VEHICLE.thrust_max_n, VEHICLE.thrust_model_factor).command(np.full(4, VEHICLE.hover_thrust_n))
    core.accept_command(actuator_message(hover, 0))
    while not core.finished:
        core.step()
    assert core.failsafe_at_s == pytest.approx(0.205, abs=1e-9) and core._failsafe_action == "land"
    assert core.landed_at_s is not None and 2.0 < core.landed_at_s - core.failsafe_at_s < 3.0  # 1 m at 0.5 m/s
    x = core.plant.state
    assert not core.armed and x[2] == pytest.approx(0.0, abs=0.02)
    np.testing.assert_allclose(x[:2], [0.3, -0.2], atol=0.02)
    settings = LinkFaultSettings(outages=((1.0, 0.5, "down"),), loss_probability=0.05, burst_rate_hz=1.0, seed=4)
    a, b = LinkFaults(settings, 10.0), LinkFaults(settings, 10.0)
    draws = [(a.drops("down", t), a.drops("up", t)) for t in np.arange(0.0, 10.0, 0.005)]
    assert draws == [(b.drops("down", t), b.drops("up", t)) for t in np.arange(0.0, 10.0, 0.005)]
    assert all(d for d, _ in draws[200:300])  # the outage
    assert 0.04 < sum(u for u, _ in draws) / len(draws) < 0.25  # 5 % loss and the bursts
    with pytest.raises(ValueError, match="link outage 0"):
        LinkFaultSettings(outages=((1.0, 0.5, "sideways"),))


# ----------------------------------------------------------------------------- link loss in SITL
def _hover_scenario(folder, duration_s=4.0, faults="[{time_s: 1.0, rotor: 1, effectiveness: 0.6}]", noisy=True):
    path = folder / "loss.yaml"
    path.write_text(
        "schema: scenario\nversion: 1\nname: loss\n"
        f"duration_s: {duration_s}\nseed: 2\nvehicle_overrides: {{motor_time_constant_s: 0.0}}\n"
        f"initial: {{position_m: [0.0, 0.0, 1.0]}}\nsensors: {{enabled: {str(noisy).lower()}}}\nfaults: {faults}\n"
    )
    return path


def _fly(tmp_path, name, autopilot_args, realtime=False, duration_s=4.0, faults=None, noisy=True):
    folder = tmp_path / name
    folder.mkdir()
    scenario = _hover_scenario(folder, duration_s, *(() if faults is None else (faults,)), noisy=noisy)
    m = fly_sitl(str(scenario), folder / "out", echo=lambda *_: None, timeout_s=90.0,
                 autopilot_args=autopilot_args, realtime=realtime)
    return m, m["sitl"]["autopilot"], _summary(folder / "out"), folder / "out"


CASES = {
    # name: (autopilot options, engagements, telemetry losses, failsafe action)
    "down_short": (["--cut", "2.0", "0.04", "down"], 1, 0, None),
    # the restored cuts fly noise-free sensors: over the cut the autopilot holds the last command it
    # received, and with noisy sensors the commands carry a cycle-to-cycle torque of their own (rotor
    # 1's thrust 2.9-4.3 N over consecutive cycles) that, held for 0.3-0.4 s, can roll the vehicle at
    # up to 37 rad/s^2, past the gyro's range. The flight then depends on the noise draw, not on the
    # companion: measured over sensor seeds, the 0.3 s command cut diverged in 5 of 14 flights (the
    # others 0.38-1.22 m off), the 0.4 s telemetry cut in 4 of 8 (the others 0.80-2.26 m off). Without
    # the noise the held command is the equilibrium's and what is tested is the companion's part
    "down_restored": (["--cut", "2.0", "0.4", "down"], 2, 1, None),
    "up_restored": (["--cut", "2.0", "0.3", "up"], 1, 0, None),
    # a 3 s cut outlasts the companion's patience with a silent autopilot (its heartbeat timeout, wall
    # clock): it stops before any sample shows the gap on the vehicle's clock, so no loss is counted
    "down_failsafe": (["--cut", "2.0", "3.0", "down", "--loss-timeout", "0.5", "--failsafe", "land"], 1, 0, "land"),
    "up_failsafe": (["--cut", "2.0", "3.0", "up", "--loss-timeout", "0.5", "--failsafe", "land"], 1, 0, "land"),
}
TRUE_EFFECTIVENESS = [0.6, 1.0, 1.0, 1.0]  # of _hover_scenario after its fault at 1 s


def _final_effectiveness_hat(out):
    """The companion's m_hat over its last 100 cycles (0.5 s), averaged: single cycles are noisy."""
    return np.load(out / "companion_cycles.npz")["effectiveness_hat"][-100:].mean(axis=0)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.truth("regression", "link cuts each way, on the project's own model")
def test_each_direction_cut_and_restored_mid_flight(tmp_path, case):
    """In declared lockstep: the wall clock is not the vehicle's. Over a cut the mock advances at wall pace
    without answers, holding the last command; the companion sees the loss on the vehicle's clock when the
    next sample arrives later than the loss limit (0.1 s) after the last, and re-engages as in real time."""
    args, engagements, losses, action = CASES[case]
    # a failsafe's Land is given time to end
    m, ap, summary, out = _fly(tmp_path, case, args, False, 7.0 if action else 4.0, noisy=not case.endswith("_restored"))
    assert int(summary["telemetry_losses"]) == losses and int(summary["engagements"]) == engagements
    assert ap["failsafe_action"] == action
    events = m["fault_events"]
    assert events[0]["rotor"] == 1 and 1.0 < events[0]["time_s"] < 1.2  # the fault at 1 s, found
    assert all(e["time_s"] >= 2.0 for e in events[1:])  # nothing else before the cut
    if action is None:
        assert not m["diverged"] and m["false_alarms"] == []
        # re-engaged (after a telemetry loss) with the diagnosis kept, or flown on: m_hat is the truth again
        np.testing.assert_allclose(_final_effectiveness_hat(out), TRUE_EFFECTIVENESS, atol=0.05)
        # a lost telemetry stream is no fault, and commands lost on the way up are invisible to the
        # companion; the autopilot held the last command meanwhile (the equilibrium's, see CASES) and
        # the companion re-engaged with a fresh reference where the vehicle was, or flew on (measured:
        # 0.3, 4.2 and 1.2 mm for the restored command, short and restored telemetry cuts)
        assert ap["max_position_error_m"] < 0.02
    else:
        # PX4's part: after COM_OF_LOSS_T the autopilot's Land takes over, the companion has stopped;
        # the mock's Land assumes healthy rotors, as PX4's does: with rotor 1 at 0.6 it does not hold
        # the vehicle up (0.6 s to the ground measured, not the 2 s of a 0.5 m/s descent)
        assert ap["failsafe_at_s"] == pytest.approx(2.5, abs=0.15)
        assert ap["landed_at_s"] is not None and ap["final_position_m"][2] == pytest.approx(0.0, abs=0.05)


@pytest.mark.realtime
@pytest.mark.truth("regression", "the prediction mechanism over a telemetry cut")
def test_a_short_telemetry_cut_in_real_time_is_flown_on_the_prediction(tmp_path):
    """Real time: the mechanism only. On this shared 2-core machine both processes are descheduled
    for tens of ms (loop latency p99 30-90 ms measured under load), so flight quality in real time
    (false alarms, position error) measures the machine, not the companion: the lockstep tests
    above assert it."""
    m, ap, summary, _ = _fly(tmp_path, "down_short", CASES["down_short"][0], True, 4.0)
    assert int(summary["predicted_cycles"]) >= 3  # the 40 ms gap was flown on the prediction
    assert ap["failsafe_at_s"] is None and int(summary["engagements"]) >= 1
    assert m["fault_events"] and m["fault_events"][0]["rotor"] == 1


# the random loss from 0.5 s on: a lost HEARTBEAT that reports armed + offboard delays the
# engagement by a heartbeat period (1 s of wall time, up to 4 s of a lockstep flight: measured,
# the vehicle falling on the standby thrust meanwhile); see the README's "Not protected"
AFTER_ENGAGEMENT = ["--loss-after", "0.5"]


@pytest.mark.slow
@pytest.mark.parametrize("loss", [["--loss", "0.05", "--loss-direction", "down", "--link-seed", "3", *AFTER_ENGAGEMENT],
                                  ["--bursts", "1.0", "0.05", "--link-seed", "5"]],
                         ids=["random5pct_telemetry", "bursts"])
@pytest.mark.truth("regression", "random loss and bursts, on the project's own model")
def test_random_loss_and_bursts_are_flown_without_false_faults(tmp_path, loss):
    """In lockstep (see above). Random loss of telemetry; a burst silences both ways at once (in
    lockstep the companion has nothing to answer meanwhile). A lost command is invisible to the
    companion, as in the command cut above: random loss of commands is flown too (next test)."""
    m, ap, summary, out = _fly(tmp_path, "lossy", loss, False, duration_s=5.0)
    assert not m["diverged"] and ap["failsafe_at_s"] is None and ap["lockstep_timeouts"] == 0
    assert ap["dropped_down"] > 20 and (ap["dropped_up"] == 0 or loss[0] == "--bursts")  # a burst may catch a heartbeat
    assert m["false_alarms"] == [] and [e["rotor"] for e in m["fault_events"]] == [1]
    np.testing.assert_allclose(_final_effectiveness_hat(out), TRUE_EFFECTIVENESS, atol=0.05)
    assert ap["max_position_error_m"] < 0.05


@pytest.mark.slow
@pytest.mark.truth("regression", "random loss both ways, on the project's own model")
def test_random_loss_both_ways_is_flown(tmp_path):
    """5 % of the datagrams lost both ways, in lockstep. Each lost command leaves the last one on
    the motors for a period while the diagnosis believes the new one: an m_hat excursion of a
    rotor that did not do what was commanded can cross the 0.1 threshold for the 50 ms of
    confirmation (measured: none in some runs, one event at m_hat = 1.11 in others)."""
    m, ap, summary, out = _fly(tmp_path, "lossy", ["--loss", "0.05", "--link-seed", "3", *AFTER_ENGAGEMENT], False,
                          duration_s=5.0)
    assert not m["diverged"] and ap["failsafe_at_s"] is None and ap["lockstep_timeouts"] == 0
    assert ap["dropped_down"] > 20 and ap["dropped_up"] > 10
    assert m["fault_events"][0]["rotor"] == 1 and len(m["false_alarms"]) <= 1
    assert all(abs(e["effectiveness"] - 1.0) < 0.2 for e in m["false_alarms"])
    np.testing.assert_allclose(_final_effectiveness_hat(out), TRUE_EFFECTIVENESS, atol=0.05)
    assert ap["max_position_error_m"] < 0.05
