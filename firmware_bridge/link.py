"""A MAVLink 2 link chosen by its URL, with heartbeats, stream requests, peer state and a tlog.

URLs (pymavlink's device strings; ``scheme://`` is accepted as well as ``scheme:``):

    udpin:HOST:PORT       listen (the companion's default: udpin:0.0.0.0:14540)
    udpout:HOST:PORT      send to (the mock autopilot's default: udpout:127.0.0.1:14540)
    tcp:HOST:PORT         connect to a TCP server (e.g. PX4 SITL's 4560-style servers)
    tcpin:HOST:PORT       accept one TCP client
    serial:DEVICE[:BAUD]  a serial port, default 921600 baud (e.g. serial:/dev/ttyAMA0:921600)

Constructing a :class:`MavlinkLink` does no I/O; :meth:`MavlinkLink.connect` opens the
port and the tlog. UDP uses sockets of its own (not pymavlink's ``udpin``, which answers every
address it has ever heard from); tcp and serial use pymavlink's ports as byte pipes. Frames
are parsed and packed with pymavlink's MAVLink 2 codec. Only the peer is heard and only the
peer is sent to (:class:`MavlinkLink`). Everything is single-threaded: the owner calls :meth:`MavlinkLink.recv`
in its loop, which also sends the 1 Hz heartbeat, (re)sends pending
MAV_CMD_SET_MESSAGE_INTERVAL requests until acknowledged and tracks the peer's state
(armed, offboard) from its HEARTBEATs.

Signing (optional; :class:`MessageSigning`): with a 32-byte key (:func:`load_signing_key`)
every frame sent is signed (MAVLink 2 signing: SHA-256 over key, frame and a 48-bit time
stamp in 10 us since 2015-01-01) and every frame received must carry a valid signature
with a time stamp newer than the last one accepted on its stream (link id, system,
component); only HEARTBEAT and RADIO_STATUS are accepted unsigned, and an unsigned
HEARTBEAT neither pins the peer nor changes :attr:`MavlinkLink.peer`. The signature is
checked here, not by pymavlink: pymavlink records a stream's time stamp before it compares
the signature, so one forged frame with a huge time stamp would lock the genuine stream out.

Recording: every frame sent or received is appended to the .tlog as an 8-byte
big-endian microsecond UNIX timestamp followed by the raw MAVLink frame, the format of
MAVProxy and QGroundControl telemetry logs that pymavlink's ``mavlogdump.py`` reads.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import select
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from . import contract, framing
from .link_protocol import (
    LinkCapabilities,
    ParameterReader,
    ParameterReadout,
    Severity,
    named_value_messages,
    statustext_message,
)
from .motors import actuator_message

__all__ = [
    "free_udp_port",
    "LinkError",
    "Endpoint",
    "parse_url",
    "PeerState",
    "MavlinkLink",
    "companion_heartbeat",
    "SigningKeyError",
    "SIGNING_KEY_BYTES",
    "UNSIGNED_ALLOWED",
    "SIGNING_REJECTION_KINDS",
    "load_signing_key",
    "signing_timestamp",
    "MessageSigning",
    "open_transport",
]

log = logging.getLogger(__name__)

DEFAULT_SERIAL_BAUD = 921600
PEER_TIMEOUT_S = 3.0  # no heartbeat for this long: the peer is considered lost
_REQUEST_RETRY_S = 1.0
# the kernel's arrival time of each datagram; Python < 3.13 lacks the name of Linux's option 35
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TIMESPEC = struct.Struct("@ll")
_TLOG_FLUSH_S = 1.0


class LinkError(RuntimeError):
    """The link cannot be opened or used; the message names the URL."""


class SigningKeyError(LinkError, ValueError):
    """A signing key file cannot be used; the message names the file (a user's input error)."""


# ----------------------------------------------------------------------------- signing
SIGNING_KEY_BYTES = 32
UNSIGNED_ALLOWED = ("HEARTBEAT", "RADIO_STATUS")
"""The only messages accepted without a signature when signing is on (as PX4 accepts them)."""
SIGNING_REJECTION_KINDS = ("unsigned", "bad_signature", "replayed")
"""Refusals of a signing link: an unsigned frame of another type, a signature that does not
match the key, a time stamp not newer than its stream's last (a replay) or, on a stream not
heard before, more than a minute behind this end's clock."""
_SIGNING_EPOCH_S = 1420070400.0  # 2015-01-01T00:00:00Z
_NEW_STREAM_WINDOW = 60 * 100_000  # 60 s in 10 us units
_IFLAG_SIGNED = 0x01
_SIGNATURE_BLOCK = 13  # link id (1), time stamp (6), signature (6)


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte signing key in ``path``: 32 raw bytes, or 64 hex digits (white space ignored).

    Raises SigningKeyError naming the file when it cannot be read or holds anything else. Keep the
    file out of the repository, readable by the companion's user alone (chmod 600).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key {path}: cannot read: {exc.strerror or exc}") from None
    if len(data) == SIGNING_KEY_BYTES:
        key = data
    else:
        text = b"".join(data.split())
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            key = b""
        if len(key) != SIGNING_KEY_BYTES:
            raise SigningKeyError(
                f"signing key {path}: expected {SIGNING_KEY_BYTES} raw bytes or {2 * SIGNING_KEY_BYTES} hex digits, "
                f"got {len(data)} bytes"
            )
    if key == bytes(SIGNING_KEY_BYTES):
        raise SigningKeyError(f"signing key {path}: all zero (MAVLink's 'signing off' key)")
    if os.name == "posix" and path.stat().st_mode & 0o077:
        log.warning("signing key %s is readable by other users (chmod 600 it)", path)
    return key


def signing_timestamp(now_s: float | None = None) -> int:
    """MAVLink 2 signing time: 10 us units since 2015-01-01 UTC, of the wall clock ``now_s`` (default now)."""
    return int(((time.time() if now_s is None else now_s) - _SIGNING_EPOCH_S) * 100_000)


class MessageSigning:
    """Verification of received MAVLink 2 signatures with one key, and this end's signing clock.

    A stream (link id, system, component) is remembered only once a frame of it has passed
    the signature check, so a forged frame moves nothing.
    """

    def __init__(self, key: bytes):
        if len(key) != SIGNING_KEY_BYTES:
            raise LinkError(f"signing key must be {SIGNING_KEY_BYTES} bytes, got {len(key)}")
        self.key = bytes(key)
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}

    @staticmethod
    def is_signed(frame: bytes) -> bool:
        return len(frame) > 2 and frame[0] == 0xFD and bool(frame[2] & _IFLAG_SIGNED)

    def check(self, frame: bytes, now_s: float | None = None) -> str | None:
        """None when ``frame`` (a whole MAVLink 2 frame) is signed with the key and newer than its
        stream's last; else the refusal's kind (:data:`SIGNING_REJECTION_KINDS`)."""
        if not self.is_signed(frame) or len(frame) < 12 + _SIGNATURE_BLOCK:
            return "unsigned"
        body, signature = frame[:-6], frame[-6:]
        if not hmac.compare_digest(hashlib.sha256(self.key + body).digest()[:6], signature):
            return "bad_signature"
        link_id = frame[-_SIGNATURE_BLOCK]
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self.stream_timestamps.get(stream)
        if last is None:
            if stamp + _NEW_STREAM_WINDOW < signing_timestamp(now_s):
                return "replayed"
        elif stamp <= last:
            return "replayed"
        self.stream_timestamps[stream] = stamp
        return None


