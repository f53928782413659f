"""Bad input on the companion's port never moves the vehicle.

The link hears only the autopilot (its ids, at its pinned address) and sends to it alone;
decoded telemetry is checked against physical limits and time order; a refused sample
leaves the controller's state alone; every command is finite and in [0, 1].

Then the attack the link's filters cannot stop (benchmarks/hostile.py ATTACKS): frames with a valid
CRC from the autopilot's own address, port and ids, each hostile in one way. In process it is
delivered by the companion's own link as from the pinned address during a lockstep flight of a
rotor fault; in SITL a forger on the loopback sends it with the mock autopilot's source address
and port through a raw socket. Each frame must be refused, counted as its kind, and the flight
must be the quiet one; the negative controls fly the same frames with the checks (or the address
filter) off and the vehicle is moved. A refused sample is not timed, queued or answered: three
tests hold it to that. Last, Hypothesis drives generated frames through the real input path, each
judged by the contract's rules.
"""

import io
import json
import os
import socket
import time
from collections import Counter

import hostile
import numpy as np
import pytest
from fakes import RecordingLink
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from companion.app import AppSettings, CompanionApp
from companion.config import load_vehicle
from companion.controller import ThrustOnly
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


class _QueueLink(RecordingLink):
    """The app's link without sockets: records what is sent."""


class _Recording(ThrustOnly):
    def __init__(self, output=None):
        self.seen = []
        self.output = output

    def engage(self, position_m, keep_diagnosis=False):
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


def test_a_refused_sample_leaves_the_controller_state_alone_and_gets_no_answer():
    """The motors hold the previous command: a refused HIGHRES_IMU is not answered (a lockstep autopilot would fly an
    answer to a forged sample as the answer to its own)."""
    controller = _Recording(output=lambda n: np.full(4, VEHICLE.hover_thrust_n * (1.0 + 0.01 * n)))
    app = _app(controller)
    _period(app, 0.005)
    assert len(controller.seen) == 1 and [m.time_usec for m in app.link.sent] == [5000]
    _period(app, 0.010, position=(0.0, 0.0, 5000.0), quaternion=(3.0, 0, 0, 0), force=(0, 0, 1e4))
    assert len(controller.seen) == 1  # the IMU sample was refused: no cycle
    assert [m.time_usec for m in app.link.sent] == [5000]  # and no answer
    _period(app, 0.015)
    _, attitude, position = controller.seen[-1]
    assert position.position_m[2] == pytest.approx(1.0) and attitude.time_s == pytest.approx(0.015)
    assert [m.time_usec for m in app.link.sent] == [5000, 15000]
    assert app.rejections()["out_of_range"] == 2 and app.rejections()["quaternion_norm"] == 1
    assert app.summary.imu_refused == 1 and app.summary.telemetry_rejected == 3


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


# ----------------------------------------------------------------------------- the attack of the autopilot's own address
VALIDATOR_KINDS = ("non_finite", "out_of_range", "quaternion_norm", "incomplete", "time_backwards", "time_future", "duplicate")
LINK_KINDS = ("wrong_source", "bad_frame")


def _genuine_set(t=1.0):
    """The three telemetry messages of a level hover 1 m up at ``t``, as the autopilot sends them."""
    return {
        "HIGHRES_IMU": telemetry.encode_highres_imu(_imu(t, force=(0.1, -0.2, G), rate=(0.01, 0.02, -0.01))),
        "ATTITUDE_QUATERNION": telemetry.encode_attitude_quaternion(AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.array([0.01, 0, 0]))),
        "LOCAL_POSITION_NED": telemetry.encode_local_position_ned(PositionSample(t, np.array([0.1, -0.1, 1.0]), np.array([0.05, 0, 0]))),
    }


