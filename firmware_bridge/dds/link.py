"""Links over PX4's uXRCE-DDS bridge that speak the contract's messages, like :class:`~firmware_bridge.link.MavlinkLink`.

From v1.14 on, PX4 takes direct motor commands from a companion only as DDS samples (the
MicroXRCEAgent puts the autopilot's uXRCE client on a DDS domain): ActuatorMotors, with
OffboardControlMode (``direct_actuator``) as the proof of life, from the same cycle. These
links are plain DDS participants (Cyclone DDS; no ROS 2) that translate between those topics
and the contract's messages (:mod:`firmware_bridge.contract`), so that everything above them
(decoding into typed samples, validation, the companion's loop, the mock autopilot's core)
is the same whichever transport runs:

=====================================  ==========================================
PX4 topic (PX4's units and frames)     contract message (the same units and frames)
=====================================  ==========================================
fmu/out/sensor_combined                HIGHRES_IMU (time_usec = timestamp)
fmu/out/vehicle_attitude               ATTITUDE_QUATERNION (time_boot_ms = timestamp_sample / 1000;
                                       rates: the latest sensor_combined gyro)
fmu/out/vehicle_local_position         LOCAL_POSITION_NED (time_boot_ms = timestamp_sample / 1000)
fmu/out/vehicle_status                 HEARTBEAT (armed; nav_state offboard -> PX4 main mode offboard)
fmu/in/offboard_control_mode +         SET_ACTUATOR_CONTROL_TARGET (controls[0..3]; time_usec is
fmu/in/actuator_motors                 timestamp_sample, the sensor_combined it answers)
fmu/in/vehicle_command                 COMMAND_LONG (arm, set mode)
=====================================  ==========================================

PX4's DDS bridge has no inbound topic for log messages and no parameter service (v1.14 to v1.18), so
:class:`DdsLink` sends alerts (STATUSTEXT) and reads parameters (PARAM_REQUEST_READ) through a second,
MAVLink endpoint, ``gcs_url`` (the companion's ``--gcs``: PX4's MAVLink instance, or a ground station
that forwards to it); without it :attr:`DdsLink.capabilities` says that alerts and parameters have
nowhere to go. PX4 v1.14's bridge takes no direct motor commands at all (no
OffboardControlMode.direct_actuator, no fmu/in/actuator_motors subscription): a ``release=1.14`` URL is
refused when the link is made.

The release is checked against the vehicle (:class:`DdsLink`): a wrong ``release=`` would only
mean silence on the topics whose names differ. Until the release is confirmed the companion's end
watches DDS discovery (Cyclone DDS's built-in DCPSPublication and DCPSSubscription topics, polled
at most every RELEASE_POLL_S) for the participants that publish PX4's fmu/out topics under its
namespace, and judges their topic names (:func:`~firmware_bridge.dds.releases.judge_vehicle`):
names that only the configured release gives confirm it, and the watch stops; names it would not
give (e.g. ``fmu/out/vehicle_status_v1`` with release=1.15), or a bridge that subscribes
fmu/in/offboard_control_mode but not fmu/in/actuator_motors (v1.14's), make :meth:`DdsLink.recv`
raise :class:`DdsReleaseError`, naming what was configured, what the vehicle publishes and the URL
to use instead.

No frame conversion happens here: both sides are FRD/NED, and :mod:`firmware_bridge.frames`
turns them into the paper's frames. :class:`DdsLink` is the companion's end,
:class:`DdsAutopilotLink` the mock autopilot's. QoS as PX4's: its writers BEST_EFFORT,
TRANSIENT_LOCAL, KEEP_LAST; its readers BEST_EFFORT, VOLATILE. ``.tlog`` recording writes the
translated messages as MAVLink frames, so replay reads a DDS flight like a MAVLink one.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path

import cyclonedds as dds
import cyclonedds.builtin
import cyclonedds.core
import cyclonedds.domain
import cyclonedds.pub
import cyclonedds.sub
import cyclonedds.topic
import cyclonedds.util  # noqa: F401 - dds.util.duration
from pymavlink.dialects.v20 import common as mavlink

from .. import contract
from ..link import LinkError, LinkStats, MavlinkLink, PeerState, companion_heartbeat
from ..link_protocol import LinkCapabilities, ParameterReadout, Severity, named_value_messages, statustext_message
from ..motors import actuator_message
from .releases import DdsEndpoint, judge_vehicle, parse_dds_url, parse_topic, release_mismatch_message, topic_name
from .types import (
    ARMING_STATE_ARMED,
    ARMING_STATE_DISARMED,
    MOTOR_CONTROLS,
    NAVIGATION_STATE_AUTO_LOITER,
    NAVIGATION_STATE_OFFBOARD,
    NAVIGATION_STATE_POSCTL,
)

__all__ = ["DdsLink", "DdsAutopilotLink", "DdsReleaseError", "PROOF_OF_LIFE_S", "HIGHRES_IMU_ACCEL_GYRO_BITS",
           "RELEASE_POLL_S", "DISCOVERY_SETTLE_S"]

log = logging.getLogger(__name__)

PROOF_OF_LIFE_S = 0.5  # OffboardControlMode at >= 2 Hz: an older one no longer counts
HIGHRES_IMU_ACCEL_GYRO_BITS = 0b111111
_READER_DEPTH = 16  # samples kept per topic between two takes (a lockstep cycle has one of each)
RELEASE_POLL_S = 0.2  # discovery is looked at no more often than this until the release is confirmed
DISCOVERY_SETTLE_S = 1.0  # a participant's PX4 endpoints unchanged this long: it is judged on what it has
_DISCOVERY_TAKE = 64
_MAIN_MODES = {  # nav_state -> (PX4 main mode, sub mode) in HEARTBEAT.custom_mode
    NAVIGATION_STATE_OFFBOARD: (contract.PX4_MAIN_MODE_OFFBOARD, 0),
    NAVIGATION_STATE_AUTO_LOITER: (contract.PX4_MAIN_MODE_AUTO, contract.PX4_AUTO_SUB_MODE_LOITER),
    NAVIGATION_STATE_POSCTL: (contract.PX4_MAIN_MODE_POSCTL, 0),
}


class DdsReleaseError(LinkError, ValueError):
    """The vehicle's DDS topics are not those of the URL's ``release=``: the user's input, as a malformed
    URL is (so the command line reports it in one line); the message names the URL to use instead."""


class _ReleaseWatch:
    """What DDS discovery says about the other participants: the PX4 fmu topics (of the namespace,
    the ones the companion uses) each publishes and subscribes, and when that last changed."""

    def __init__(self, participant, namespace: str):
        builtin = dds.builtin
        self.namespace = namespace
        self.own = participant.guid
        self.readers = (
            ("published", builtin.BuiltinDataReader(participant, builtin.BuiltinTopicDcpsPublication)),
            ("subscribed", builtin.BuiltinDataReader(participant, builtin.BuiltinTopicDcpsSubscription)),
        )
        self.endpoints: dict = {}  # endpoint key -> (participant key, "published" | "subscribed", topic name)
        self.changed_s: dict = {}  # participant key -> time.monotonic() of its last endpoint seen or gone

    def poll(self, now_s: float) -> None:
        """Take in the endpoints discovered (and lost) since the last poll."""
        for kind, reader in self.readers:
            while True:
                samples = reader.take(N=_DISCOVERY_TAKE)
                for s in samples:
                    if not s.sample_info.valid_data:  # the endpoint is gone
                        gone = self.endpoints.pop(s.key, None)
                        if gone is not None:
                            self.changed_s[gone[0]] = now_s
                    elif s.participant_key != self.own and parse_topic(s.topic_name, self.namespace) is not None:
                        if self.endpoints.get(s.key) != (s.participant_key, kind, s.topic_name):
                            self.endpoints[s.key] = (s.participant_key, kind, s.topic_name)
                            self.changed_s[s.participant_key] = now_s
                if len(samples) < _DISCOVERY_TAKE:
                    break

    def participants(self) -> dict:
        """participant key -> (topics published, topics subscribed, time of the last change)."""
        seen = {}
        for participant, kind, name in self.endpoints.values():
            published, subscribed, _ = seen.setdefault(participant, (set(), set(), self.changed_s[participant]))
            (published if kind == "published" else subscribed).add(name)
        return seen


class _Participant:
    """One DDS participant with PX4's QoS: readers of ``inputs``, writers of ``outputs`` (uORB topic names)."""

    def __init__(self, endpoint: DdsEndpoint, inputs, outputs, px4_side: bool):
        Policy, Qos = dds.core.Policy, dds.core.Qos
        self.participant = dds.domain.DomainParticipant(endpoint.domain)
        release, ns = endpoint.release, endpoint.namespace
        reader_qos = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(_READER_DEPTH))
        durability = Policy.Durability.TransientLocal if px4_side else Policy.Durability.Volatile
        writer_qos = Qos(Policy.Reliability.BestEffort, durability, Policy.History.KeepLast(1))
        self.types = {t: release.idl_type(t) for t in (*inputs, *outputs)}
        topics = {t: dds.topic.Topic(self.participant, topic_name(release, t, ns), self.types[t]) for t in self.types}
        self.readers = {t: dds.sub.DataReader(self.participant, topics[t], qos=reader_qos) for t in inputs}
        self.writers = {t: dds.pub.DataWriter(self.participant, topics[t], qos=writer_qos) for t in outputs}
        self.waitset = dds.core.WaitSet(self.participant)
        for reader in self.readers.values():
            self.waitset.attach(dds.core.ReadCondition(reader, dds.core.SampleState.NotRead | dds.core.ViewState.Any | dds.core.InstanceState.Any))
        self._duration = dds.util.duration

    def wait(self, timeout_s: float) -> None:
        self.waitset.wait(self._duration(seconds=max(0.0, timeout_s)))

    def take(self, topic: str) -> list:
        return [s for s in self.readers[topic].take(N=_READER_DEPTH) if isinstance(s, self.types[topic])]

    def write(self, topic: str, sample) -> None:
        self.writers[topic].write(sample)

    def close(self) -> None:
        # Cyclone DDS deletes an entity with its last reference
        self.readers.clear()
        self.writers.clear()
        self.waitset = None
        self.participant = None