# ----------------------------------------------------------------------------- URLs
@dataclass(frozen=True)
class Endpoint:
    """A parsed link URL: ``kind`` (udpin, udpout, tcp, tcpin, serial), pymavlink ``device``, ``baud``."""

    kind: str
    device: str
    baud: int = DEFAULT_SERIAL_BAUD


_NETWORK_KINDS = ("udpin", "udpout", "tcp", "tcpin")


def parse_url(url: str) -> Endpoint:
    """Parse a link URL (see the module docstring); raises LinkError naming what is wrong."""
    if not isinstance(url, str) or not url:
        raise LinkError(f"link URL must be a non-empty string, got {url!r}")
    scheme, sep, rest = url.partition(":")
    if not sep:
        raise LinkError(f"link URL {url!r}: expected SCHEME:..., scheme one of {', '.join(_NETWORK_KINDS + ('serial',))}")
    rest = rest[2:] if rest.startswith("//") else rest
    scheme = scheme.lower()
    if scheme in _NETWORK_KINDS:
        host, sep, port = rest.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise LinkError(f"link URL {url!r}: expected {scheme}:HOST:PORT with PORT in 1..65535")
        return Endpoint(scheme, f"{scheme}:{host}:{int(port)}")
    if scheme == "serial":
        device, sep, baud = rest.rpartition(":")
        if not sep or not baud.isdigit():
            device, baud = rest, str(DEFAULT_SERIAL_BAUD)
        if not device:
            raise LinkError(f"link URL {url!r}: expected serial:DEVICE[:BAUD]")
        return Endpoint("serial", device, int(baud))
    raise LinkError(f"link URL {url!r}: unknown scheme {scheme!r} (expected one of {', '.join(_NETWORK_KINDS + ('serial',))})")