def test_each_forged_frame_is_what_its_attack_claims():
    """A valid CRC (but the one meant to be broken), the autopilot's ids (but system 77's), and by the
    contract's rules exactly the one refusal it is counted as; the link's ones would pass every check."""
    latest = _genuine_set()
    assert {a.kind for a in hostile.ATTACKS} == set(telemetry.REJECTION_KINDS)
    for attack in hostile.ATTACKS:
        msgs = hostile.parser().parse_buffer(attack.frame(latest))
        if attack.corrupt:
            assert [m.get_type() for m in msgs] == ["BAD_DATA"], attack.name
            continue
        (msg,) = msgs
        assert msg.get_type() == attack.stream and (msg.get_srcSystem(), msg.get_srcComponent()) == attack.source, attack.name
        verdicts = hostile.Verdicts()
        genuine = (hostile.sample_time_s(latest[attack.stream]), 100.0, 100.0)
        values, near = verdicts.value_kinds(msg)
        times, open_ = verdicts.time_kinds(attack.stream, hostile.sample_time_s(msg), 100.0, 100.0, genuine)
        assert not near and not open_, attack.name
        assert values | times == (set() if attack.kind in LINK_KINDS else {attack.kind}), attack.name


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory):
    """single_fault with the telemetry at the contract's rates: attitude and position at 50 Hz serve four cycles each."""
    return hostile.contract_rates_scenario(tmp_path_factory.mktemp("scenario"))


@pytest.fixture(scope="module")
def quiet_flight(scenario_file):
    """That scenario flown in process in lockstep, without an attack."""
    return hostile.LockstepFlight(scenario_file).fly()


def _attacked(scenario_file, attacks=hostile.ATTACKS, per_period=3, prepare=None, literal_contract=False):
    plan = hostile.AttackPlan(attacks, per_period=per_period)
    flight = hostile.LockstepFlight(scenario_file, attack=hostile.attack_after_engagement(plan), prepare=prepare,
                                    literal_contract=literal_contract)
    return flight.fly(), plan


def _extra_rejections(flight, quiet):
    got, base = flight.app.rejections(), quiet.app.rejections()
    return {kind: got[kind] - base[kind] for kind in telemetry.REJECTION_KINDS}


def _deviation_m(flight, quiet) -> float:
    """Largest distance between the two flights' true positions at the same sample times, m."""
    assert [t for t, _ in flight.states] == [t for t, _ in quiet.states]
    return float(np.max(np.linalg.norm(flight.positions() - quiet.positions(), axis=1)))


def _commands_sent(flight) -> int:
    """SET_ACTUATOR_CONTROL_TARGET frames the companion sent."""
    return sum(int.from_bytes(f[7:10], "little") == mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET for f, _ in flight.transport.sent)


def _command_difference(flight, quiet):
    """(largest difference of the commands the autopilot applied after the same samples, samples the quiet flight answered
    and this one did not)."""
    a, b = dict(flight.applied), dict(quiet.applied)
    common = a.keys() & b.keys()
    return max((float(np.max(np.abs(a[u] - b[u]))) for u in common), default=0.0), len(b.keys() - a.keys())


@pytest.mark.parametrize("literal_contract", [False, True], ids=["matching", "literal_contract"])
def test_forged_frames_from_the_pinned_autopilot_address_are_refused_by_kind_and_change_nothing(scenario_file, quiet_flight,
                                                                                                literal_contract):
    """In process: after each answered sample of an engaged single_fault flight three forged frames of the
    attack, delivered by the companion's own link as datagrams from the pinned autopilot address. Every one
    is refused, as its kind, exactly once, and none is answered (with the literal contract the autopilot
    flies the first command after its sample, whatever it echoes); the controller is given the very same
    inputs, the autopilot applies the very same commands, the vehicle flies the very same flight."""
    quiet = quiet_flight
    flight, plan = _attacked(scenario_file, literal_contract=literal_contract)
    sent = plan.sent_by_kind()
    assert min(sent.values()) >= 60, sent
    assert _extra_rejections(flight, quiet) == sent
    assert flight.crash is None and not flight.counts and not quiet.counts  # no stale, ahead or missing answer
    assert _commands_sent(flight) == _commands_sent(quiet) == len(quiet.applied)  # one per genuine sample, none for a forged one
    assert flight.inputs_outside_limits() == 0 and len(flight.inputs) == len(quiet.inputs) > 500
    np.testing.assert_array_equal(flight.commands(), quiet.commands())
    assert _deviation_m(flight, quiet) == 0.0
    print(json.dumps({"literal_contract": literal_contract, "sent": sent, "refused": _extra_rejections(flight, quiet),
                      "commands_sent": _commands_sent(flight)}))


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # NaN arithmetic: what the control shows
def test_without_validation_the_same_forged_frames_change_the_flight(scenario_file, quiet_flight, monkeypatch):
    """The negative control: the decoders' and the validator's checks off (a test-only bypass), the link's
    filters on. The same frames now reach the code behind them: non-finite values reach the controller
    (which refuses the cycle and re-sends the last command, or the companion ends), out-of-range and
    wrong-time ones are flown, and the vehicle ends tens of centimetres or more from the quiet flight."""
    monkeypatch.setattr(telemetry, "decode", hostile.lenient_decode)
    flight, plan = _attacked(scenario_file, prepare=lambda f: setattr(f.app, "validator", hostile.AcceptEverything()))
    refused = _extra_rejections(flight, quiet_flight)
    assert all(refused[k] <= 0 for k in VALIDATOR_KINDS), refused  # nothing checked: the bypass is on
    assert flight.crash is not None or flight.non_finite_inputs() > 0
    deviation = _deviation_m(flight, quiet_flight)
    difference, unanswered = _command_difference(flight, quiet_flight)
    assert deviation > 0.3 and (difference > 0.1 or unanswered > 100), (deviation, difference, unanswered)
    print(json.dumps({"sent": plan.sent_by_kind(), "companion_crash": flight.crash, "deviation_m": deviation,
                      "command_difference": difference, "samples_unanswered": unanswered,
                      "non_finite_inputs": flight.non_finite_inputs()}))


