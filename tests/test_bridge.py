"""Firmware bridge: frames, telemetry codec, thrust model, link.

Hand-computed cases: a paper yaw of +30 deg, a roll, a pitch, the specific force at
rest; round trips through real MAVLink 2 bytes; corrupt fields rejected without losing
the rest of the stream; heartbeats, stream requests and the tlog of the link; MAVLink 2
signing: every frame sent signed with the key (checked byte by byte), forged telemetry and
commands refused and counted.
"""

import hashlib
import io
import itertools
import math
import os
import socket
import struct
import threading
import time

import hostile
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.app import AppSettings, CompanionApp
from companion.config import load_vehicle
from firmware_bridge import frames, telemetry
from firmware_bridge.contract import px4_custom_mode
from firmware_bridge.link import (
    SIGNING_REJECTION_KINDS,
    LinkError,
    MavlinkLink,
    PeerState,
    free_udp_port,
    parse_url,
    signing_timestamp,
)
from firmware_bridge.motors import MotorCommandError, ThrustModel, actuator_message, decode_actuator_message
from firmware_bridge.rotations import quaternion_from_euler, rotation_matrix
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample, all_finite
from firmware_bridge.scheduling import pin_to_cpu, set_realtime_priority
from firmware_bridge.transport import open_link
from sim.autopilot import AutopilotCore, AutopilotSettings
from sim.scenario import load_scenario

VEHICLE = load_vehicle()
G = VEHICLE.gravity_mps2
F32 = 1e-6  # MAVLink carries float32: relative round-off ~6e-8, absolute tolerance for O(1) values




def wire(msg, system=1, component=1):
    """Pack a message to MAVLink 2 bytes and parse it back, as the receiving end would."""
    sender = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    receiver = mavlink.MAVLink(None)
    out = receiver.parse_char(msg.pack(sender))
    assert out is not None and out.get_type() == msg.get_type()
    return out


# ----------------------------------------------------------------------------- frames
def test_paper_yaw_of_plus_30_degrees_is_px4_yaw_of_minus_30_degrees():
    s, c = math.sin(math.radians(15)), math.cos(math.radians(15))
    q_paper = np.array([c, 0.0, 0.0, s])  # +30 deg about z up: nose from north towards west
    np.testing.assert_allclose(frames.quaternion_paper_to_ned(q_paper), [c, 0.0, 0.0, -s], atol=1e-15)
    # the nose (body x) points 30 deg west of north: NED (cos 30, -sin 30, 0)
    nose_ned = rotation_matrix(frames.quaternion_paper_to_ned(q_paper)) @ [1.0, 0.0, 0.0]
    np.testing.assert_allclose(nose_ned, [math.sqrt(3) / 2, -0.5, 0.0], atol=1e-15)


def test_roll_is_the_same_angle_in_both_frames():
    phi = math.radians(20)
    q_paper = quaternion_from_euler(phi, 0.0, 0.0)  # left wing up
    q_ned = frames.quaternion_paper_to_ned(q_paper)
    np.testing.assert_allclose(q_ned, [math.cos(phi / 2), math.sin(phi / 2), 0.0, 0.0], atol=1e-15)
    # the right wing (FRD y) goes down: NED (0, cos 20, +sin 20), z down positive
    np.testing.assert_allclose(rotation_matrix(q_ned) @ [0.0, 1.0, 0.0], [0.0, math.cos(phi), math.sin(phi)], atol=1e-15)


def test_paper_pitch_nose_down_is_negative_px4_pitch():
    theta = math.radians(10)
    q_paper = quaternion_from_euler(0.0, theta, 0.0)  # about y left: nose down
    q_ned = frames.quaternion_paper_to_ned(q_paper)
    np.testing.assert_allclose(q_ned, [math.cos(theta / 2), 0.0, -math.sin(theta / 2), 0.0], atol=1e-15)
    # nose below the horizon: NED z (down) component +sin 10
    np.testing.assert_allclose(rotation_matrix(q_ned) @ [1.0, 0.0, 0.0], [math.cos(theta), 0.0, math.sin(theta)], atol=1e-15)