# ----------------------------------------------------------------------------- peer state
@dataclass
class PeerState:
    """What the peer's HEARTBEATs say. ``last_heartbeat_s`` is on ``time.monotonic()``."""

    heartbeats: int = 0
    last_heartbeat_s: float | None = None
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    mav_type: int = 0
    autopilot: int = 0

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def main_mode(self) -> int:
        """PX4 main mode, or -1 when the custom mode is not enabled."""
        if not self.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return -1
        return (self.custom_mode >> 16) & 0xFF

    @property
    def offboard(self) -> bool:
        return self.main_mode == contract.PX4_MAIN_MODE_OFFBOARD

    def connected(self, now_s: float | None = None) -> bool:
        """A heartbeat arrived within the last PEER_TIMEOUT_S seconds."""
        if self.last_heartbeat_s is None:
            return False
        now_s = time.monotonic() if now_s is None else now_s
        return now_s - self.last_heartbeat_s <= PEER_TIMEOUT_S

    def describe(self) -> str:
        if self.last_heartbeat_s is None:
            return "no heartbeat"
        state = "connected" if self.connected() else "LOST"
        mode = "offboard" if self.offboard else f"mode {self.main_mode}"
        return f"{state}, {'armed' if self.armed else 'disarmed'}, {mode}"

    def update(self, msg, now_s: float) -> None:
        self.heartbeats += 1
        self.last_heartbeat_s = now_s
        self.base_mode = msg.base_mode
        self.custom_mode = msg.custom_mode
        self.system_status = msg.system_status
        self.mav_type = msg.type
        self.autopilot = msg.autopilot


def companion_heartbeat():
    """The companion's HEARTBEAT: MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID."""
    return mavlink.MAVLink_heartbeat_message(
        contract.COMPANION_MAV_TYPE, contract.COMPANION_MAV_AUTOPILOT, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )


#: the message types that change the link's own state (:meth:`MavlinkLink._on_message`)
_LINK_STATE_TYPES = frozenset(("HEARTBEAT", "PARAM_VALUE", "COMMAND_ACK"))


@dataclass
class LinkStats:
    """Counters of the link since connect().

    ``received``: messages delivered to the owner; ``wrong_source``: frames (or, from an
    address other than the pinned peer's, whole datagrams) not from the peer's ids and
    transport address; ``bad_frame``: bad CRC, unknown message, truncated or unparsable
    bytes; ``unsent``: frames with nowhere to go (no peer pinned yet) or refused by the OS;
    ``unsigned``, ``bad_signature``, ``replayed``: refused by signing (:data:`SIGNING_REJECTION_KINDS`);
    ``unsigned_accepted``: unsigned HEARTBEAT / RADIO_STATUS let through by a signing link.
    """

    sent: int = 0
    received: int = 0
    bad_frame: int = 0
    wrong_source: int = 0
    unsent: int = 0
    heartbeats_sent: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    unsigned_accepted: int = 0


@dataclass
class _PendingRequest:
    message_id: int
    interval_us: int
    last_sent_s: float = field(default=-1e9)
    attempts: int = 0