@pytest.mark.parametrize("source_filter", [True, False])
def test_frames_from_another_port_or_system_move_the_vehicle_only_without_the_address_filter(scenario_file, quiet_flight, source_filter):
    """The address filter's negative control: plausible but misleading telemetry 0.3 s ahead (3 m north,
    rolled 20 degrees), from the autopilot's host on another port and from system 77 at the pinned address.
    Filtered, it is refused as wrong_source and the flight is the quiet one; unfiltered it is accepted and
    locks the genuine samples out (time_backwards) until their time catches up."""
    attacks = [a for a in hostile.ATTACKS if a.kind == "wrong_source"]

    def prepare(flight):
        flight.app.link.source_filter = source_filter

    flight, plan = _attacked(scenario_file, attacks, per_period=1, prepare=prepare)
    refused = _extra_rejections(flight, quiet_flight)
    deviation = _deviation_m(flight, quiet_flight)
    if source_filter:
        assert refused == plan.sent_by_kind() and deviation == 0.0
    else:
        assert refused["wrong_source"] == 0 and refused["time_backwards"] > 100 and deviation > 1.0, (refused, deviation)
    print(json.dumps({"source_filter": source_filter, "sent": plan.sent_by_kind()["wrong_source"], "refused": refused,
                      "deviation_m": deviation}))