def test_quaternion_map_conjugates_the_rotation_by_the_flip_for_any_attitude():
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(
            rotation_matrix(frames.quaternion_ned_to_paper(q)), frames.FLIP @ rotation_matrix(q) @ frames.FLIP, atol=1e-12
        )
        np.testing.assert_allclose(frames.quaternion_paper_to_ned(frames.quaternion_ned_to_paper(q)), q, atol=0)


def test_vectors_flip_y_and_z():
    np.testing.assert_array_equal(frames.ned_to_paper([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(frames.frd_to_body([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


# ----------------------------------------------------------------------------- telemetry codec
def test_specific_force_at_rest_is_minus_g_on_frd_z_and_plus_g_on_paper_z():
    msg = wire(telemetry.encode_highres_imu(ImuSample(0.005, np.array([0.0, 0.0, G]), np.zeros(3))))
    assert (msg.xacc, msg.yacc) == (0.0, 0.0)
    assert msg.zacc == pytest.approx(-G, rel=F32)
    assert msg.time_usec == 5000
    assert msg.fields_updated & 0b111111 == 0b111111
    back = telemetry.decode(msg)
    np.testing.assert_allclose(back.specific_force_mps2, [0.0, 0.0, G], rtol=F32)


def test_round_trips_through_mavlink_bytes():
    rng = np.random.default_rng(1)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    imu = ImuSample(12.345, rng.normal(size=3) * 5, rng.normal(size=3))
    att = AttitudeSample(12.345, q, rng.normal(size=3))
    pos = PositionSample(12.345, rng.normal(size=3) * 10, rng.normal(size=3))
    imu2 = telemetry.decode(wire(telemetry.encode_highres_imu(imu)))
    att2 = telemetry.decode(wire(telemetry.encode_attitude_quaternion(att)))
    pos2 = telemetry.decode(wire(telemetry.encode_local_position_ned(pos)))
    assert imu2.time_s == pytest.approx(12.345, abs=1e-6)
    assert att2.time_s == pytest.approx(12.345, abs=1e-3) and pos2.time_s == pytest.approx(12.345, abs=1e-3)
    np.testing.assert_allclose(imu2.specific_force_mps2, imu.specific_force_mps2, rtol=F32, atol=F32)
    np.testing.assert_allclose(imu2.rate_radps, imu.rate_radps, rtol=F32, atol=F32)
    np.testing.assert_allclose(att2.quaternion, att.quaternion, atol=F32)
    np.testing.assert_allclose(att2.rate_radps, att.rate_radps, rtol=F32, atol=F32)
    np.testing.assert_allclose(pos2.position_m, pos.position_m, rtol=F32, atol=F32)
    np.testing.assert_allclose(pos2.velocity_mps, pos.velocity_mps, rtol=F32, atol=F32)


def test_position_one_metre_up_is_ned_z_minus_one():
    msg = wire(telemetry.encode_local_position_ned(PositionSample(0.0, np.array([2.0, 3.0, 1.0]), np.array([0.0, 0.5, -0.2]))))
    assert (msg.x, msg.y, msg.z) == (2.0, -3.0, -1.0)
    assert (msg.vx, msg.vy, msg.vz) == pytest.approx((0.0, -0.5, 0.2), rel=F32)


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: mavlink.MAVLink_highres_imu_message(0, float("nan"), 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 63, 0), "HIGHRES_IMU.xacc"),
        (lambda: mavlink.MAVLink_highres_imu_message(0, 0, 0, -9.8, 0, float("inf"), 0, 0, 0, 0, 0, 0, 0, 0, 63, 0), "HIGHRES_IMU.ygyro"),
        (lambda: mavlink.MAVLink_highres_imu_message(0, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0b000111, 0), "HIGHRES_IMU.fields_updated"),
        (lambda: mavlink.MAVLink_attitude_quaternion_message(0, 1.0, 0, float("nan"), 0, 0, 0, 0, [0, 0, 0, 0]), "ATTITUDE_QUATERNION.q3"),
        (lambda: mavlink.MAVLink_attitude_quaternion_message(0, 0.0, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0]), "ATTITUDE_QUATERNION.q1..q4"),
        (lambda: mavlink.MAVLink_attitude_quaternion_message(0, 1.0, 0, 0, 0, 0, float("-inf"), 0, [0, 0, 0, 0]), "ATTITUDE_QUATERNION.pitchspeed"),
        (lambda: mavlink.MAVLink_local_position_ned_message(0, 0, 0, -1, 0, 0, float("nan")), "LOCAL_POSITION_NED.vz"),
    ],
)
def test_corrupt_fields_are_rejected_naming_message_and_field(make, field):
    with pytest.raises(telemetry.TelemetryError, match=field.replace(".", r"\.")):
        telemetry.decode(wire(make()))


def test_encoding_a_non_finite_sample_is_refused():
    with pytest.raises(telemetry.TelemetryError, match="ImuSample.rate_radps"):
        telemetry.encode_highres_imu(ImuSample(0.0, np.zeros(3), np.array([0.0, np.nan, 0.0])))


def test_non_telemetry_messages_decode_to_none():
    assert telemetry.decode(wire(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3))) is None


# ----------------------------------------------------------------------------- thrust model
def test_level_hover_command_is_mg_over_4_umax_for_a_linear_model():
    model = ThrustModel(VEHICLE.thrust_max_n, VEHICLE.thrust_model_factor)  # thrust_model_factor 0
    c = model.command(np.full(4, VEHICLE.hover_thrust_n))
    np.testing.assert_allclose(c, 0.817 * 9.81 / (4 * 10.1), rtol=1e-12)  # 0.19838 (paper: 0.199)


def test_thrust_model_matches_hand_computed_quadratic_and_inverts():
    model = ThrustModel(thrust_max_n=10.0, factor=0.5)
    # f = 10 (0.5 c + 0.5 c^2): c = 0.5 -> 3.75 N; c = 1 -> 10 N; c = 0 -> 0
    np.testing.assert_allclose(model.thrust_n([0.0, 0.5, 1.0, 0.2]), [0.0, 3.75, 10.0, 1.2], rtol=1e-12)
    c = np.array([0.0, 0.13, 0.5, 0.97])
    np.testing.assert_allclose(model.command(model.thrust_n(c)), c, atol=1e-12)
    tiny = model.command([1e-12, 0, 0, 0])[0]  # the stable root has no cancellation near 0
    assert tiny == pytest.approx(1e-12 / 10.0 / 0.5, rel=1e-6)


def test_commands_are_clamped_and_non_finite_thrust_is_refused():
    model = ThrustModel(VEHICLE.thrust_max_n, VEHICLE.thrust_model_factor)
    np.testing.assert_array_equal(model.command([-3.0, 0.0, 50.0, VEHICLE.thrust_max_n]), [0.0, 0.0, 1.0, 1.0])
    with pytest.raises(MotorCommandError, match="not finite"):
        model.command([1.0, np.nan, 1.0, 1.0])
    with pytest.raises(MotorCommandError, match="4 elements"):
        model.command([1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="THR_MDL_FAC"):
        ThrustModel(10.0, 1.5)


def test_actuator_message_carries_motors_1_to_4_and_zeros():
    msg = wire(actuator_message([0.1, 0.2, 0.3, 0.4], time_usec=123456), component=191)
    assert (msg.target_system, msg.target_component, msg.group_mlx, msg.time_usec) == (1, 1, 0, 123456)
    np.testing.assert_allclose(msg.controls, [0.1, 0.2, 0.3, 0.4, 0, 0, 0, 0], rtol=F32)
    np.testing.assert_allclose(decode_actuator_message(msg), [0.1, 0.2, 0.3, 0.4], rtol=F32)
    with pytest.raises(MotorCommandError, match=r"in \[0, 1\]"):
        actuator_message([0.1, 1.2, 0.3, 0.4], 0)


@pytest.mark.parametrize(
    "controls, group, match",
    [([0.1, float("nan"), 0, 0, 0, 0, 0, 0], 0, r"controls\[1\] is not finite"),
     ([0.1, 0.1, -0.5, 0, 0, 0, 0, 0], 0, r"controls\[2\] must be in"),
     ([0.1, 0.1, 0.1, 0.1, 0, 0, 0, 0], 2, "group_mlx")],
)
def test_bad_actuator_messages_are_rejected(controls, group, match):
    msg = wire(mavlink.MAVLink_set_actuator_control_target_message(0, group, 1, 1, controls))
    with pytest.raises(MotorCommandError, match=match):
        decode_actuator_message(msg)


# ----------------------------------------------------------------------------- link
@pytest.mark.parametrize(
    "url, kind, device, baud",
    [
        ("udpin:0.0.0.0:14540", "udpin", "udpin:0.0.0.0:14540", 921600),
        ("udpin://0.0.0.0:14540", "udpin", "udpin:0.0.0.0:14540", 921600),
        ("udpout:127.0.0.1:14540", "udpout", "udpout:127.0.0.1:14540", 921600),
        ("tcp:192.168.1.4:5760", "tcp", "tcp:192.168.1.4:5760", 921600),
        ("tcpin:0.0.0.0:5760", "tcpin", "tcpin:0.0.0.0:5760", 921600),
        ("serial:/dev/ttyAMA0:921600", "serial", "/dev/ttyAMA0", 921600),
        ("serial:/dev/ttyUSB0:57600", "serial", "/dev/ttyUSB0", 57600),
        ("serial:/dev/ttyACM0", "serial", "/dev/ttyACM0", 921600),
    ],
)
def test_link_urls(url, kind, device, baud):
    ep = parse_url(url)
    assert (ep.kind, ep.device, ep.baud) == (kind, device, baud)


@pytest.mark.parametrize("url, match", [("udp-in:1.2.3.4:5", "unknown scheme"), ("udpin:1.2.3.4", "HOST:PORT"),
                                        ("udpout:host:99999", "PORT in"), ("14540", "SCHEME"), ("serial:", "DEVICE")])
def test_bad_link_urls_are_explained(url, match):
    with pytest.raises(LinkError, match=match):
        parse_url(url)


def test_constructing_a_link_does_no_io(tmp_path):
    port = free_udp_port()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", tlog_path=tmp_path / "x.tlog")
    assert not link.is_open and not (tmp_path / "x.tlog").exists()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # the port is still free
    with pytest.raises(LinkError, match="connect"):
        link.send(mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3))


def test_heartbeat_goes_out_once_per_second_of_the_given_clock():
    with MavlinkLink(f"udpout:127.0.0.1:{free_udp_port()}") as link:
        for k in range(31):  # 0.0 .. 3.0 s in 0.1 s steps
            link.service(now_s=100.0 + 0.1 * k)
        assert link.stats.heartbeats_sent == 4  # at 0, 1, 2 and 3 s


def test_peer_state_follows_px4_heartbeats():
    peer = PeerState()
    assert not peer.connected(0.0) and not peer.armed and not peer.offboard
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 6 << 16, 4, 3,
    )
    peer.update(hb, now_s=10.0)
    assert peer.armed and peer.offboard and peer.main_mode == 6 and peer.connected(12.9) and not peer.connected(13.1)
    peer.update(mavlink.MAVLink_heartbeat_message(2, 12, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode(3), 3, 3), 11.0)
    assert not peer.armed and not peer.offboard and peer.main_mode == 3
    assert px4_custom_mode(6) == 6 << 16 and px4_custom_mode(4, 3) == (3 << 24) | (4 << 16)


