"""The companion process: the MAVLink link on one side, a controller on the other.

One control cycle per HIGHRES_IMU received, using the most recent ATTITUDE_QUATERNION
and LOCAL_POSITION_NED, answered by one SET_ACTUATOR_CONTROL_TARGET whose ``time_usec``
echoes the IMU sample's (so the autopilot and a replay can match them). Commands are
streamed from the first complete set of telemetry on, because PX4 accepts offboard
mode only once a setpoint stream is running.

Engagement: the controller is engaged when the autopilot's HEARTBEAT says armed and
offboard (or at once with ``engage_immediately``, for bench tests), with the hover
reference = the position at engagement; it is disengaged when the autopilot leaves
armed + offboard, and re-engaged with a fresh reference when it returns. Until it is
engaged the companion streams the level-hover thrust m g / 4 on every motor: it is what
the autopilot applies in the short time (at most one heartbeat period) between
switching to offboard and the companion seeing it, and the least harmful thing to apply
in a hover.

Bad input never reaches the controller: the link hears only the autopilot (its ids, at the
address its first HEARTBEAT came from; :class:`firmware_bridge.link.MavlinkLink`), the
decoders refuse what is not a measurement and :class:`firmware_bridge.validation.TelemetryValidator`
what is not one of this vehicle or out of time order. A refused sample leaves the state the
controller sees as it was; a refused HIGHRES_IMU is answered with the previous command. Every
refusal is counted by kind (:data:`firmware_bridge.telemetry.REJECTION_KINDS`) in the status
line and the summary.

The companion never assumes a sample rate: PX4 streams HIGHRES_IMU at 50 Hz unless asked
for more, and a 921600-baud serial link carries at most about 160-180 Hz of the three
streams; the controller gets time-stamped samples and the status line reports the
measured IMU interval. Before engaging it measures the HIGHRES_IMU rate from the sample
time stamps of the last second; below ``min_imu_rate_hz`` it refuses to engage, keeps
streaming the hover thrust, and says (at most once per second) why and how to raise the
rate. Once engaged it keeps flying whatever the rate does.

Plug a controller in through :class:`Controller` (``engage``, ``update``, ``status``).
``status()`` keys shown when present: ``solver_time_us``, ``residual_norm`` (the NMPC
optimality residual ||F||), ``effectiveness`` (m_hat, 4), ``equilibrium`` (the class of
the equilibrium flown); any other keys are printed as ``key=value``.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import logging
import math
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol, TextIO, runtime_checkable

import numpy as np

from firmware_bridge import contract, telemetry
from firmware_bridge.contract import DEFAULT_COMPANION_URL
from firmware_bridge.motors import MotorCommandError, ThrustModel, actuator_message
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample
from firmware_bridge.scheduling import set_realtime_priority
from firmware_bridge.transport import open_link
from firmware_bridge.validation import TelemetryLimits, TelemetryValidator

from .config import Vehicle, load_controller, load_vehicle
from .rotations import normalized, quaternion_multiply, rotation_matrix

__all__ = [
    "Controller",
    "ControllerFactory",
    "AppSettings",
    "AppSummary",
    "CompanionApp",
    "load_factory",
    "fault_tolerant_controller",
    "add_run_arguments",
    "tlog_path",
    "telemetry_limits",
    "run_from_args",
]

log = logging.getLogger(__name__)

DEFAULT_CONTROLLER_FACTORY = "companion.app:fault_tolerant_controller"
DEFAULT_LOG_DIR = Path("logs")
DEFAULT_MIN_IMU_RATE_HZ = 50.0  # PX4's default HIGHRES_IMU rate on an Onboard link
IMU_RATE_WINDOW_S = 1.0  # the HIGHRES_IMU rate is measured over the sample time stamps of this last span


@runtime_checkable
class Controller(Protocol):
    """What the companion needs from a controller (paper frames, SI units)."""

    def engage(self, position_m: np.ndarray) -> None:
        """Start controlling; hover at ``position_m`` (inertial, z up, m)."""

    def update(self, imu: ImuSample, attitude: AttitudeSample, position: PositionSample) -> np.ndarray:
        """One control cycle; returns the four motor thrusts (N, PX4 motor order)."""

    def status(self) -> dict:
        """Figures for the status line (see the module docstring for the known keys)."""


ControllerFactory = Callable[[Vehicle], Controller]


@dataclass(frozen=True)
class AppSettings:
    """How the companion runs."""

    vehicle: Vehicle
    connect_url: str = DEFAULT_COMPANION_URL
    tlog_path: Path | None = None
    engage_immediately: bool = False
    stream_rates_hz: Mapping[str, float] = field(default_factory=lambda: dict(contract.STREAM_RATES_HZ))
    # the controller's sampling period (controller.yaml): a cycle slower than it is late
    control_period_s: float = field(default_factory=lambda: load_controller().sampling_period_s)
    status_period_s: float = 1.0  # <= 0: no status lines
    max_duration_s: float | None = None  # stop after this wall time (tests, benchmarks)
    exit_when_peer_lost: bool = False  # stop once a heard autopilot falls silent (tests)
    realtime_priority: int | None = None  # SCHED_FIFO priority (1..99) for the loop; None: normal scheduling
    min_imu_rate_hz: float = DEFAULT_MIN_IMU_RATE_HZ  # refuse to engage below this measured HIGHRES_IMU rate (0: none)
    autopilot_system: int = contract.AUTOPILOT_SYSTEM_ID  # the only MAVLink source heard
    autopilot_component: int = contract.AUTOPILOT_COMPONENT_ID
    telemetry_limits: TelemetryLimits = field(default_factory=TelemetryLimits)

    def __post_init__(self):
        if not self.min_imu_rate_hz >= 0.0:
            raise ValueError(f"AppSettings.min_imu_rate_hz must be >= 0 Hz, got {self.min_imu_rate_hz}")


@dataclass
class AppSummary:
    """Counters of a companion run."""

    cycles: int = 0
    engagements: int = 0
    telemetry_rejected: int = 0  # decoded telemetry refused (rejected_by_kind without wrong_source and bad_frame)
    rejected_by_kind: dict[str, int] = field(default_factory=dict)  # every kind of REJECTION_KINDS, link's included
    imu_rejected_held: int = 0  # refused HIGHRES_IMU samples answered with the previous command
    time_resyncs: int = 0  # telemetry streams restarted after their time stamps were refused for a while
    commands_held: int = 0  # cycles where the controller's output was unusable and the last command was re-sent
    latency_median_ms: float | None = None
    latency_p99_ms: float | None = None
    cycles_over_period: int = 0  # engaged cycles whose latency exceeded the control period
    imu_skipped: int = 0  # stale HIGHRES_IMU samples skipped because a newer one was already queued
    imu_interval_median_ms: float | None = None
    imu_rate_hz: float | None = None  # the last measured HIGHRES_IMU rate (over IMU_RATE_WINDOW_S)
    engage_refusals: int = 0  # cycles on which engagement was wanted but the HIGHRES_IMU rate was below the minimum
    wall_time_s: float = 0.0

    def table(self) -> str:
        rows = asdict(self)
        width = max(map(len, rows))
        return "\n".join(f"{k:<{width}}  {_summary_value(v)}" for k, v in rows.items())


def _summary_value(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return " ".join(f"{k}={n}" for k, n in v.items())
    return str(v)


class CompanionApp:
    """The companion loop (single-threaded). Construct, then :meth:`run`; :meth:`stop` from a signal."""

    def __init__(self, settings: AppSettings, controller: Controller, out: TextIO | None = None):
        self.settings = settings
        self.controller = controller
        self.out = out if out is not None else sys.stdout
        self.thrust_model = ThrustModel(settings.vehicle.thrust_max_n, settings.vehicle.thrust_model_factor)
        self.link = open_link(settings.connect_url, tlog_path=settings.tlog_path,
                                peer_system=settings.autopilot_system, peer_component=settings.autopilot_component)
        self.validator = TelemetryValidator(settings.telemetry_limits)
        self.rejected: Counter[str] = Counter()  # what this loop refused after decoding (the link counts its own)
        self.engaged = False
        self.latencies_s: deque[float] = deque(maxlen=200_000)  # engaged cycles: HIGHRES_IMU received -> command sent
        self.imu_intervals_s: deque[float] = deque(maxlen=200_000)
        self.summary = AppSummary()
        self._stop = False
        self._attitude: AttitudeSample | None = None
        self._position: PositionSample | None = None
        self._last_imu_time_s: float | None = None
        self._standby = self.thrust_model.command(np.full(4, settings.vehicle.hover_thrust_n))
        self._last_command = self._standby.copy()
        self._window_cycles = 0
        self._window_start = time.monotonic()
        self._heard_peer = False
        self._imu_stamps_s: deque[float] = deque()  # HIGHRES_IMU time stamps of the last IMU_RATE_WINDOW_S
        self._refusal_printed_at: float | None = None

    def stop(self, *_args) -> None:
        """Ask the loop to finish after the current message (signal-handler safe)."""
        self._stop = True

    # ------------------------------------------------------------------ loop
    def run(self) -> AppSummary:
        """Connect, request the streams, run until stopped; closes the link (and tlog)."""
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            handlers = {s: signal.signal(s, self.stop) for s in (signal.SIGINT, signal.SIGTERM)}
        if self.settings.realtime_priority is not None:
            set_realtime_priority(self.settings.realtime_priority)
        start = time.monotonic()
        self.link.connect()
        # everything built so far (controller, compiled solver, table) lives for the whole run:
        # out of the collector's sight, a full collection no longer walks it in the middle of a
        # cycle (measured: 46 ms stalls without)
        gc.collect()
        gc.freeze()
        try:
            self.link.request_streams(self.settings.stream_rates_hz)
            next_status = start + self.settings.status_period_s
            while not self._stop:
                now = time.monotonic()
                if self.settings.max_duration_s is not None and now - start >= self.settings.max_duration_s:
                    break
                if self.settings.exit_when_peer_lost and self._heard_peer and not self.link.peer.connected(now):
                    log.info("autopilot silent for more than its heartbeat timeout: stopping")
                    break
                if self.settings.status_period_s > 0 and now >= next_status:
                    self._print_status()
                    next_status = now + self.settings.status_period_s
                self._drain(self.link.recv(0.1))
        finally:
            self.link.close()
            for s, h in handlers.items():
                signal.signal(s, h)
        self.summary.wall_time_s = time.monotonic() - start
        self._finish_summary()
        return self.summary

    def _drain(self, msg) -> None:
        """Handle ``msg`` and everything already queued behind it; one cycle, on the newest IMU.

        When the loop has fallen behind (a slow cycle, a burst on the link), answering stale
        samples one by one would keep every later command late: only the newest HIGHRES_IMU
        gets a cycle and the skipped ones are counted. In steady operation nothing is queued.
        """
        pending = None
        while msg is not None:
            received = self.link.last_receive_perf_s  # when the link had the parsed frame
            if msg.get_type() == "HIGHRES_IMU":
                self._note_imu_stamp(msg.time_usec * 1e-6)
                if pending is not None:
                    self.summary.imu_skipped += 1
                pending = (msg, received)
            else:
                self._on_message(msg, received)
            msg = self.link.recv(0.0)
        if pending is not None:
            self._on_message(*pending)

    def _on_message(self, msg, received: float) -> None:
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            self._heard_peer = self._heard_peer or self.link.peer.heartbeats > 0
            self._update_engagement()
            return
        if mtype not in contract.TELEMETRY_MESSAGES:
            return
        try:
            sample = telemetry.decode(msg)
            self.validator.check(sample)
        except telemetry.TelemetryError as exc:
            self._refuse(msg, exc)
            return
        if isinstance(sample, AttitudeSample):
            self._attitude = sample
        elif isinstance(sample, PositionSample):
            self._position = sample
        else:
            self._cycle(sample, msg.time_usec, received)

    def _note_imu_stamp(self, time_s: float) -> None:
        stamps = self._imu_stamps_s
        if stamps and time_s <= stamps[-1]:
            if time_s == stamps[-1]:
                return  # the same sample again
            stamps.clear()  # the autopilot's clock restarted
        stamps.append(time_s)
        while time_s - stamps[0] > IMU_RATE_WINDOW_S:
            stamps.popleft()

    def imu_rate_hz(self) -> float | None:
        """The HIGHRES_IMU rate (Hz) over the sample time stamps of the last IMU_RATE_WINDOW_S; None before two samples."""
        stamps = self._imu_stamps_s
        if len(stamps) < 2:
            return None
        return (len(stamps) - 1) / (stamps[-1] - stamps[0])

    def _rate_allows_engaging(self) -> bool:
        """False (and, at most once per second, the reason and the remedy) while the IMU rate is too low."""
        if self.settings.min_imu_rate_hz <= 0.0:
            return True  # no minimum (bench tests that feed samples one by one)
        rate = self.imu_rate_hz()
        if rate is None:
            return False  # not measured yet: the next sample decides
        self.summary.imu_rate_hz = rate
        minimum = self.settings.min_imu_rate_hz
        if rate >= minimum:
            return True
        self.summary.engage_refusals += 1
        now = time.monotonic()
        if self._refusal_printed_at is None or now - self._refusal_printed_at >= 1.0:
            self._refusal_printed_at = now
            requested = self.settings.stream_rates_hz.get("HIGHRES_IMU")
            message = (
                f"refusing to engage: HIGHRES_IMU arrives at {rate:.1f} Hz (sample time stamps of the last "
                f"{IMU_RATE_WINDOW_S:g} s), below the minimum {minimum:g} Hz (--min-imu-rate). The companion has asked for "
                f"{requested:g} Hz with MAV_CMD_SET_MESSAGE_INTERVAL; on PX4 raise it in the nsh (MAVLink console) with "
                "'mavlink stream -d /dev/ttyS1 -s HIGHRES_IMU -r 200' (the serial device of the companion's port; "
                "/etc/extras.txt makes it the default), raise MAV_x_RATE (that instance's budget in bytes/s; "
                "0 = half the link's capacity) and the link's baud SER_TELx_BAUD (921600)"
            )
            log.warning("%s", message)
            print(message, file=self.out, flush=True)
        return False

    def _refuse(self, msg, exc: telemetry.TelemetryError) -> None:
        """Count and log a refused telemetry message; a refused HIGHRES_IMU gets the previous command."""
        self.rejected[exc.kind] += 1
        self.summary.telemetry_rejected += 1
        n = self.summary.telemetry_rejected
        if n <= 10 or n % 1000 == 0:
            log.warning("dropped telemetry (%d so far): %s", n, exc)
        if msg.get_type() == "HIGHRES_IMU" and self._attitude is not None and self._position is not None:
            self.link.send(actuator_message(self._last_command, msg.time_usec))
            self.summary.imu_rejected_held += 1

    def rejections(self) -> dict[str, int]:
        """Refusals so far by kind (:data:`firmware_bridge.telemetry.REJECTION_KINDS`), the link's included."""
        counts = Counter(self.rejected)
        counts["wrong_source"] += self.link.stats.wrong_source
        counts["bad_frame"] += self.link.stats.bad_frame
        return {kind: counts[kind] for kind in telemetry.REJECTION_KINDS}

    def _update_engagement(self) -> None:
        peer = self.link.peer
        wanted = self.settings.engage_immediately or (peer.armed and peer.offboard)
        if self.engaged and not wanted:
            self.engaged = False
            log.info("autopilot left armed + offboard: controller disengaged")
            print(f"disengaged ({peer.describe()})", file=self.out, flush=True)

    def _cycle(self, imu: ImuSample, time_usec: int, received: float) -> None:
        if self._last_imu_time_s is not None:
            self.imu_intervals_s.append(imu.time_s - self._last_imu_time_s)
        self._last_imu_time_s = imu.time_s
        if self._attitude is None or self._position is None:
            return  # no complete telemetry yet: nothing to stream
        peer = self.link.peer
        wanted = self.settings.engage_immediately or (peer.armed and peer.offboard)
        if not self.engaged and wanted and self._rate_allows_engaging():
            self.controller.engage(np.array(self._position.position_m))
            self.engaged = True
            self.summary.engagements += 1
            print(f"engaged at {np.round(self._position.position_m, 3).tolist()} m ({peer.describe()})", file=self.out, flush=True)
        command = self._standby
        if self.engaged:
            command = self._controller_command(imu, *propagated(self._attitude, self._position, imu, self.settings.vehicle.gravity_mps2))
        self.link.send(actuator_message(command, time_usec))
        self._last_command = command
        if self.engaged:
            latency = time.perf_counter() - received
            self.latencies_s.append(latency)
            if latency > self.settings.control_period_s:
                self.summary.cycles_over_period += 1
        self.summary.cycles += 1
        self._window_cycles += 1

    def _controller_command(self, imu, attitude, position) -> np.ndarray:
        try:
            thrust = self.controller.update(imu, attitude, position)
            return self.thrust_model.command(thrust)
        except MotorCommandError as exc:
            reason = f"unusable controller output: {exc}"
        except Exception as exc:  # noqa: BLE001 - a flying vehicle must get a command whatever the controller does
            reason = f"controller raised {type(exc).__name__}: {exc}"
        self.summary.commands_held += 1
        n = self.summary.commands_held
        if n <= 10 or n % 1000 == 0:
            log.error("%s; re-sending the last command (%d times so far)", reason, n, exc_info=n <= 3)
        return self._last_command

    # ------------------------------------------------------------------ reporting
    def _print_status(self) -> None:
        now = time.monotonic()
        rate = self._window_cycles / max(now - self._window_start, 1e-9)
        self._window_cycles, self._window_start = 0, now
        parts = [f"cycles {rate:6.1f} Hz", f"link {self.link.peer.describe()}", "ENGAGED" if self.engaged else "standby"]
        if self.imu_intervals_s:
            recent = list(self.imu_intervals_s)[-200:]
            parts.append(f"imu dt {1e3 * float(np.median(recent)):.2f} ms")
        if self.latencies_s:
            recent = np.array(list(self.latencies_s)[-200:]) * 1e3
            parts.append(f"latency {np.median(recent):.2f}/{recent.max():.2f} ms")
        if self.engaged:
            parts.extend(format_status(self.controller.status()))
        refused = {k: n for k, n in self.rejections().items() if n}
        if refused:
            parts.append("rejected " + " ".join(f"{k}={n}" for k, n in refused.items()))
        print(" | ".join(parts), file=self.out, flush=True)

    def _finish_summary(self) -> None:
        self.summary.rejected_by_kind = self.rejections()
        self.summary.time_resyncs = self.validator.resyncs
        if self.latencies_s:
            lat = np.array(self.latencies_s) * 1e3
            self.summary.latency_median_ms = float(np.median(lat))
            self.summary.latency_p99_ms = float(np.percentile(lat, 99))
        if self.imu_intervals_s:
            self.summary.imu_interval_median_ms = float(np.median(self.imu_intervals_s)) * 1e3
        rate = self.imu_rate_hz()
        if rate is not None:
            self.summary.imu_rate_hz = rate