# ----------------------------------------------------------------------------- what a refused sample must not do
def test_a_refused_imu_sample_queued_behind_a_genuine_one_does_not_take_its_cycle():
    """Both in the companion's queue at once (the loop busy): the genuine sample gets its cycle and its answer, the
    forged one (NaN, 0.1 ms later) neither, and the genuine one is not counted as skipped for it."""
    harness = hostile.FuzzHarness()
    latest = _genuine_set(0.005)
    for name in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "HIGHRES_IMU"):
        harness.feed(hostile.pack(latest[name]))
    latest = _genuine_set(0.010)
    for name in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"):
        harness.feed(hostile.pack(latest[name]))
    genuine = latest["HIGHRES_IMU"]
    forged = hostile.like(genuine, time_usec=genuine.time_usec + 100, xacc=float("nan"))
    harness.transport.inbox.extend([(hostile.pack(genuine), hostile.AUTOPILOT_ADDRESS), (hostile.pack(forged), hostile.AUTOPILOT_ADDRESS)])
    harness.app._drain(harness.app.link.recv(0.0))  # both arrived while the loop was busy: one drain
    assert harness.app.rejections()["non_finite"] == 1 and harness.app.summary.imu_skipped == 0
    answers = [hostile.parser().parse_buffer(f)[0] for f, _ in harness.transport.sent]
    assert [m.time_usec for m in answers if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET"] == [5000, 10_000]
    assert harness.controller.last_imu.time_s == pytest.approx(0.010)  # from a cycle on it


def _forged_imu(**changes):
    """A LockstepFlight attack: a forged HIGHRES_IMU after each answered sample from the second on, ``changes`` of the
    latest genuine one (callables of it for values that depend on it)."""

    def attack(flight):
        imu = flight.latest["HIGHRES_IMU"]
        if imu.time_usec == 0:
            return []  # from the second sample on: a forged one stamped 0 s is then one back in time
        values = {k: v(imu) if callable(v) else v for k, v in changes.items()}
        return [(hostile.pack(hostile.like(imu, **values)), hostile.AUTOPILOT_ADDRESS)]

    return attack


def test_a_refused_imu_sample_stamped_with_the_next_sample_time_gets_no_answer_a_literal_autopilot_would_fly(scenario_file, quiet_flight):
    """A forged NaN sample stamped with the time of the sample the autopilot sends next: were it answered, the answer
    would come before that sample, and an autopilot that flies the first command after each sample (the literal
    contract) would fly the held command for it. It is refused unanswered: the flight is the quiet one."""
    flight = hostile.LockstepFlight(scenario_file, literal_contract=True,
                                    attack=_forged_imu(time_usec=lambda m: m.time_usec + 5000, xacc=float("nan"))).fly()
    assert flight.app.rejections()["non_finite"] > 500 and not flight.counts
    np.testing.assert_array_equal(flight.commands(), quiet_flight.commands())


def test_refused_imu_samples_do_not_change_the_rate_that_decides_engagement(scenario_file, quiet_flight):
    """Forged samples stamped 0 s after every genuine one, each refused as time_backwards: were they timed, the IMU rate
    window would look like a restarted clock after each, the measured rate would stay below --min-imu-rate (50 Hz) or
    unknown and the companion would never engage. It engages when the quiet flight does and flies it."""
    flight = hostile.LockstepFlight(scenario_file, attack=_forged_imu(time_usec=0)).fly()
    assert flight.app.rejections()["time_backwards"] > 500
    assert flight.app.summary.engagements == quiet_flight.app.summary.engagements == 1
    assert _deviation_m(flight, quiet_flight) == 0.0


# ----------------------------------------------------------------------------- the bar: a forger on the loopback during a SITL flight
def _companion_summary(folder) -> dict[str, str]:
    """The companion's end-of-run summary table (its log's last lines) as {row: text}."""
    rows = {}
    for line in (folder / "companion.log").read_text().splitlines():
        parts = line.split(None, 1)
        if len(parts) == 2 and parts[0].isidentifier() and not line.startswith(("INFO", "WARNING", "ERROR")):
            rows[parts[0]] = parts[1].strip()
    return rows


def _rejected_by_kind(folder) -> dict[str, int]:
    return {k: int(v) for k, v in (kv.split("=") for kv in _companion_summary(folder)["rejected_by_kind"].split())}


def _truth(folder):
    truth = np.load(folder / "truth.npz")
    return {int(round(t * 1e6)): (s[:3], u) for t, s, u in zip(truth["time_s"], truth["state"], truth["applied_thrust_n"])}


def _sitl_deviation(folder, quiet_folder):
    """(largest distance between the true positions, largest difference of the applied thrusts, rows compared) at the
    sample times both flights share."""
    a, b = _truth(folder), _truth(quiet_folder)
    common = sorted(set(a) & set(b))
    position = max(float(np.linalg.norm(a[t][0] - b[t][0])) for t in common)
    thrust = max(float(np.max(np.abs(a[t][1] - b[t][1]))) for t in common)
    return position, thrust, len(common)


LITERAL = ("--literal-contract",)  # the mock flies the first command after each sample: an answer to a forged one would fly
# At most this share of the forged frames may reach the companion after the next genuine sample (then refused as
# time_backwards, not as their own kind): how the two cores schedule the forger, the mock and the companion decides
# it (within 1 % in the earlier CI runs, 13 of 570 in one clean-clone run on 2 cores); the rest reach their own validators.
LATE_FRACTION = 0.05


def _forged_flight(scenario, folder):
    port = free_udp_port()
    plan = hostile.AttackPlan(hostile.ATTACKS, per_period=1)
    # forging a source address needs raw sockets (root or CAP_NET_RAW, as the suite and CI run): a
    # PermissionError fails the test rather than skipping it; the in-process tests deliver the same frames
    forger = hostile.LoopbackForger(port, plan)
    forger.start()
    try:
        metrics = fly_sitl(scenario, folder, port=port, echo=lambda *_: None, timeout_s=90.0, autopilot_args=LITERAL)
    finally:
        forger.stop()
    assert forger.errors == [] and forger.autopilot is not None
    return metrics, plan, forger


@pytest.mark.slow
@pytest.mark.truth("regression", "the attacked flight equals the quiet flight; with the checks off it does not")
def test_forged_frames_from_the_autopilots_own_address_during_a_rotor_fault_are_refused_and_do_not_move_the_vehicle(tmp_path, monkeypatch):
    """Two processes over UDP loopback, as the main job flies, and a forger on the same host: through a raw socket it
    sends the attack with the mock autopilot's own source address and port (learnt from its traffic), its system and
    component id and a valid CRC, one frame the moment the engaged companion has answered a sample. The mock flies the
    literal contract (the first command after each sample is its answer), so an answer to a forged sample would fly.

    Every frame reaches the decoders and the validator and is refused, counted as its kind (or, the rare one that
    arrives after the next genuine sample, as time_backwards); none is answered; the
    flight is the quiet one, to the bit (lockstep is declared: no wall-clock budget). The negative control flies the
    same attack with the companion's checks off (a sitecustomize on its path): the vehicle is moved."""
    scenario = hostile.contract_rates_scenario(tmp_path)
    quiet = fly_sitl(scenario, tmp_path / "quiet", echo=lambda *_: None, timeout_s=90.0, autopilot_args=LITERAL)
    attacked, plan, forger = _forged_flight(scenario, tmp_path / "attacked")
    sent, base, got = plan.sent_by_kind(), _rejected_by_kind(tmp_path / "quiet"), _rejected_by_kind(tmp_path / "attacked")
    refused = {k: got[k] - base[k] for k in telemetry.REJECTION_KINDS}
    skipped = int(_companion_summary(tmp_path / "attacked")["imu_skipped"]) - int(_companion_summary(tmp_path / "quiet")["imu_skipped"])
    late = forger.late  # forged frames the sniffer saw reach the companion after the next genuine sample
    assert min(sent.values()) >= 10 and forger.attacked_periods >= 300 and late <= LATE_FRACTION * sum(sent.values()), (sent, forger.attacked_periods, late)
    # the quiet flight's wrong_source count is its datagrams before the pin, how many varies: checked on its own
    assert sent["wrong_source"] <= got["wrong_source"] <= sent["wrong_source"] + forger.genuine_before_pin, (got, sent)
    # A frame that reaches the queue after the next genuine sample (which the sniffer cannot always see: two cores
    # deliver the loopback) carries a stamp behind that sample: it is refused, as time_backwards. So every other kind
    # may only lose frames to time_backwards, each is refused exactly once, and few are moved.
    counted = [k for k in telemetry.REJECTION_KINDS if k != "wrong_source"]
    assert sum(refused[k] for k in counted) == sum(sent[k] for k in counted), (refused, sent)
    moved = sum(sent[k] - refused[k] for k in counted if k != "time_backwards")
    assert all(refused[k] <= sent[k] for k in counted if k != "time_backwards"), (refused, sent)
    assert moved == refused["time_backwards"] - sent["time_backwards"] <= LATE_FRACTION * sum(sent.values()), (refused, sent, late)
    assert skipped == 0 and forger.answers_to_forged == 0 and forger.stray == 0  # no forged sample timed, queued or answered
    for m in (quiet, attacked):
        assert not m["diverged"]
        a = m["sitl"]["autopilot"]
        assert a["lockstep_timeouts"] == 0 and a["commands_rejected"] == 0
    assert attacked["sitl"]["autopilot"]["commands"] == quiet["sitl"]["autopilot"]["commands"]  # one per genuine sample
    position, thrust, rows = _sitl_deviation(tmp_path / "attacked", tmp_path / "quiet")
    assert rows >= 500 and position <= 1e-9 and thrust <= 1e-9, (position, thrust, rows)
    c = np.array([s.command for s in read_tlog(tmp_path / "attacked" / "companion.tlog").motors])
    assert len(c) >= 600 and np.all(np.isfinite(c)) and np.all((c >= 0.0) & (c <= 1.0))

    site = tmp_path / "validation_off"
    site.mkdir()
    (site / "sitecustomize.py").write_text(hostile.sitecustomize_switching_validation_off())
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p))
    unvalidated, plan_off, _ = _forged_flight(scenario, tmp_path / "unvalidated")
    log_off = (tmp_path / "unvalidated" / "companion.log").read_text()
    crash = next((line for line in log_off.splitlines() if line.startswith("error:")), None)  # how companion run reports a crash
    got_off = _rejected_by_kind(tmp_path / "unvalidated") if crash is None else None
    assert crash is not None or all(got_off[k] == 0 for k in VALIDATOR_KINDS), got_off  # the checks were off
    position_off, thrust_off, _ = _sitl_deviation(tmp_path / "unvalidated", tmp_path / "quiet")
    assert sum(plan_off.sent_by_kind().values()) > 0 and position_off > 0.5, (plan_off.sent_by_kind(), position_off)
    print(json.dumps({"sent": sent, "refused": refused, "imu_skipped": skipped, "late": late, "attacked_periods": forger.attacked_periods,
                      "skipped_periods": forger.skipped_periods, "flight_wall_s": attacked["sitl"]["autopilot"]["wall_time_s"],
                      "deviation_m": position, "thrust_difference_n": thrust, "commands_applied": attacked["sitl"]["autopilot"]["commands"],
                      "unvalidated": {"sent": plan_off.sent_by_kind(), "rejected": got_off, "companion_crash": crash,
                                      "deviation_m": position_off,
                                      "thrust_difference_n": thrust_off, "diverged": unvalidated["diverged"],
                                      "lockstep_timeouts": unvalidated["sitl"]["autopilot"]["lockstep_timeouts"]}}))