def _pump(a, b, rounds=50):
    """Let two links exchange whatever is due; returns what b received."""
    got = []
    for _ in range(rounds):
        while (m := a.recv(0.0)) is not None:
            pass
        while (m := b.recv(0.002)) is not None:
            got.append(m)
    return got


def test_stream_requests_one_in_flight_until_acknowledged_and_tlog_records_both_ways(tmp_path):
    port = free_udp_port()
    tlog = tmp_path / "companion.tlog"
    companion = MavlinkLink(f"udpin:127.0.0.1:{port}", tlog_path=tlog)
    autopilot = MavlinkLink(f"udpout:127.0.0.1:{port}", component_id=1, peer_component=191, heartbeat=None)
    with companion, autopilot:
        companion.request_streams({"HIGHRES_IMU": 200.0, "ATTITUDE_QUATERNION": 100.0, "LOCAL_POSITION_NED": 50.0})
        companion.recv(0.0)  # nothing can leave a udpin link before the peer is heard
        autopilot.send(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
        requests = []
        for _ in range(200):
            companion.recv(0.002)
            msg = autopilot.recv(0.002)
            if msg is not None and msg.get_type() == "COMMAND_LONG":
                assert msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and (msg.target_system, msg.target_component) == (1, 1)
                requests.append((int(msg.param1), msg.param2))
                autopilot.send(mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 1, 191))
            if not companion.pending_requests:
                break
        assert requests == [(105, 5000.0), (31, 10000.0), (32, 20000.0)]  # in order, each once
        assert companion.stream_results == {105: 0, 31: 0, 32: 0}
        assert companion.peer.heartbeats == 1
    records = _tlog_records(tlog.read_bytes())
    sources = {(sysid, compid, msgid) for _, sysid, compid, msgid in records}
    assert (1, 1, 0) in sources and (1, 191, 0) in sources  # heartbeats both ways
    heartbeat = next(m for m in _tlog_messages(tlog.read_bytes()) if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191)
    assert (heartbeat.type, heartbeat.autopilot) == (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID)
    assert (1, 191, 76) in sources and (1, 1, 77) in sources  # COMMAND_LONG out, COMMAND_ACK in