MAX_PROPAGATION_S = 0.1  # older attitude/position samples are passed on as they are


def propagated(attitude: AttitudeSample, position: PositionSample, imu: ImuSample, gravity_mps2: float):
    """Attitude, position and velocity carried forward to the IMU sample's time.

    ATTITUDE_QUATERNION and LOCAL_POSITION_NED may stream slower than HIGHRES_IMU (PX4
    defaults; the contract's 50 Hz requested here), so the latest of each can be a few
    periods old. The controller needs one consistent state at the IMU time, and a velocity held
    for 20 ms is enough to destabilise the NMPC's stiff vertical loop (s6 = 1.06e4). So,
    as an estimator's prediction step does: the quaternion is rotated by the gyro rate
    (q <- q * exp(omega dt / 2), body frame), the velocity integrated with the measured
    acceleration a = Q(q) f - g e3 (f the accelerometer's specific force), the position
    with p + v dt + a dt^2 / 2. Gaps outside (0, MAX_PROPAGATION_S] are left alone.
    """
    dt_q = imu.time_s - attitude.time_s
    if 0.0 < dt_q <= MAX_PROPAGATION_S:
        angle = np.asarray(imu.rate_radps, dtype=float) * dt_q
        half = 0.5 * float(np.linalg.norm(angle))
        axis = angle / (2.0 * half) if half > 1e-12 else np.zeros(3)
        dq = np.concatenate(([math.cos(half)], math.sin(half) * axis))
        attitude = AttitudeSample(imu.time_s, normalized(quaternion_multiply(attitude.quaternion, dq)), imu.rate_radps)
    dt_p = imu.time_s - position.time_s
    if 0.0 < dt_p <= MAX_PROPAGATION_S:
        accel = rotation_matrix(attitude.quaternion) @ np.asarray(imu.specific_force_mps2, dtype=float)
        accel[2] -= gravity_mps2
        position = PositionSample(
            imu.time_s,
            position.position_m + position.velocity_mps * dt_p + 0.5 * accel * dt_p * dt_p,
            position.velocity_mps + accel * dt_p,
        )
    return attitude, position