class _DdsLinkBase:
    """What both ends share: URL, life cycle, receive queue, statistics, .tlog of the translated messages."""

    inputs: tuple = ()
    outputs: tuple = ()
    px4_side = False

    def __init__(self, url: str, *, system_id: int, component_id: int, tlog_path: str | Path | None = None):
        try:
            self.endpoint = parse_dds_url(url)
            self.endpoint.release.require_direct_motors(url)
        except ValueError as exc:
            raise LinkError(str(exc)) from None
        self.url = url
        self.system_id, self.component_id = int(system_id), int(component_id)
        self.tlog_path = Path(tlog_path) if tlog_path is not None else None
        self.peer = PeerState()
        self.stats = LinkStats()
        self.last_arrival_perf_s = 0.0  # time.perf_counter() when the last delivered message was taken (DDS gives no kernel stamp)
        self.last_arrival_ns = 0  # the same moment on the time.time_ns() clock
        self._dds: _Participant | None = None
        self._inbox: deque = deque()
        self._tlog = None
        self._encoders = {}

    @property
    def is_open(self) -> bool:
        return self._dds is not None

    def connect(self):
        """Create the participant, its readers and writers (and open the tlog); LinkError naming the URL on failure."""
        if self._dds is not None:
            return self
        try:
            self._dds = _Participant(self.endpoint, self.inputs, self.outputs, self.px4_side)
        except Exception as exc:  # noqa: BLE001 - Cyclone DDS raises its own DDSException and others
            raise LinkError(f"cannot open DDS link {self.url!r}: {exc}") from exc
        if self.tlog_path is not None:
            try:
                self.tlog_path.parent.mkdir(parents=True, exist_ok=True)
                self._tlog = open(self.tlog_path, "wb")
            except OSError as exc:
                self.close()
                raise LinkError(f"cannot open tlog {self.tlog_path}: {exc}") from exc
        log.info("DDS link %s open: domain %d, namespace %r, PX4 %s", self.url, self.endpoint.domain,
                 self.endpoint.namespace, self.endpoint.release.name)
        return self

    def close(self) -> None:
        if self._dds is not None:
            self._before_close()
            self._dds.close()
            self._dds = None
            self._inbox.clear()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def _before_close(self) -> None:
        """Hook: the last samples to write while the participant still exists."""

    def __enter__(self):
        return self.connect()

    def __exit__(self, *exc):
        self.close()

    def _require_open(self):
        if self._dds is None:
            raise LinkError(f"link {self.url!r} is not connected: call connect() first")

    def recv(self, timeout_s: float = 0.0):
        """The next translated message (pymavlink object), or None after ``timeout_s`` without one."""
        self._require_open()
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            self._service(time.monotonic())
            if self._inbox:
                return self._deliver(self._inbox.popleft())
            remaining = deadline - time.monotonic()
            if remaining > 0:
                self._dds.wait(min(remaining, self._service_interval_s()))
            for topic in self.inputs:  # in the contract's order: a lockstep cycle's IMU comes last
                for sample in self._dds.take(topic):
                    self._ingest(topic, sample)
            if not self._inbox and time.monotonic() >= deadline:
                return None

    def _deliver(self, msg):
        self.last_arrival_perf_s = time.perf_counter()
        self.last_arrival_ns = time.time_ns()
        self.stats.received += 1
        self._record(msg, received=True)
        return msg

    def _service(self, now_s: float) -> None:
        """Hook: periodic work (heartbeats)."""

    def _service_interval_s(self) -> float:
        return 0.5

    def _record(self, msg, received: bool) -> None:
        if self._tlog is None:
            return
        # frames carry the sender's ids, as on a MAVLink link
        ids = self._peer_ids() if received else (self.system_id, self.component_id)
        encoder = self._encoders.get(ids)
        if encoder is None:
            encoder = self._encoders[ids] = mavlink.MAVLink(None, srcSystem=ids[0], srcComponent=ids[1])
        buf = msg.pack(encoder)
        usec = int(time.time() * 1e6) & ~3
        self._tlog.write(struct.pack(">Q", usec) + bytes(buf))

    def _peer_ids(self) -> tuple[int, int]:
        raise NotImplementedError