def _tlog_messages(data):
    """The decoded messages of a tlog, in order."""
    parser = mavlink.MAVLink(None)
    out, i = [], 0
    while i < len(data):
        length = 12 + data[i + 9]
        out.append(parser.parse_char(data[i + 8:i + 8 + length]))
        i += 8 + length
    return out


def _tlog_records(data):
    """(timestamp_us, sysid, compid, msgid) of each MAVLink 2 record of a tlog."""
    out, i = [], 0
    while i < len(data):
        (usec,) = struct.unpack(">Q", data[i:i + 8])
        assert data[i + 8] == 0xFD
        length = 12 + data[i + 9]
        frame = data[i + 8:i + 8 + length]
        out.append((usec, frame[5], frame[6], int.from_bytes(frame[7:10], "little")))
        i += 8 + length
    return out


def test_corrupt_frames_and_fields_do_not_lose_the_rest_of_the_stream():
    port = free_udp_port()
    sender = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    good = [telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, G]), np.zeros(3))) for t in (0.005, 0.010)]
    frame_ok_1, frame_ok_2 = (m.pack(sender) for m in good)
    corrupt = bytearray(good[0].pack(sender))
    corrupt[-1] ^= 0xFF  # bad CRC
    nan_imu = mavlink.MAVLink_highres_imu_message(7000, float("nan"), 0, -G, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 63, 0).pack(sender)
    with MavlinkLink(f"udpin:127.0.0.1:{port}", heartbeat=None) as link:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.sendto(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(sender), ("127.0.0.1", port))  # pins the peer
            raw.sendto(frame_ok_1 + bytes(corrupt) + b"\x00junk" + nan_imu + frame_ok_2, ("127.0.0.1", port))
        decoded, rejected = [], []
        for _ in range(20):
            msg = link.recv(0.05)
            if msg is None:
                break
            if msg.get_type() == "HEARTBEAT":
                continue
            try:
                decoded.append(telemetry.decode(msg).time_s)
            except telemetry.TelemetryError as exc:
                rejected.append(str(exc))
        assert decoded == pytest.approx([0.005, 0.010])
        assert len(rejected) == 1 and "HIGHRES_IMU.xacc" in rejected[0]
        assert link.stats.bad_frame >= 1


