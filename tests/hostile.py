"""Hostile input for the companion: frame builders, a sender with its own socket, Hypothesis
strategies and the fuzz harness (the companion's real input path without sockets).

Used by tests/test_security.py and benchmarks/fuzz.py.
"""

from __future__ import annotations

import io
import math
import random
import socket
import threading
import time

import numpy as np
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from companion.app import AppSettings, CompanionApp
from companion.config import load_vehicle
from firmware_bridge import contract

VEHICLE = load_vehicle()
AUTOPILOT_ADDRESS = ("127.0.0.1", 14580)  # where the fuzzed autopilot "sends from"
STRANGER_ADDRESS = ("127.0.0.1", 40000)
FOREIGN_SYSTEM_ID = 77
TELEMETRY_TYPES = ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")


# ----------------------------------------------------------------------------- frames
def pack(msg, system=contract.AUTOPILOT_SYSTEM_ID, component=contract.AUTOPILOT_COMPONENT_ID) -> bytes:
    """``msg`` as a MAVLink 2 frame from ``system``/``component``."""
    return bytes(msg.pack(mavlink.MAVLink(None, srcSystem=system, srcComponent=component)))


def heartbeat(armed=True, offboard=True):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, contract.px4_custom_mode(6 if offboard else 3), 4, 3
    )


def telemetry_message(kind: str, time_s: float, values):
    """A telemetry message with raw field values (NED/FRD, as on the wire); ``values`` as many as the type needs."""
    v = [float(x) for x in values]
    if kind == "HIGHRES_IMU":  # xacc.. zgyro, 6 values
        return mavlink.MAVLink_highres_imu_message(int(time_s * 1e6) & (2**64 - 1), *v[:6], 0, 0, 0, 0, 0, 0, 0, 0b111111, 0)
    if kind == "ATTITUDE_QUATERNION":  # q1..q4, rates, 7 values
        return mavlink.MAVLink_attitude_quaternion_message(int(time_s * 1e3) & 0xFFFFFFFF, *v[:7], [0.0] * 4)
    return mavlink.MAVLink_local_position_ned_message(int(time_s * 1e3) & 0xFFFFFFFF, *v[:6])  # x..vz


VALUE_COUNT = {"HIGHRES_IMU": 6, "ATTITUDE_QUATERNION": 7, "LOCAL_POSITION_NED": 6}


def hover_values(kind: str, rng: random.Random):
    """Plausible hover values near (0, 0, 1 m up), level, as the autopilot would send them."""
    if kind == "HIGHRES_IMU":
        return [rng.gauss(0, 0.05), rng.gauss(0, 0.05), -9.81 + rng.gauss(0, 0.05)] + [rng.gauss(0, 0.01) for _ in range(3)]
    if kind == "ATTITUDE_QUATERNION":
        return [1.0, 0.0, 0.0, 0.0] + [rng.gauss(0, 0.01) for _ in range(3)]
    return [rng.gauss(0, 0.01), rng.gauss(0, 0.01), -1.0 + rng.gauss(0, 0.01)] + [rng.gauss(0, 0.01) for _ in range(3)]


