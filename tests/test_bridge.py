"""Firmware bridge: frames, telemetry codec, thrust model, link.

Hand-computed cases: a paper yaw of +30 deg, a roll, a pitch, the specific force at
rest; round trips through real MAVLink 2 bytes; corrupt fields rejected without losing
the rest of the stream; heartbeats, stream requests and the tlog of the link.
"""

import math
import os
import socket
import struct
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.config import load_vehicle
from companion.rotations import quaternion_from_euler, rotation_matrix
from firmware_bridge import frames, telemetry
from firmware_bridge.contract import px4_custom_mode
from firmware_bridge.link import LinkError, MavlinkLink, PeerState, free_udp_port, parse_url
from firmware_bridge.motors import MotorCommandError, ThrustModel, actuator_message, decode_actuator_message
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample
from firmware_bridge.scheduling import pin_to_cpu, set_realtime_priority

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