def test_a_datagram_that_waited_in_the_socket_is_stamped_with_its_arrival_not_its_read():
    """The loop's latency and its late-command gap start when the sample arrived: time it waited
    unread (the loop busy or descheduled) delays its command as much."""
    port = free_udp_port()
    sender = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with MavlinkLink(f"udpin:127.0.0.1:{port}", heartbeat=None) as link:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.sendto(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(sender), ("127.0.0.1", port))
            sent = time.perf_counter()
            time.sleep(0.2)  # unread meanwhile
            msg = link.recv(0.5)
        read = time.perf_counter()
        assert msg is not None and msg.get_type() == "HEARTBEAT"
        assert sent - 0.01 <= link.last_arrival_perf_s <= sent + 0.05 and read - link.last_arrival_perf_s >= 0.19


def test_realtime_priority_outside_1_to_99_is_refused():
    with pytest.raises(ValueError, match="1..99"):
        set_realtime_priority(0)


def test_pin_to_cpu_binds_the_calling_thread_only_and_names_a_cpu_it_may_not_use():
    allowed = sorted(os.sched_getaffinity(0))
    seen = {}

    def pinned():
        pin_to_cpu(allowed[-1])
        seen["thread"] = os.sched_getaffinity(0)

    worker = threading.Thread(target=pinned)
    worker.start()
    worker.join()
    assert seen["thread"] == {allowed[-1]}
    assert sorted(os.sched_getaffinity(0)) == allowed  # this thread was not moved
    with pytest.raises(ValueError, match=f"CPU {max(allowed) + 1} is not one"):
        pin_to_cpu(max(allowed) + 1)