# ----------------------------------------------------------------------------- fuzzing the real input path
FUZZ_FRAMES = 10_000


@pytest.mark.slow
def test_fuzzed_frames_get_the_contracts_verdict_each_and_every_command_is_in_range():
    """Hypothesis-drawn datagrams through the link, the decoders, the validator and the app to a stub controller.
    Each frame the autopilot sends alone is judged by the contract's rules (benchmarks/hostile.py Verdicts, independent of
    the companion's code): hostile by construction (NaN, infinity, beyond a limit, |q| off 1, bits missing, a time
    stamp repeated, back or too far ahead), it must be refused as one of the kinds that apply; plausible, accepted.
    The controller is never given a value outside the limits; every command is finite, in [0, 1], to the autopilot."""
    totals = {"frames": 0, "commands": 0, "rejected": Counter(), "hostile_refused_as": Counter(), "applied": Counter(),
              "single_kind": Counter(), "several_kinds": 0, "plausible_accepted": 0, "open": 0}

    @settings(max_examples=FUZZ_FRAMES // 45, derandomize=True, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(st.lists(hostile.ITEMS, min_size=30, max_size=60))
    def drive(items):
        harness = hostile.FuzzHarness()
        hostile.run_items(harness, items)  # asserts the verdict on each frame
        v = harness.verdicts
        totals["frames"] += harness.frames
        totals["commands"] += harness.commands
        totals["rejected"].update(harness.rejections())
        totals["hostile_refused_as"].update(v.refused_as)
        totals["applied"].update(v.applied)
        totals["single_kind"].update(v.hostile)
        totals["several_kinds"] += v.several
        totals["plausible_accepted"] += v.plausible
        totals["open"] += v.open

    drive()
    print(json.dumps(totals))
    assert totals["frames"] >= 0.8 * FUZZ_FRAMES and totals["commands"] > 300
    for kind in telemetry.REJECTION_KINDS:
        assert totals["rejected"][kind] > 0, kind  # every kind of refusal was exercised
    for kind in VALIDATOR_KINDS:  # frames to which this kind alone applied, each refused as it: judged one by one
        assert totals["single_kind"][kind] >= 50, (kind, totals)
    assert totals["plausible_accepted"] > 2000 and totals["open"] < 0.01 * totals["frames"], totals