def format_status(status: Mapping) -> list[str]:
    """Status-line fragments for a controller's status() dict."""
    parts = []
    known = {
        "solver_time_us": lambda v: f"solver {float(v):.0f} us",
        "residual_norm": lambda v: f"|F| {float(v):.2e}",
        "effectiveness": lambda v: "m_hat [" + " ".join(f"{float(x):.2f}" for x in v) + "]",
        "equilibrium": lambda v: f"eq {v}",
    }
    for key, fmt in known.items():
        if key in status:
            parts.append(fmt(status[key]))
    for key, value in status.items():
        if key in known:
            continue
        if isinstance(value, float) and math.isfinite(value):
            parts.append(f"{key}={value:.4g}")
        elif isinstance(value, (list, tuple, np.ndarray)):
            parts.append(f"{key}=[" + " ".join(f"{float(x):.3g}" for x in np.ravel(value)) + "]")
        else:
            parts.append(f"{key}={value}")
    return parts


# ----------------------------------------------------------------------------- CLI
def fault_tolerant_controller(vehicle: Vehicle, variant: str = "proposed") -> Controller:
    """The default factory: :class:`companion.ftc.FaultTolerantController` (compiled NMPC + DES table)."""
    from .ftc import FaultTolerantController

    return FaultTolerantController.build(variant, vehicle=vehicle)