# ----------------------------------------------------------------------------- signing
MAVLINK_IFLAG_SIGNED = 0x01
SIGNATURE_BLOCK = 13  # link id (1), time stamp (6, 10 us since 2015-01-01, little-endian), signature (6)


def verified_signature(frame: bytes, key: bytes) -> tuple[int, int]:
    """(link id, time stamp) of a MAVLink 2 frame signed with ``key``; AssertionError naming what is wrong.

    pymavlink's algorithm: the signature is sha256(key + header + payload + crc + link id + time stamp)[:6],
    the frame's last 6 bytes; the 13-byte block follows the CRC, and only a frame whose incompatibility
    flags (byte 2) carry MAVLINK_IFLAG_SIGNED has one."""
    assert frame[0] == 0xFD, f"not a MAVLink 2 frame: start byte {frame[0]:#04x}"
    assert frame[2] & MAVLINK_IFLAG_SIGNED, f"unsigned: incompatibility flags {frame[2]:#04x}"
    assert len(frame) == 10 + frame[1] + 2 + SIGNATURE_BLOCK, f"{len(frame)} bytes for a {frame[1]}-byte payload"
    assert frame[-6:] == hashlib.sha256(key + frame[:-6]).digest()[:6], "the signature does not match the key"
    return frame[-SIGNATURE_BLOCK], int.from_bytes(frame[-12:-6], "little")


def _signed_frame(msg, key, system=1, component=1, timestamp=None, link_id=0) -> bytes:
    enc = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    enc.signing.secret_key, enc.signing.link_id, enc.signing.sign_outgoing = key, link_id, True
    enc.signing.timestamp = signing_timestamp() if timestamp is None else timestamp
    return bytes(msg.pack(enc))


def _tlog_frames(data: bytes) -> list[bytes]:
    """The raw frames of a tlog (8-byte time stamp, then the frame; signed frames 13 bytes longer)."""
    out, i = [], 0
    while i < len(data):
        frame = data[i + 8:]
        length = 12 + frame[1] + (SIGNATURE_BLOCK if frame[2] & MAVLINK_IFLAG_SIGNED else 0)
        out.append(frame[:length])
        i += 8 + length
    return out


@pytest.fixture
def signing_key_file(tmp_path):
    path = tmp_path / "signing.key"
    path.write_bytes(os.urandom(32))
    path.chmod(0o600)
    return path


def _signing_companion(key_file, tlog=None, signing=True):
    """A companion app with a recording controller on an in-memory link; ``signing``: with the key file."""
    controller = hostile.StubController(VEHICLE)
    settings = AppSettings(vehicle=VEHICLE, engage_immediately=True, status_period_s=0.0, control_period_s=0.005, min_imu_rate_hz=0.0,
                           signing_key_path=key_file if signing else None, tlog_path=tlog)
    app = CompanionApp(settings, controller, out=io.StringIO())
    transport = hostile.MemoryTransport()
    app.link.connect(transport)
    return app, controller, transport


def _hover_set(t):
    return [telemetry.encode_local_position_ned(PositionSample(t, np.array([0.0, 0.0, 1.0]), np.zeros(3))),
            telemetry.encode_attitude_quaternion(AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.zeros(3))),
            telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, G]), np.zeros(3)))]


def _give(app, transport, *frames):
    for frame in frames:
        transport.inbox.append((frame, hostile.AUTOPILOT_ADDRESS))
        app._drain(app.link.recv(0.0))