def hostile_datagram(rng: random.Random, time_s: float) -> bytes:
    """One datagram of the attack mix: garbage, corrupt frames, NaN telemetry and a (3, 0, 0, 0)
    quaternion from the autopilot's own ids, well-formed telemetry and heartbeats from system 77."""
    kind = rng.choice(TELEMETRY_TYPES)
    choice = rng.randrange(6)
    if choice == 0:
        return rng.randbytes(rng.randrange(1, 300))
    if choice == 1:
        frame = bytearray(pack(telemetry_message(kind, time_s, hover_values(kind, rng))))
        frame[rng.randrange(len(frame))] ^= rng.randrange(1, 256)
        return bytes(frame[: rng.randrange(1, len(frame) + 1)])
    if choice == 2:
        values = hover_values(kind, rng)
        values[rng.randrange(len(values))] = rng.choice((math.nan, math.inf, -math.inf))
        return pack(telemetry_message(kind, time_s, values))
    if choice == 3:
        return pack(telemetry_message("ATTITUDE_QUATERNION", time_s, [3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    if choice == 4:  # a plausible but wrong vehicle state: 5 m off, tilted, falling
        values = {"HIGHRES_IMU": [3.0, -2.0, -2.0, 1.5, -1.0, 2.0],
                  "ATTITUDE_QUATERNION": [0.9, 0.3, 0.3, 0.1, 1.0, -1.0, 0.5],
                  "LOCAL_POSITION_NED": [5.0, -5.0, -6.0, 2.0, 2.0, 3.0]}[kind]
        return pack(telemetry_message(kind, time_s, values), system=FOREIGN_SYSTEM_ID)
    return pack(heartbeat(armed=False, offboard=False), system=FOREIGN_SYSTEM_ID)


class HostileSender(threading.Thread):
    """Sends :func:`hostile_datagram` to ``port`` at about ``rate_hz`` frames/s from its own socket,
    and counts every datagram that comes back to it (``received``)."""

    def __init__(self, port: int, rate_hz: float = 500.0, seed: int = 7):
        super().__init__(daemon=True)
        self.target = ("127.0.0.1", port)
        self.period_s = 1.0 / rate_hz
        self.rng = random.Random(seed)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sent = 0
        self.received = 0
        self._halt = threading.Event()

    def run(self) -> None:
        start = time.monotonic()
        while not self._halt.is_set():
            try:
                self.sock.sendto(hostile_datagram(self.rng, time.monotonic() - start), self.target)
                self.sent += 1
            except OSError:
                pass  # the port is not bound yet, or ICMP from an earlier send
            self._drain()
            due = start + self.sent * self.period_s
            self._halt.wait(max(0.0, due - time.monotonic()))
        self._drain()
        self.sock.close()

    def _drain(self) -> None:
        while True:
            try:
                self.sock.recvfrom(65535)
            except (BlockingIOError, ConnectionRefusedError):
                return
            self.received += 1

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5)


# ----------------------------------------------------------------------------- the harness
class MemoryTransport:
    """A link transport without sockets: datagrams in from ``inbox``, frames out into ``sent``."""

    datagrams = True

    def __init__(self):
        self.inbox = []
        self.sent = []  # (frame, address)
        self.peer_address = None

    def pin(self, address):
        self.peer_address = address

    def recv(self, timeout_s):
        if not self.inbox:
            return None
        data, address = self.inbox.pop(0)
        return data, address, time.time_ns()

    def send(self, buf):
        if self.peer_address is None:
            return False
        self.sent.append((bytes(buf), self.peer_address))
        return True

    def close(self):
        pass


class StubController:
    """Cheap: hover thrust plus terms of every input, so whatever passes validation shows in the output."""

    def __init__(self, vehicle):
        self.hover = np.full(4, vehicle.hover_thrust_n)
        self.reference = np.zeros(3)

    def engage(self, position_m):
        self.reference = np.array(position_m, dtype=float)

    def update(self, imu, attitude, position):
        e = (float(np.sum(position.position_m - self.reference)) + float(np.sum(position.velocity_mps))
             + float(np.sum(imu.rate_radps)) + float(np.sum(imu.specific_force_mps2)) + float(np.sum(attitude.quaternion)))
        return self.hover * (1.0 + 0.5 * np.tanh(e)) + np.array([1.0, -1.0, 1.0, -1.0]) * e

    def status(self):
        return {}


class FuzzHarness:
    """The companion's input path: datagrams -> MavlinkLink parser and source filter -> decoders ->
    validation -> CompanionApp's message handler -> a :class:`StubController`; checks every frame sent."""

    def __init__(self):
        self.transport = MemoryTransport()
        settings = AppSettings(vehicle=VEHICLE, engage_immediately=True, status_period_s=0.0, control_period_s=0.005, min_imu_rate_hz=0.0)
        self.app = CompanionApp(settings, StubController(VEHICLE), out=io.StringIO())
        self.app.link.connect(self.transport)
        self.frames = 0
        self.commands = 0
        self._checked = 0
        self._decoder = mavlink.MAVLink(None)
        self.feed(pack(heartbeat()), AUTOPILOT_ADDRESS)  # pins the autopilot

    def feed(self, data: bytes, address=AUTOPILOT_ADDRESS) -> None:
        self.transport.inbox.append((data, address))
        self.app._drain(self.app.link.recv(0.0))
        self.frames += 1
        self._check_sent()

    def _check_sent(self) -> None:
        for frame, address in self.transport.sent[self._checked:]:
            assert address == AUTOPILOT_ADDRESS, f"a frame went to {address}"
            msg = self._decoder.parse_char(frame)
            if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                c = np.array(msg.controls[:4])
                assert np.all(np.isfinite(c)) and np.all((c >= 0.0) & (c <= 1.0)), f"command {c.tolist()}"
                self.commands += 1
        self._checked = len(self.transport.sent)

    def rejections(self) -> dict[str, int]:
        return self.app.rejections()


# ----------------------------------------------------------------------------- Hypothesis strategies
SOURCES = st.sampled_from([(1, 1)] * 6 + [(FOREIGN_SYSTEM_ID, 1), (1, 191), (255, 190)])
WIRE_FLOATS = st.floats(width=32, allow_nan=True, allow_infinity=True)  # the wire's float32, anything it can carry
EXTREME_FLOATS = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-45, 3.4e38, -3.4e38, 1e6, 200.0, 40.0, 3.0])