# ----------------------------------------------------------------------------- transports
class _UdpTransport:
    """A UDP socket of our own. ``udpin`` binds and sends to the pinned peer alone (none until
    :meth:`pin`); ``udpout`` is a connected socket: the kernel delivers only its destination's
    datagrams, and that destination is its peer from the start."""

    datagrams = True

    def __init__(self, kind: str, host: str, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if kind == "udpin":
                self.sock.bind((host, port))  # no SO_REUSEADDR: nobody else may bind the port too
                self.peer_address = None
            else:
                self.sock.connect((host, port))
                self.peer_address = self.sock.getpeername()
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self._connected = kind == "udpout"
        self._stamped = False
        if _SO_TIMESTAMPNS is not None:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._stamped = True
            except OSError:
                pass

    def pin(self, address) -> None:
        self.peer_address = address

    def recv(self, timeout_s: float):
        """(datagram, source address, arrival ns) or None; the arrival is the kernel's time stamp
        (CLOCK_REALTIME) where the platform has one, else the time of this call."""
        try:
            if timeout_s > 0 and not select.select([self.sock], [], [], timeout_s)[0]:
                return None
            if not self._stamped:
                data, address = self.sock.recvfrom(65535)
                return data, address, time.time_ns()
            data, ancillary, _flags, address = self.sock.recvmsg(65535, socket.CMSG_SPACE(_TIMESPEC.size))
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return None  # ConnectionRefused: an ICMP reply to an earlier send, before the peer listened
        arrival_ns = time.time_ns()
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack(payload[: _TIMESPEC.size])
                arrival_ns = sec * 1_000_000_000 + nsec
        return data, address, arrival_ns

    def send(self, buf) -> bool:
        if self.peer_address is None:
            return False
        try:
            if self._connected:
                self.sock.send(buf)
            else:
                self.sock.sendto(buf, self.peer_address)
        except OSError:
            return False
        return True

    def close(self) -> None:
        self.sock.close()


class _StreamTransport:
    """tcp, tcpin and serial through pymavlink's port classes, as byte pipes only: one peer by construction."""

    datagrams = False

    def __init__(self, endpoint: Endpoint, url: str):
        self.conn = mavutil.mavlink_connection(endpoint.device, baud=endpoint.baud)
        self.peer_address = url

    def pin(self, address) -> None:
        pass

    def recv(self, timeout_s: float):
        try:
            if timeout_s > 0:
                self.conn.select(timeout_s)
            data = self.conn.recv(4096)
        except OSError as exc:  # a reset TCP connection: pymavlink reconnects on the next call
            log.warning("%s: %s", self.peer_address, exc)
            return None
        return (bytes(data), self.peer_address, time.time_ns()) if data else None

    def send(self, buf) -> bool:
        self.conn.write(buf)
        return True

    def close(self) -> None:
        self.conn.close()


class _Writer:
    """The file object of the encoder: MAVLink.send() packs into it, the link sends the bytes."""

    def __init__(self):
        self.frame = b""

    def write(self, buf) -> None:
        self.frame = bytes(buf)


# ----------------------------------------------------------------------------- the link
class MavlinkLink:
    """One MAVLink 2 endpoint.

    Only the peer is heard (``source_filter``, the default): nothing is delivered before the
    peer's first HEARTBEAT from ``peer_system``/``peer_component``; that HEARTBEAT pins the
    peer's transport address (on ``udpin``; the other kinds have one peer by construction),
    and from then on only frames from those ids at that address are delivered; everything
    else is counted in :attr:`stats` and dropped. Frames go to the pinned peer alone. The pin
    holds for the life of the connection: an autopilot that comes back from another address
    needs the link reconnected. Without ``source_filter`` (the mock autopilot, which serves
    ground stations too) every well-formed frame is delivered.

    Args:
        url: where to connect (module docstring).
        system_id, component_id: this end's MAVLink identity (default: the companion's,
            1 and 191, :mod:`firmware_bridge.contract`).
        peer_system, peer_component: whose HEARTBEATs define :attr:`peer` and where
            commands go (default: the autopilot's, 1 and 1).
        heartbeat: callable returning this end's HEARTBEAT message, sent every
            ``heartbeat_period_s``; the companion's by default.
        tlog_path: if given, all traffic both ways is recorded there (received: what is
            delivered).
        source_filter: deliver only the peer's frames (above).
        signing_key: 32 bytes (:func:`load_signing_key`): sign every frame sent and accept
            only validly signed frames, HEARTBEAT and RADIO_STATUS excepted (module docstring);
            None (default): no signing.
        signing_link_id: the link id in this end's signatures (0..255).
    """

    def __init__(
        self,
        url: str,
        *,
        system_id: int = contract.COMPANION_SYSTEM_ID,
        component_id: int = contract.COMPANION_COMPONENT_ID,
        peer_system: int = contract.AUTOPILOT_SYSTEM_ID,
        peer_component: int = contract.AUTOPILOT_COMPONENT_ID,
        heartbeat: Callable[[], object] | None = companion_heartbeat,
        heartbeat_period_s: float = 1.0,
        tlog_path: str | Path | None = None,
        source_filter: bool = True,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
    ):
        self.endpoint = parse_url(url)
        self.url = url
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.peer_system = int(peer_system)
        self.peer_component = int(peer_component)
        self._heartbeat = heartbeat
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.tlog_path = Path(tlog_path) if tlog_path is not None else None
        self.source_filter = bool(source_filter)
        self.signing = MessageSigning(signing_key) if signing_key is not None else None
        if not 0 <= int(signing_link_id) <= 255:
            raise LinkError(f"link {url!r}: signing_link_id must be in 0..255, got {signing_link_id}")
        self.signing_link_id = int(signing_link_id)
        self.peer = PeerState()
        self.stats = LinkStats()
        self.stream_results: dict[int, int] = {}  # message id -> MAV_RESULT of its interval request
        self._transport = None
        self._encoder = None
        self._writer = _Writer()
        self._stream_parser = None
        self._pinned = False
        self._inbox: deque = deque()
        self._tlog = None
        self._last_heartbeat_sent_s = -1e9
        self._last_flush_s = 0.0
        self._pending: dict[int, _PendingRequest] = {}
        self.last_arrival_ns = 0  # when the last delivered message's datagram arrived: the kernel's time stamp (time.time_ns() clock)
        # the same moment on the time.perf_counter() clock: the time it waited in the socket (this process
        # busy or descheduled) counts, as it does for the command it gets
        self.last_arrival_perf_s = 0.0
        # PX4's parameter protocol with the peer (read_parameters / parameters)
        self._params = ParameterReader(self.send, self.peer_system, self.peer_component)

    # ------------------------------------------------------------------ the link face (firmware_bridge.link_protocol)
    @property
    def capabilities(self) -> LinkCapabilities:
        """Alerts (STATUSTEXT) and parameter reads go to the peer on this link."""
        return LinkCapabilities(alerts=True, parameters=True, route=f"MAVLink {self.url}")

    def send_motors(self, controls, time_usec: int) -> None:
        """SET_ACTUATOR_CONTROL_TARGET (:func:`firmware_bridge.motors.actuator_message`) to the peer."""
        self.send(actuator_message(controls, time_usec))

    def send_alert(self, severity: Severity, text: str) -> None:
        """A STATUSTEXT to the peer (recorded in the .tlog; PX4 forwards it to the ground station)."""
        self.send(statustext_message(severity, text))

    def send_named_values(self, time_boot_ms: int, floats, ints) -> None:
        """NAMED_VALUE_FLOAT / NAMED_VALUE_INT to the peer (PX4 forwards them to the ground station)."""
        for msg in named_value_messages(time_boot_ms, floats, ints):
            self.send(msg)

    def read_parameters(self, names) -> None:
        """Read the peer's parameters ``names`` (PARAM_REQUEST_READ, retried; :class:`ParameterReader`)."""
        self._require_open()
        self._params.start(names)

    def parameters(self) -> ParameterReadout:
        return self._params.readout()

    def trusted(self, msg) -> bool:
        """May ``msg`` change what its receiver believes of the peer? Without signing any frame
        delivered; with signing only a signed one (an unsigned HEARTBEAT is let through, not trusted)."""
        return self.signing is None or bool(getattr(msg, "_signed", False))

    def rejection_counts(self) -> dict[str, int]:
        counts = {"wrong_source": self.stats.wrong_source, "bad_frame": self.stats.bad_frame}
        if self.signing is not None:
            counts.update({kind: getattr(self.stats, kind) for kind in SIGNING_REJECTION_KINDS})
        return counts

    # ------------------------------------------------------------------ life cycle
    @property
    def is_open(self) -> bool:
        return self._transport is not None

    @property
    def peer_address(self):
        """The pinned peer's transport address ((host, port) on UDP, the URL otherwise), or None."""
        return self._transport.peer_address if self._transport is not None and self._pinned else None

    def connect(self, transport=None) -> MavlinkLink:
        """Open the port (and the tlog). Raises LinkError naming the URL on failure.

        ``transport``: an already open one instead of the URL's (tests and fuzzing): an
        object with ``datagrams``, ``peer_address``, ``pin(address)``, ``recv(timeout_s) ->
        (bytes, address) | None``, ``send(bytes) -> bool`` and ``close()``.
        """
        if self._transport is not None:
            return self
        if transport is None:
            transport = open_transport(self.url)
        # MAVLink 2 codecs of the common dialect for this link only (pymavlink's module-level
        # dialect is global state chosen by environment variables)
        self._encoder = mavlink.MAVLink(self._writer, srcSystem=self.system_id, srcComponent=self.component_id)
        if self.signing is not None:
            # pymavlink signs what it packs; the received side is checked by self.signing alone
            self._encoder.signing.secret_key = self.signing.key
            self._encoder.signing.link_id = self.signing_link_id
            self._encoder.signing.timestamp = signing_timestamp()
            self._encoder.signing.sign_outgoing = True
        self._stream_parser = None if transport.datagrams else self._new_parser()
        self._transport = transport
        self._pinned = not self.source_filter and transport.peer_address is not None
        if self.tlog_path is not None:
            try:
                self.tlog_path.parent.mkdir(parents=True, exist_ok=True)
                self._tlog = open(self.tlog_path, "wb")
            except OSError as exc:
                self.close()
                raise LinkError(f"cannot open tlog {self.tlog_path}: {exc}") from exc
        log.info("link %s open (sys %d comp %d)", self.url, self.system_id, self.component_id)
        return self

    def close(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        if self._transport is not None:
            try:
                self._transport.close()
            except OSError as exc:
                log.warning("closing %s: %s", self.url, exc)
            self._transport = None
            self._encoder = None
            self._pinned = False
            self._inbox.clear()

    def __enter__(self):
        return self.connect()

    def __exit__(self, *exc):
        self.close()

    def _require_open(self):
        if self._transport is None:
            raise LinkError(f"link {self.url!r} is not connected: call connect() first")

    # ------------------------------------------------------------------ traffic
    def send(self, msg) -> None:
        """Pack ``msg`` (a pymavlink message object) with this end's identity, send to the peer, record."""
        self._require_open()
        encoder = self._encoder
        # unsigned: packed by framing (pymavlink's bytes without its per-byte Python checksum); signed, or a
        # message with character fields: by pymavlink
        frame = framing.pack(msg, encoder.seq, self.system_id, self.component_id) if self.signing is None else None
        if frame is not None:
            encoder.seq = (encoder.seq + 1) % 256
        else:
            if self.signing is not None:  # the signing clock never runs behind the wall clock
                sig = encoder.signing
                sig.timestamp = max(sig.timestamp, signing_timestamp())
            encoder.send(msg)
            frame = self._writer.frame
        if self._transport.send(frame):
            self.stats.sent += 1
            self._record(frame)
        else:
            self.stats.unsent += 1

    def recv(self, timeout_s: float = 0.0):
        """The next message from the peer (pymavlink object), or None after ``timeout_s`` without one.

        Also sends the heartbeat and pending stream requests when due. Whatever is not
        from the peer, and corrupt or unparsable bytes, are counted in :attr:`stats` and skipped.
        """
        self._require_open()
        now = time.monotonic()
        deadline = now + max(0.0, timeout_s)
        while True:
            self.service(now)
            if self._inbox:
                return self._deliver(self._inbox.popleft())
            got = self._transport.recv(0.0)
            if got is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                got = self._transport.recv(min(remaining, max(0.0, self._next_service_s() - time.monotonic())))
                if got is None:
                    now = time.monotonic()
                    continue
            read_perf_s, read_ns = time.perf_counter(), time.time_ns()
            self._ingest(*got, read_perf_s - max(0, read_ns - got[2]) * 1e-9)
            if self._inbox:  # serviced just before the read
                return self._deliver(self._inbox.popleft())
            now = time.monotonic()
            if now >= deadline:
                return None  # a stream of refused datagrams must not hold the caller past its timeout

    def _new_parser(self):
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True  # bad bytes come back as BAD_DATA instead of raising
        return parser

    def _parse(self, parser, data: bytes) -> list:
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as exc:  # noqa: BLE001 - no byte string may stop the link; pymavlink raises more than MAVError
            log.debug("unparsable bytes on %s: %s", self.url, exc)
            self.stats.bad_frame += 1
            if parser is self._stream_parser:
                self._stream_parser = self._new_parser()
            return []
        good = []
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.stats.bad_frame += 1
            else:
                good.append(msg)
        if parser is not self._stream_parser and parser.buf_len() > 0:
            self.stats.bad_frame += 1  # a datagram ending inside a frame: truncated
        return good

    def _ingest(self, data: bytes, address, arrival_ns: int, arrival_perf_s: float) -> None:
        """Parse received bytes and queue what the peer sent (counting the rest)."""
        transport = self._transport
        if self._pinned and self.source_filter and address != transport.peer_address:
            self.stats.wrong_source += 1  # not even parsed: the peer is known and this is not it
            return
        if self._stream_parser is not None:
            msgs = self._parse(self._stream_parser, data)
        else:  # a datagram of well-formed MAVLink 2 frames by framing, anything else by a parser of its own
            msgs = framing.decode_datagram(data)
            if msgs is None:
                msgs = self._parse(self._new_parser(), data)
        for msg in msgs:
            if self.signing is not None and not self._signature_accepts(msg):
                continue
            from_peer_ids = msg.get_srcSystem() == self.peer_system and msg.get_srcComponent() == self.peer_component
            if not self._pinned and from_peer_ids and msg.get_type() == "HEARTBEAT" and self._trusted(msg):
                transport.pin(address)
                self._pinned = True
                self._last_heartbeat_sent_s = -1e9  # answer with ours at once
                log.info("link %s: peer %d/%d pinned at %s", self.url, self.peer_system, self.peer_component, address)
            if self.source_filter and not (self._pinned and from_peer_ids):
                self.stats.wrong_source += 1
                continue
            self._inbox.append((msg, arrival_ns, arrival_perf_s))

    def _signature_accepts(self, msg) -> bool:
        """Check ``msg``'s signature (sets ``msg._signed``); False, counted, when it is refused."""
        kind = self.signing.check(msg.get_msgbuf())
        msg._signed = kind is None
        if kind == "unsigned" and msg.get_type() in UNSIGNED_ALLOWED:
            self.stats.unsigned_accepted += 1
            return True
        if kind is not None:
            setattr(self.stats, kind, getattr(self.stats, kind) + 1)
            return False
        return True

    def _trusted(self, msg) -> bool:
        """May ``msg`` change the link's state (pin, peer state)? Without signing any; with it, a signed one."""
        return self.signing is None or msg._signed

    def _deliver(self, item):
        msg, self.last_arrival_ns, self.last_arrival_perf_s = item
        self._on_message(msg)
        return msg

    def service(self, now_s: float | None = None) -> None:
        """Send the heartbeat and retry unacknowledged stream requests when due."""
        now_s = time.monotonic() if now_s is None else now_s
        if self._heartbeat is not None and now_s - self._last_heartbeat_sent_s >= self.heartbeat_period_s:
            self._last_heartbeat_sent_s = now_s
            self.send(self._heartbeat())
            self.stats.heartbeats_sent += 1
        req = self._head_request()
        # requests wait for the peer's first heartbeat: before it, nobody may be listening
        if req is not None and self.peer.heartbeats > 0 and now_s - req.last_sent_s >= _REQUEST_RETRY_S:
            req.last_sent_s = now_s
            req.attempts += 1
            self.send(self._interval_command(req.message_id, req.interval_us, req.attempts - 1))
        self._params.service(now_s)
        if self._tlog is not None and now_s - self._last_flush_s >= _TLOG_FLUSH_S:
            self._last_flush_s = now_s
            self._tlog.flush()

    def _head_request(self):
        return next(iter(self._pending.values()), None)

    def _next_service_s(self) -> float:
        nxt = self._last_heartbeat_sent_s + self.heartbeat_period_s if self._heartbeat is not None else float("inf")
        req = self._head_request()
        if req is not None and self.peer.heartbeats > 0:
            nxt = min(nxt, req.last_sent_s + _REQUEST_RETRY_S)
        return min(nxt, time.monotonic() + 0.5)

    def _on_message(self, msg) -> None:
        self.stats.received += 1
        if self._tlog is not None:
            self._record(msg.get_msgbuf())
        mtype = msg.get_type()
        if mtype not in _LINK_STATE_TYPES:
            return  # telemetry, 600 a second: nothing of the link's own state in it
        from_peer = msg.get_srcSystem() == self.peer_system and msg.get_srcComponent() == self.peer_component
        if mtype == "HEARTBEAT" and from_peer and self._trusted(msg):
            self.peer.update(msg, time.monotonic())
        elif mtype == "PARAM_VALUE" and from_peer:
            self._params.on_param_value(msg)
        elif mtype == "COMMAND_ACK" and from_peer:
            req = self._head_request()
            if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and req is not None and msg.result != mavlink.MAV_RESULT_IN_PROGRESS:
                # The ACK does not say which message it answers, so only one request is in
                # flight at a time: this ACK is the head's; the next one goes out at once.
                del self._pending[req.message_id]
                self.stream_results[req.message_id] = msg.result
                if msg.result != mavlink.MAV_RESULT_ACCEPTED:
                    log.warning("%s refused MAV_CMD_SET_MESSAGE_INTERVAL for message %d: result %d",
                                self.url, req.message_id, msg.result)
                nxt = self._head_request()
                if nxt is not None:
                    nxt.last_sent_s = -1e9

    def _record(self, buf) -> None:
        if self._tlog is not None:
            usec = int(time.time() * 1e6) & ~3  # low two bits: link number 0 (MAVProxy convention)
            self._tlog.write(struct.pack(">Q", usec) + bytes(buf))

    # ------------------------------------------------------------------ commands
    def command_long(self, command: int, params=(0, 0, 0, 0, 0, 0, 0), confirmation: int = 0) -> None:
        """Send a COMMAND_LONG to the peer (target_system / target_component = peer)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.send(
            mavlink.MAVLink_command_long_message(self.peer_system, self.peer_component, command, confirmation, *p[:7])
        )

    def _interval_command(self, message_id: int, interval_us: int, confirmation: int):
        return mavlink.MAVLink_command_long_message(
            self.peer_system, self.peer_component, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, min(confirmation, 255),
            float(message_id), float(interval_us), 0, 0, 0, 0, 0,
        )

    def request_message_interval(self, message_id: int, rate_hz: float) -> None:
        """Ask the peer for ``message_id`` at ``rate_hz``; queued, one in flight at a time.

        The head of the queue is sent once the peer's first HEARTBEAT has arrived and
        re-sent once a second until the peer acknowledges it; the result is then in
        ``stream_results``. ``rate_hz`` <= 0 asks to stop the stream.
        """
        interval_us = -1 if rate_hz <= 0 else int(round(1e6 / rate_hz))
        self._pending[int(message_id)] = _PendingRequest(int(message_id), interval_us)

    def request_streams(self, rates_hz: Mapping[str, float]) -> None:
        """request_message_interval for each ``{"HIGHRES_IMU": 200.0, ...}`` entry."""
        for name, rate in rates_hz.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
            if msg_id is None:
                raise LinkError(f"unknown MAVLink message {name!r} in stream request")
            self.request_message_interval(msg_id, rate)

    @property
    def pending_requests(self) -> tuple[int, ...]:
        """Message ids whose interval request has not been acknowledged yet."""
        return tuple(self._pending)


def open_transport(url: str):
    """The transport of ``url`` opened (what :meth:`MavlinkLink.connect` uses; a wrapper for
    tests and the simulator's link faults can be put around it). Raises LinkError naming the URL."""
    ep = parse_url(url)
    try:
        if ep.kind in ("udpin", "udpout"):
            _, host, port = ep.device.split(":")
            return _UdpTransport(ep.kind, host, int(port))
        return _StreamTransport(ep, url)
    except (OSError, ValueError) as exc:
        raise LinkError(f"cannot open link {url!r}: {exc}") from exc


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port on ``host`` that nothing is bound to right now (for loopback SITL and tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]