def test_every_frame_a_signing_companion_sends_is_signed_with_its_key(tmp_path, signing_key_file):
    """Not the start byte (0xFD starts an unsigned MAVLink 2 frame as well): the signed flag, the 13-byte block
    after the CRC, the link id, a time stamp that rises and follows the wall clock, and the signature itself,
    recomputed from the key; the same in the .tlog."""
    key = signing_key_file.read_bytes()
    start = signing_timestamp()
    app, controller, transport = _signing_companion(signing_key_file, tlog=tmp_path / "companion.tlog")
    # each frame its own time stamp: frames signed within one 10 us tick would share one, and all but
    # the first be refused as replays (so on a fast machine fewer than 61 would be recorded)
    stamp = itertools.count(start)
    _give(app, transport, _signed_frame(hostile.heartbeat(), key, timestamp=next(stamp)))
    for k in range(1, 21):
        _give(app, transport, *(_signed_frame(m, key, timestamp=next(stamp)) for m in _hover_set(0.005 * k)))
    app.link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
    app._status_text(mavlink.MAV_SEVERITY_NOTICE, "signed")
    app.link.close()
    frames = [f for f, _ in transport.sent]
    kinds = {int.from_bytes(f[7:10], "little") for f in frames}
    assert {0, 76, 139, 253} <= kinds and len(frames) >= 23  # heartbeat, COMMAND_LONG, SET_ACTUATOR_CONTROL_TARGET x 20, STATUSTEXT
    blocks = [verified_signature(f, key) for f in frames]
    assert {link_id for link_id, _ in blocks} == {app.link.signing_link_id}
    stamps = [stamp for _, stamp in blocks]
    assert all(b > a for a, b in zip(stamps, stamps[1:])) and start - 100 <= stamps[0] and stamps[-1] <= signing_timestamp() + 100_000
    parser = mavlink.MAVLink(None)  # pymavlink's own check agrees
    parser.signing.secret_key = key
    assert [parser.parse_char(f) is not None for f in frames].count(True) == len(frames) == parser.signing.goodsig_count
    # the verification can fail: another key, any byte changed, the same message unsigned (which starts with 0xFD too)
    with pytest.raises(AssertionError, match="does not match"):
        verified_signature(frames[0], os.urandom(32))
    for i in (4, 10, len(frames[1]) - 16, len(frames[1]) - 8, len(frames[1]) - 1):
        changed = bytearray(frames[1])
        changed[i] ^= 0x01
        with pytest.raises(AssertionError):
            verified_signature(bytes(changed), key)
    unsigned = hostile.pack(actuator_message(np.full(4, 0.5), 5000), 1, 191)
    assert unsigned[0] == 0xFD
    with pytest.raises(AssertionError, match="unsigned"):
        verified_signature(unsigned, key)
    # the .tlog: every frame recorded, both ways, is signed with the key (received ones by the autopilot's ids)
    recorded = _tlog_frames((tmp_path / "companion.tlog").read_bytes())
    assert len([f for f in recorded if (f[5], f[6]) == (1, 191)]) == len(frames)
    assert len([f for f in recorded if (f[5], f[6]) == (1, 1)]) == 61
    for frame in recorded:
        verified_signature(frame, key)


def test_forged_telemetry_to_a_signing_companion_is_refused_and_counted_by_kind(signing_key_file):
    """Unsigned, signed with another key, a genuine frame replayed, the right key with a time stamp older than its
    stream's last, a new stream more than a minute old: each refused and counted as such, the controller given the
    genuine samples alone. The negative control: the same unsigned frame reaches a companion that does not sign."""
    key, other = signing_key_file.read_bytes(), os.urandom(32)
    app, controller, transport = _signing_companion(signing_key_file)
    now = signing_timestamp()
    _give(app, transport, _signed_frame(hostile.heartbeat(), key, timestamp=now))
    _give(app, transport, *(_signed_frame(m, key, timestamp=now + 1 + i) for i, m in enumerate(_hover_set(0.005))))
    genuine = _signed_frame(_hover_set(0.010)[2], key, timestamp=now + 10)
    _give(app, transport, genuine)
    assert controller.last_imu.time_s == pytest.approx(0.010)
    forged_imu = hostile.misleading(_hover_set(0.015)[2])  # plausible, misleading, the next time stamp
    forged = {
        "unsigned": [hostile.pack(forged_imu)],
        "bad_signature": [_signed_frame(forged_imu, other, timestamp=now + 20), _signed_frame(forged_imu, other, timestamp=2**48 - 1)],
        "replayed": [genuine, _signed_frame(forged_imu, key, timestamp=now + 5),  # the genuine frame again; older than the last
                     _signed_frame(forged_imu, key, timestamp=now - 61 * 100_000, link_id=7)],  # a new stream, 61 s old
    }
    before = app.rejections()
    for group in forged.values():
        _give(app, transport, *group)
    _give(app, transport, hostile.pack(hostile.heartbeat(armed=False)))  # unsigned: accepted as HEARTBEAT, changes nothing
    after = app.rejections()
    assert {k: after[k] - before[k] for k in SIGNING_REJECTION_KINDS} == {k: len(v) for k, v in forged.items()}
    assert app.link.stats.unsigned_accepted == 1 and app.link.peer.armed
    assert controller.last_imu.time_s == pytest.approx(0.010)  # no cycle on any forged sample
    _give(app, transport, _signed_frame(_hover_set(0.015)[2], key, timestamp=now + 30))  # the genuine stream goes on
    assert controller.last_imu.time_s == pytest.approx(0.015) and float(controller.last_imu.rate_radps[0]) == 0.0
    # the negative control: without signing, the same unsigned frame is a sample like any other
    plain, plain_controller, plain_transport = _signing_companion(signing_key_file, signing=False)
    _give(plain, plain_transport, hostile.pack(hostile.heartbeat()), *(hostile.pack(m) for m in _hover_set(0.010)), *forged["unsigned"])
    assert plain_controller.last_imu.time_s == pytest.approx(0.015) and float(plain_controller.last_imu.rate_radps[0]) == pytest.approx(1.0)