def load_factory(spec: str) -> ControllerFactory:
    """``'package.module:callable'`` -> the callable (a :data:`ControllerFactory`)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"controller factory must be 'module:callable', got {spec!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"controller factory {spec!r}: cannot import {module_name!r}: {exc}") from exc
    try:
        factory = getattr(module, attr)
    except AttributeError:
        raise ValueError(f"controller factory {spec!r}: {module_name!r} has no attribute {attr!r}") from None
    if not callable(factory):
        raise ValueError(f"controller factory {spec!r} is not callable")
    return factory


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``python -m companion run`` (added by companion/__main__.py)."""
    parser.add_argument("--connect", default=DEFAULT_COMPANION_URL, help=f"link URL (default {DEFAULT_COMPANION_URL}); udpin:/udpout:/tcp:/tcpin:HOST:PORT or serial:DEVICE[:BAUD] (MAVLink), "
                        "dds://?domain=0&namespace=&release=1.16 (PX4 v1.14+ through MicroXRCEAgent; the dds extra)")
    parser.add_argument("--vehicle", metavar="YAML", type=Path, default=None, help="vehicle configuration file (default: the packaged Clover 4.2)")
    parser.add_argument("--controller", default=DEFAULT_CONTROLLER_FACTORY,
                        help=f"controller factory 'module:callable' taking the Vehicle (default {DEFAULT_CONTROLLER_FACTORY})")
    parser.add_argument("--log-dir", type=Path, default=DEFAULT_LOG_DIR,
                        help=f"folder of the .tlog, named companion-YYYYmmddTHHMMSSZ.tlog (UTC start time; default {DEFAULT_LOG_DIR}/)")
    parser.add_argument("--tlog", type=Path, default=None, help="record all MAVLink traffic in this file instead")
    parser.add_argument("--no-tlog", action="store_true", help="do not record a .tlog")
    parser.add_argument("--engage", action="store_true", help="engage at once, without waiting for armed + offboard (bench tests)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    parser.add_argument("--exit-when-autopilot-lost", action="store_true", help="stop when the autopilot stops sending heartbeats")
    parser.add_argument("--status-period", type=float, default=1.0, help="seconds between status lines (0: none)")
    parser.add_argument("--rt-priority", type=int, default=None, help="run the loop under SCHED_FIFO at this priority (1..99; Linux, root)")
    parser.add_argument("--min-imu-rate", type=float, default=DEFAULT_MIN_IMU_RATE_HZ, metavar="HZ",
                        help=f"refuse to engage while HIGHRES_IMU arrives slower than this (default {DEFAULT_MIN_IMU_RATE_HZ:g} Hz)")
    parser.add_argument("--autopilot-id", type=int, nargs=2, metavar=("SYSTEM", "COMPONENT"),
                        default=(contract.AUTOPILOT_SYSTEM_ID, contract.AUTOPILOT_COMPONENT_ID),
                        help="the MAVLink ids of the only source heard (default %(default)s)")
    limits = TelemetryLimits()
    parser.add_argument("--position-box", type=float, nargs=6, metavar=("XMIN", "XMAX", "YMIN", "YMAX", "ZMIN", "ZMAX"),
                        default=None, help="positions accepted, m, x north, y west, z up (default "
                        + " ".join(f"{lo:g} {hi:g}" for lo, hi in zip(limits.position_min_m, limits.position_max_m)) + ")")
    parser.add_argument("--gyro-range", type=float, default=limits.gyro_range_radps, metavar="RADPS",
                        help="body rates accepted per axis, rad/s (default %(default).4g: 2000 deg/s)")


def tlog_path(args: argparse.Namespace, now_s: float | None = None) -> Path | None:
    """Where ``companion run`` records: --tlog, else a file in --log-dir named by the UTC time ``now_s``; None with --no-tlog."""
    if args.no_tlog:
        return None
    if args.tlog is not None:
        return args.tlog
    return args.log_dir / time.strftime("companion-%Y%m%dT%H%M%SZ.tlog", time.gmtime(now_s))


def telemetry_limits(args: argparse.Namespace) -> TelemetryLimits:
    """The :class:`TelemetryLimits` of ``--position-box`` and ``--gyro-range``; ValueError naming the option."""
    box = {}
    if args.position_box is not None:
        b = args.position_box
        box = {"position_min_m": (b[0], b[2], b[4]), "position_max_m": (b[1], b[3], b[5])}
    try:
        return TelemetryLimits(gyro_range_radps=args.gyro_range, **box)
    except ValueError as exc:
        raise ValueError(f"--position-box/--gyro-range: {exc}") from None


def run_from_args(args: argparse.Namespace, factory: ControllerFactory | None = None) -> int:
    """Run the companion from parsed :func:`add_run_arguments` options; returns the exit code."""
    vehicle = load_vehicle(args.vehicle)
    if factory is None:
        if not args.controller:
            raise SystemExit("no controller: pass --controller module:callable")
        factory = load_factory(args.controller)
    controller = factory(vehicle)
    settings = AppSettings(
        vehicle=vehicle,
        connect_url=args.connect,
        tlog_path=tlog_path(args),
        engage_immediately=args.engage,
        status_period_s=args.status_period,
        max_duration_s=args.duration,
        exit_when_peer_lost=args.exit_when_autopilot_lost,
        realtime_priority=args.rt_priority,
        min_imu_rate_hz=args.min_imu_rate,
        autopilot_system=args.autopilot_id[0],
        autopilot_component=args.autopilot_id[1],
        telemetry_limits=telemetry_limits(args),
    )
    summary = CompanionApp(settings, controller).run()
    print(summary.table())
    return 0