@st.composite
def frame_bytes(draw):
    """A valid telemetry frame with extreme, NaN or plausible field values and time stamps."""
    kind = draw(st.sampled_from(TELEMETRY_TYPES))
    n = VALUE_COUNT[kind]
    values = draw(st.lists(st.one_of(WIRE_FLOATS, EXTREME_FLOATS), min_size=n, max_size=n))
    time_s = draw(st.one_of(st.floats(0.0, 1e6, width=32), st.sampled_from([0.0, 0.005, 4294967.295, 1.8e13])))
    msg = telemetry_message(kind, time_s, values)
    if kind == "HIGHRES_IMU" and draw(st.booleans()):
        msg.fields_updated = draw(st.integers(0, 0xFFFF))
    return pack(msg, *draw(SOURCES))


@st.composite
def mangled(draw, frames):
    """A frame truncated, with a byte changed, or with a wrong CRC."""
    frame = bytearray(draw(frames))
    how = draw(st.sampled_from(["truncate", "flip", "crc"]))
    if how == "truncate":
        return bytes(frame[: draw(st.integers(0, len(frame) - 1))])
    if how == "flip":
        frame[draw(st.integers(0, len(frame) - 1))] ^= draw(st.integers(1, 255))
        return bytes(frame)
    frame[-1] ^= draw(st.integers(1, 255))
    return bytes(frame)


PLAUSIBLE = st.tuples(st.just("plausible"), st.sampled_from(TELEMETRY_TYPES), st.integers(0, 2**31))
"""A well-formed hover sample; the harness gives it the next time stamp of its stream."""

TIMED = st.tuples(st.just("timed"), st.sampled_from(TELEMETRY_TYPES), st.integers(0, 2**31),
                  st.one_of(st.floats(-1.0, 0.0), st.floats(0.0, 5.0), st.sampled_from([0.0, 1e5])))
"""A well-formed hover sample whose time stamp is its stream's plus a drawn offset (s): repeats, steps back, leaps."""

DATAGRAMS = st.one_of(
    st.binary(max_size=300),
    frame_bytes(),
    mangled(frame_bytes()),
    st.lists(st.one_of(frame_bytes(), st.binary(max_size=40)), min_size=2, max_size=4).map(b"".join),
)
ITEMS = st.one_of(
    PLAUSIBLE, PLAUSIBLE, PLAUSIBLE, TIMED,
    st.tuples(st.just("raw"), DATAGRAMS, st.sampled_from([AUTOPILOT_ADDRESS] * 9 + [STRANGER_ADDRESS])),
)


def run_items(harness: FuzzHarness, items) -> None:
    """Feed Hypothesis-drawn ``items`` to ``harness``, each stream of plausible samples on its own clock."""
    clock = dict.fromkeys(TELEMETRY_TYPES, 0.0)
    for item in items:
        if item[0] in ("plausible", "timed"):
            kind, seed = item[1], item[2]
            clock[kind] += 0.005
            t = clock[kind] + (item[3] if item[0] == "timed" else 0.0)
            harness.feed(pack(telemetry_message(kind, max(t, 0.0), hover_values(kind, random.Random(seed)))))
        else:
            _, data, address = item
            harness.feed(data, address)