class DdsLink(_DdsLinkBase):
    """The companion's end: PX4's telemetry in, motor commands and vehicle commands out; alerts and
    parameter reads through the MAVLink endpoint ``gcs_url`` when given (module docstring).

    :meth:`send_motors` writes, in this order and from the same call, OffboardControlMode
    (direct_actuator; timestamp 0, stamped by PX4 on receipt) and ActuatorMotors (controls[0..3],
    NaN for the 8 unused outputs; timestamp_sample = the sample answered). :meth:`send` takes the
    contract's SET_ACTUATOR_CONTROL_TARGET and COMMAND_LONG (VehicleCommand); anything else raises
    LinkError naming it. :meth:`close` writes ActuatorMotors all NaN (motors stopped) first, as PX4
    asks of an offboard actuator client that stops.

    Release check (module docstring): :attr:`release_confirmed` turns True once a vehicle's topic
    names are the configured release's and no other's (:attr:`vehicle_releases`: the releases its
    names fit); a contradiction sets :attr:`release_error` and every later :meth:`recv` raises
    DdsReleaseError with it. ``release_check=False``: no watch (a mismatch is then only silence).
    """

    inputs = ("vehicle_local_position", "vehicle_attitude", "sensor_combined", "vehicle_status")
    outputs = ("offboard_control_mode", "actuator_motors", "vehicle_command")

    def __init__(
        self,
        url: str,
        *,
        system_id: int = contract.COMPANION_SYSTEM_ID,
        component_id: int = contract.COMPANION_COMPONENT_ID,
        peer_system: int = contract.AUTOPILOT_SYSTEM_ID,
        peer_component: int = contract.AUTOPILOT_COMPONENT_ID,
        tlog_path: str | Path | None = None,
        gcs_url: str | None = None,
        release_check: bool = True,
    ):
        super().__init__(url, system_id=system_id, component_id=component_id, tlog_path=tlog_path)
        self.peer_system, self.peer_component = int(peer_system), int(peer_component)
        self.release_check = bool(release_check)
        self.release_confirmed = False
        self.vehicle_releases: tuple[str, ...] = ()  # the releases the vehicle's topic names fit, as last judged
        self.release_error: str | None = None
        self._release_watch: _ReleaseWatch | None = None
        self._next_release_poll_s = 0.0
        self._gyro_frd = (0.0, 0.0, 0.0)
        self._streaming = False
        self._unreadable: tuple[str, ...] = ()  # parameters asked for without a MAVLink endpoint
        # the MAVLink endpoint of alerts and parameters: the autopilot's ids, the companion's heartbeat
        self.gcs = None if gcs_url is None else MavlinkLink(
            gcs_url, system_id=system_id, component_id=component_id, peer_system=peer_system,
            peer_component=peer_component, heartbeat=companion_heartbeat)

    # ------------------------------------------------------------------ the link face (firmware_bridge.link_protocol)
    @property
    def capabilities(self) -> LinkCapabilities:
        if self.gcs is not None:
            return LinkCapabilities(alerts=True, parameters=True, route=f"MAVLink {self.gcs.url} (--gcs)")
        return LinkCapabilities(
            alerts=False, parameters=False, route="none",
            missing="PX4's DDS bridge has no topic for alerts (log messages) and no parameter service, and no "
                    "MAVLink endpoint was given (--gcs URL, e.g. udpout:127.0.0.1:14550)")

    def send_motors(self, controls, time_usec: int) -> None:
        """OffboardControlMode (direct_actuator) + ActuatorMotors (class docstring)."""
        self.send(actuator_message(controls, time_usec))

    def send_alert(self, severity: Severity, text: str) -> None:
        """A STATUSTEXT through the ``gcs_url`` endpoint (and into this link's .tlog); without one
        counted in ``stats.unsent``."""
        self._require_open()
        msg = statustext_message(severity, text)
        if self.gcs is None:
            self.stats.unsent += 1
            return
        self.gcs.send(msg)
        self._record(msg, received=False)

    def send_named_values(self, time_boot_ms: int, floats, ints) -> None:
        """NAMED_VALUE_FLOAT / NAMED_VALUE_INT through the ``gcs_url`` endpoint (and into this link's .tlog);
        without one counted in ``stats.unsent``."""
        self._require_open()
        for msg in named_value_messages(time_boot_ms, floats, ints):
            if self.gcs is None:
                self.stats.unsent += 1
                continue
            self.gcs.send(msg)
            self._record(msg, received=False)

    def read_parameters(self, names) -> None:
        self._require_open()
        if self.gcs is not None:
            self.gcs.read_parameters(names)
        else:
            self._unreadable = tuple(names)

    def parameters(self) -> ParameterReadout:
        if self.gcs is not None:
            return self.gcs.parameters()
        return ParameterReadout({}, self._unreadable, bool(self._unreadable), self.capabilities.missing)

    def trusted(self, msg) -> bool:
        """Every vehicle_status the bridge delivers (DDS has no signing)."""
        return True

    def rejection_counts(self) -> dict[str, int]:
        counts = {"wrong_source": self.stats.wrong_source, "bad_frame": self.stats.bad_frame}
        if self.gcs is not None:
            counts["wrong_source"] += self.gcs.stats.wrong_source
            counts["bad_frame"] += self.gcs.stats.bad_frame
        return counts

    # ------------------------------------------------------------------ life cycle
    def connect(self):
        if self._dds is not None:
            return self
        super().connect()
        if self.release_check and not self.release_confirmed and self.release_error is None:
            try:
                self._release_watch = _ReleaseWatch(self._dds.participant, self.endpoint.namespace)
            except Exception as exc:  # noqa: BLE001 - Cyclone DDS raises its own DDSException and others
                super().close()
                raise LinkError(f"cannot watch DDS discovery on {self.url!r}: {exc}") from exc
            self._next_release_poll_s = 0.0
        if self.gcs is not None:
            try:
                self.gcs.connect()
            except LinkError:
                super().close()
                raise
            log.info("DDS link %s: alerts and parameters through %s", self.url, self.gcs.url)
        return self

    def close(self) -> None:
        self._release_watch = None
        super().close()
        if self.gcs is not None:
            self.gcs.close()

    def _service(self, now_s: float) -> None:
        """Check the release until it is confirmed (raises DdsReleaseError on a mismatch); take in what the
        MAVLink endpoint received (PARAM_VALUE answers; its heartbeat goes out)."""
        if self._release_watch is not None and now_s >= self._next_release_poll_s:
            self._check_release(now_s)
        if self.release_error is not None:
            raise DdsReleaseError(self.release_error)
        if self.gcs is not None and self.gcs.is_open:
            while self.gcs.recv(0.0) is not None:
                pass

    def _service_interval_s(self) -> float:
        if self._release_watch is None:
            return 0.5
        return max(0.0, min(0.5, self._next_release_poll_s - time.monotonic()))

    def _check_release(self, now_s: float) -> None:
        """Judge every participant discovered so far; a confirmation or a mismatch ends the watch."""
        self._next_release_poll_s = now_s + RELEASE_POLL_S
        watch, release, namespace = self._release_watch, self.endpoint.release, self.endpoint.namespace
        try:
            watch.poll(now_s)
        except Exception as exc:  # noqa: BLE001 - discovery failing must not stop the link: it is a check, not the data
            log.warning("DDS link %s: reading DDS discovery failed (%s): the release is left unchecked", self.url, exc)
            self._release_watch = None
            return
        mismatch = None
        for published, subscribed, changed_s in watch.participants().values():
            verdict = judge_vehicle(release, published, subscribed, namespace, settled=now_s - changed_s >= DISCOVERY_SETTLE_S)
            if verdict.state == "confirmed":
                self.release_confirmed, self.vehicle_releases, self._release_watch = True, verdict.releases, None
                log.info("DDS link %s: the vehicle publishes PX4 v%s's topic names (release confirmed)", self.url, release.name)
                return
            if verdict.state == "mismatch" and mismatch is None:
                mismatch = (verdict, published, subscribed)
        if mismatch is not None:
            verdict, published, subscribed = mismatch
            self.vehicle_releases, self._release_watch = verdict.releases, None
            self.release_error = release_mismatch_message(self.url, release, published, subscribed, namespace, verdict.releases)

    def _peer_ids(self):
        return self.peer_system, self.peer_component

    def request_streams(self, rates_hz: Mapping[str, float]) -> None:
        """Nothing to request: the rates of PX4's DDS topics are set in its dds_topics.yaml."""
        log.info("DDS: telemetry rates are PX4's (dds_topics.yaml), not requested: %s",
                 ", ".join(f"{k} {v:g} Hz" for k, v in rates_hz.items()))

    def _ingest(self, topic: str, s) -> None:
        if topic == "sensor_combined":
            self._gyro_frd = tuple(s.gyro_rad)
            self._inbox.append(mavlink.MAVLink_highres_imu_message(
                int(s.timestamp), *s.accelerometer_m_s2, *s.gyro_rad, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                HIGHRES_IMU_ACCEL_GYRO_BITS, 0))
        elif topic == "vehicle_attitude":
            self._inbox.append(mavlink.MAVLink_attitude_quaternion_message(
                _boot_ms(s.timestamp_sample), *s.q, *self._gyro_frd, [0.0, 0.0, 0.0, 0.0]))
        elif topic == "vehicle_local_position":
            if not (s.xy_valid and s.z_valid and s.v_xy_valid and s.v_z_valid):
                self.stats.bad_frame += 1  # an estimate PX4 itself marks invalid is not a measurement
                return
            self._inbox.append(mavlink.MAVLink_local_position_ned_message(
                _boot_ms(s.timestamp_sample), s.x, s.y, s.z, s.vx, s.vy, s.vz))
        elif topic == "vehicle_status":
            msg = _status_heartbeat(s)
            self.peer.update(msg, time.monotonic())
            self._inbox.append(msg)

    def send(self, msg) -> None:
        """Write the DDS samples of a contract message (see the class docstring)."""
        self._require_open()
        mtype = msg.get_type()
        layout = self.endpoint.release.module("offboard_control_mode")
        if mtype == contract.COMMAND_MESSAGE:
            motors = self._dds.types["actuator_motors"](
                timestamp=0, timestamp_sample=int(msg.time_usec), reversible_flags=0,
                control=[float(v) for v in msg.controls[:4]] + [math.nan] * (MOTOR_CONTROLS - 4))
            self._dds.write("offboard_control_mode", layout.offboard_direct_actuator())
            self._dds.write("actuator_motors", motors)
            self._streaming = True
        elif mtype == "COMMAND_LONG":
            self._dds.write("vehicle_command", self._dds.types["vehicle_command"](
                timestamp=0, param1=msg.param1, param2=msg.param2, param3=msg.param3, param4=msg.param4,
                param5=msg.param5, param6=msg.param6, param7=msg.param7, command=msg.command,
                target_system=msg.target_system, target_component=msg.target_component,
                source_system=self.system_id, source_component=self.component_id,
                confirmation=msg.confirmation, from_external=True))
        else:
            raise LinkError(f"DDS link {self.url!r}: no PX4 topic carries {mtype} to the autopilot "
                            "(alerts: send_alert, parameters: read_parameters)")
        self.stats.sent += 1
        self._record(msg, received=False)

    def command_long(self, command: int, params=(0, 0, 0, 0, 0, 0, 0), confirmation: int = 0) -> None:
        """Send a VehicleCommand to the autopilot (arm: MAV_CMD_COMPONENT_ARM_DISARM, offboard: MAV_CMD_DO_SET_MODE)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(self.peer_system, self.peer_component, command, confirmation, *p[:7]))

    def _before_close(self) -> None:
        if self._streaming:
            self._dds.write("actuator_motors", self._dds.types["actuator_motors"](timestamp=0, timestamp_sample=0))
            self._streaming = False


class DdsAutopilotLink(_DdsLinkBase):
    """The autopilot's end (the mock autopilot): telemetry out, commands in, PX4's proof-of-life rule.

    ``send`` takes the contract's telemetry and HEARTBEAT and writes sensor_combined,
    vehicle_attitude, vehicle_local_position and vehicle_status; other messages (COMMAND_ACK,
    PARAM_VALUE, ...) have no DDS topic here and are counted in ``stats.unsent``. ``recv``
    delivers an ActuatorMotors as SET_ACTUATOR_CONTROL_TARGET only while the last
    OffboardControlMode announcing direct_actuator is at most PROOF_OF_LIFE_S old (PX4 watches
    that topic's rate, >= 2 Hz, not ActuatorMotors'); otherwise it is counted in
    ``stats.wrong_source`` and dropped. A NaN in the first four controls (motors stopped) is
    delivered as it is, for the receiver to refuse. ``heartbeat`` (a callable returning
    HEARTBEAT) is written as vehicle_status every ``heartbeat_period_s``.
    """

    inputs = ("offboard_control_mode", "vehicle_command", "actuator_motors")
    outputs = ("vehicle_local_position", "vehicle_attitude", "sensor_combined", "vehicle_status")
    px4_side = True

    def __init__(
        self,
        url: str,
        *,
        system_id: int = contract.AUTOPILOT_SYSTEM_ID,
        component_id: int = contract.AUTOPILOT_COMPONENT_ID,
        peer_system: int = contract.COMPANION_SYSTEM_ID,
        peer_component: int = contract.COMPANION_COMPONENT_ID,
        heartbeat: Callable[[], object] | None = None,
        heartbeat_period_s: float = 1.0,
        tlog_path: str | Path | None = None,
    ):
        super().__init__(url, system_id=system_id, component_id=component_id, tlog_path=tlog_path)
        self.peer_system, self.peer_component = int(peer_system), int(peer_component)
        self._heartbeat = heartbeat
        self.heartbeat_period_s = float(heartbeat_period_s)
        self._last_heartbeat_s = -1e9
        self._proof_of_life_s: float | None = None  # time.monotonic() of the last direct_actuator OffboardControlMode
        self.boot_ns = time.monotonic_ns()

    def _peer_ids(self):
        return self.peer_system, self.peer_component

    def _service(self, now_s: float) -> None:
        if self._heartbeat is not None and now_s - self._last_heartbeat_s >= self.heartbeat_period_s:
            self.send(self._heartbeat())

    def _service_interval_s(self) -> float:
        return max(0.0, min(0.5, self._last_heartbeat_s + self.heartbeat_period_s - time.monotonic()))

    def proof_of_life(self, now_s: float | None = None) -> bool:
        """An OffboardControlMode (direct_actuator) arrived within the last PROOF_OF_LIFE_S."""
        now_s = time.monotonic() if now_s is None else now_s
        return self._proof_of_life_s is not None and now_s - self._proof_of_life_s <= PROOF_OF_LIFE_S

    def _ingest(self, topic: str, s) -> None:
        if topic == "offboard_control_mode":
            if self.endpoint.release.module(topic).direct_actuator_mode(s):
                self._proof_of_life_s = time.monotonic()
        elif topic == "actuator_motors":
            if not self.proof_of_life():
                self.stats.wrong_source += 1
                return
            self._inbox.append(mavlink.MAVLink_set_actuator_control_target_message(
                int(s.timestamp_sample), 0, self.system_id, self.component_id, [float(v) for v in s.control[:4]] + [0.0] * 4))
        elif topic == "vehicle_command":
            self._inbox.append(mavlink.MAVLink_command_long_message(
                s.target_system, s.target_component, s.command, s.confirmation,
                s.param1, s.param2, s.param3, s.param4, s.param5, s.param6, s.param7))

    def send(self, msg) -> None:
        """Write the DDS sample of a contract message (see the class docstring)."""
        self._require_open()
        mtype = msg.get_type()
        types = self._dds.types
        now_us = (time.monotonic_ns() - self.boot_ns) // 1000
        if mtype == "HIGHRES_IMU":
            sample = types["sensor_combined"](
                timestamp=int(msg.time_usec), gyro_rad=[msg.xgyro, msg.ygyro, msg.zgyro],
                accelerometer_m_s2=[msg.xacc, msg.yacc, msg.zacc])
            topic = "sensor_combined"
        elif mtype == "ATTITUDE_QUATERNION":
            t_us = int(msg.time_boot_ms) * 1000
            sample = types["vehicle_attitude"](timestamp=t_us, timestamp_sample=t_us, q=[msg.q1, msg.q2, msg.q3, msg.q4])
            topic = "vehicle_attitude"
        elif mtype == "LOCAL_POSITION_NED":
            t_us = int(msg.time_boot_ms) * 1000
            sample = types["vehicle_local_position"](
                timestamp=t_us, timestamp_sample=t_us, xy_valid=True, z_valid=True, v_xy_valid=True, v_z_valid=True,
                x=msg.x, y=msg.y, z=msg.z, vx=msg.vx, vy=msg.vy, vz=msg.vz)
            topic = "vehicle_local_position"
        elif mtype == "HEARTBEAT":
            sample = _heartbeat_status(msg, now_us)
            topic = "vehicle_status"
            self._last_heartbeat_s = time.monotonic()
        else:
            self.stats.unsent += 1
            return
        self._dds.write(topic, sample)
        self.stats.sent += 1
        self._record(msg, received=False)


def _boot_ms(t_us: int) -> int:
    return int(round(int(t_us) / 1000.0)) & 0xFFFFFFFF


def _status_heartbeat(s):
    """vehicle_status -> the HEARTBEAT a PX4 would send for it."""
    armed = s.arming_state == ARMING_STATE_ARMED
    main, sub = _MAIN_MODES.get(s.nav_state, (0, 0))
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, contract.px4_custom_mode(main, sub),
        mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY, 3)


def _heartbeat_status(msg, now_us: int):
    """HEARTBEAT -> vehicle_status (arming state, nav_state of the PX4 main mode)."""
    from .types import VehicleStatus_

    armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    main, sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
    nav = next((n for n, mode in _MAIN_MODES.items() if mode == (main, sub)), NAVIGATION_STATE_POSCTL)
    return VehicleStatus_(timestamp=now_us, arming_state=ARMING_STATE_ARMED if armed else ARMING_STATE_DISARMED,
                          nav_state_timestamp=now_us, nav_state_user_intention=nav, nav_state=nav)