def test_forged_commands_to_a_signing_autopilot_are_refused_and_counted_and_not_applied(signing_key_file):
    """The mock autopilot's link (as sim/autopilot.py opens it: its ids, no source filter, the key): zero-thrust
    SET_ACTUATOR_CONTROL_TARGET unsigned, signed with another key, replayed, older than its stream, on a new
    stream a minute old; refused and counted, the genuine command alone applied. Without signing, the unsigned
    one is applied."""
    key, other = signing_key_file.read_bytes(), os.urandom(32)
    scenario = load_scenario("single_fault")
    now = signing_timestamp()
    hover, off = actuator_message(np.full(4, 0.5), 5000), actuator_message(np.zeros(4), 5000)
    genuine = _signed_frame(hover, key, 1, 191, timestamp=now)
    forged = {
        "unsigned": [hostile.pack(off, 1, 191)],
        "bad_signature": [_signed_frame(off, other, 1, 191, timestamp=now + 10)],
        "replayed": [genuine, _signed_frame(off, key, 1, 191, timestamp=now - 1),
                     _signed_frame(off, key, 1, 191, timestamp=now - 61 * 100_000, link_id=3)],
    }

    def applied(signing):
        link = open_link("udpout:127.0.0.1:14540", role="autopilot", system_id=1, component_id=1, peer_system=1, peer_component=191,
                         heartbeat=None, source_filter=False, signing_key=key if signing else None)
        transport = hostile.MemoryTransport()
        transport.pin(("127.0.0.1", 14540))  # udpout: its peer from the start
        link.connect(transport)
        core = AutopilotCore(scenario, AutopilotSettings())
        commands = []
        for frame in ([genuine] if signing else []) + [f for group in forged.values() for f in group]:
            transport.inbox.append((frame, ("127.0.0.1", 14540)))
            while (msg := link.recv(0.0)) is not None:
                if core.accept_command(msg):
                    commands.append(core.last_command.copy())
        return link.stats, commands

    stats, commands = applied(signing=True)
    assert {k: getattr(stats, k) for k in SIGNING_REJECTION_KINDS} == {k: len(v) for k, v in forged.items()}
    assert len(commands) == 1 and np.allclose(commands[0], 0.5)
    _, unsigned_commands = applied(signing=False)
    assert np.allclose(unsigned_commands[0], 0.0)  # the negative control: the forged zero thrust flies


def test_all_finite_is_the_term_by_term_check():
    """all_finite's shortcut through the sum must agree with math.isfinite term by term, including the sums that
    are not finite although every term is (overflow) and the infinities that cancel to NaN."""
    special = [0.0, -2.5, 1e308, -1e308, math.inf, -math.inf, math.nan]
    for n in range(4):
        for values in itertools.product(special, repeat=n):
            assert all_finite(list(values)) == all(map(math.isfinite, values)), values
