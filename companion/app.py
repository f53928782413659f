"""The companion process' loop: the link to the autopilot on one side, a controller on the other.

This module holds the loop (engagement, telemetry loss, the failsafe-parameter check, the status line and
the summary); the rest of the process is split by concern: :mod:`companion.imu_clock` (the HIGHRES_IMU
rate, the autopilot clock's pace, a sample's lateness), :mod:`companion.gap_prediction` (attitude and
position carried to the IMU time; the model's prediction over a gap), :mod:`companion.announcer`
(alerts and the ground-station view from the controller's reports), :mod:`companion.run_command`
(``python -m companion run``) and :mod:`companion.controller` (what a controller is and reports).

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

Link loss, autopilot to companion: every cycle is answered from the newest telemetry. When
no HIGHRES_IMU has arrived for ``PREDICTION_START_PERIODS`` control periods, the companion
predicts the state with the model (:mod:`companion.model`, the last command sent, what the
motors flew since, the controller's m_hat and mass) and keeps commanding, a predicted cycle at
each period it wakes for (not when the autopilot's
clock runs faster than the wall clock: a lockstep simulator's gaps are its own stalls); once the newest
telemetry is older than ``telemetry_timeout_s`` (0.1 s) it stops commanding altogether, so
PX4's own offboard-loss failsafe takes over (COM_OF_LOSS_T, then COM_OBL_RC_ACT), and says
so. When telemetry returns it re-engages (armed + offboard still) with a fresh reference
and the diagnosis kept. Companion to autopilot: it cannot be seen from here; the autopilot's
failsafe acts and the companion disengages on the HEARTBEAT that reports it. At start-up
the companion reads COM_OF_LOSS_T and COM_OBL_RC_ACT (the link's parameter read: PX4's
PARAM_REQUEST_READ) and warns when they are unsafe for direct motor control (action not Land or
Hold, or timeout above 1 s) or could not be read.

The link is used through :class:`firmware_bridge.link_protocol.AutopilotLink` alone, whichever
transport carries it. Over DDS, alerts and the parameter read go through the MAVLink endpoint
``gcs_url`` (``--gcs``); without it the companion says at start, once, that alerts will not reach
the pilot and that the failsafe parameters cannot be read.

The controller reports, the app listens: a controller is plugged in through
:class:`companion.controller.Controller` (``engage``, ``cycle``); each cycle returns the thrusts with a
:class:`companion.controller.CycleReport`, and everything the app announces, counts and shows of the
controller comes from those reports (nothing else of it is looked at). What the app tells the
controller goes with the sample (:class:`companion.controller.CycleInputs`: the measured command
delay, a sample the diagnosis skips, a sample after predicted ones).

Solver health (the report's ``solver``): each NMPC fallback episode (cycles on the controller's
fallback instead of an accepted solution) is counted, shown in the status line and sent as an alert of
severity WARNING (so it is in the .tlog and reaches the ground station through PX4); so are
cycles the budget cut short.

Events (the report's ``events``): an emergency descent started is sent as an alert of severity
EMERGENCY and counted in ``AppSummary.emergency_descents``; the motors cut (no equilibrium at all),
EMERGENCY, once a run, ``AppSummary.motors_cut_time_s``; a rotor-loss manoeuvre started (a rotor lost
completely: the planned manoeuvre into the relaxed hover), CRITICAL, ``AppSummary.rotor_loss_manoeuvres``.
A fault diagnosed is a WARNING (``FTC FAULT ROTOR n m=..``), a manoeuvre ended a NOTICE. Events of
predicted cycles are announced with the next measured one.

Ground-station view: while engaged, every 0.25 s of the autopilot's clock, m_hat
per rotor as NAMED_VALUE_FLOAT ``FTC_MHAT1`` .. ``FTC_MHAT4`` and the equilibrium's class and the mode as
NAMED_VALUE_INT ``FTC_EQ`` (:data:`companion.announcer.EQUILIBRIUM_CODES`) and ``FTC_MODE`` (:data:`companion.announcer.MODE_CODES`); see
docs/mavlink-contract.md.

Signing: with ``signing_key_path`` every frame is signed and only signed frames are heard
(HEARTBEAT and RADIO_STATUS excepted, which change nothing): :mod:`firmware_bridge.link`.
"""

from __future__ import annotations

import gc
import logging
import math
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from firmware_bridge import contract, telemetry
from firmware_bridge.consistency import CONSISTENCY_REJECTION_KINDS, ConsistencyChecker, ConsistencySettings
from firmware_bridge.contract import DEFAULT_COMPANION_URL
from firmware_bridge.engagement import EngagementMonitor, EngagementSettings, reported_state
from firmware_bridge.link import SIGNING_REJECTION_KINDS, LinkError, load_signing_key
from firmware_bridge.link_protocol import AutopilotLink, ParameterReadout, Severity
from firmware_bridge.motors import MotorCommandError, ThrustModel
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample
from firmware_bridge.scheduling import pin_to_cpu, set_realtime_priority, single_threaded_blas
from firmware_bridge.transport import is_dds_url, open_link
from firmware_bridge.validation import TelemetryLimits, TelemetryValidator

from .announcer import Announcer, format_report
from .config import Vehicle, load_controller
from .controller import Controller, CycleInputs, CycleReport
from .gap_prediction import MAX_PROPAGATION_S, ImuHistory, predicted
from .imu_clock import IMU_RATE_WINDOW_S, ImuClock

__all__ = [
    "Controller",
    "AppSettings",
    "AppSummary",
    "CompanionApp",
    "failsafe_problems",
    "format_report",
    "MAX_PROPAGATION_S",
    "LATE_COMMAND_PERIODS",
]

log = logging.getLogger(__name__)

DEFAULT_MIN_IMU_RATE_HZ = 50.0  # PX4's default HIGHRES_IMU rate on an Onboard link
DEFAULT_TELEMETRY_TIMEOUT_S = 0.1  # newest telemetry older than this (wall time): stop commanding
PREDICTION_START_PERIODS = 3.0  # no HIGHRES_IMU for this many control periods: predicted cycles
CLOCK_MISMATCH_RATIO = 1.5  # declared real time, an autopilot clock this much faster or slower than the wall clock is warned of
FAILSAFE_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT")
SAFE_LOSS_ACTIONS = {4: "Land", 5: "Hold"}  # PX4 COM_OBL_RC_ACT values safe when the companion drives the motors
MAX_SAFE_LOSS_TIMEOUT_S = 1.0
FREEZE_PERIOD_S = 1.0  # how often what survived joins the collector's permanent generation (see run)
HISTORY_SIZE = 200_000  # latencies and IMU intervals kept (about 17 minutes at 200 Hz)
#: a command that reaches the autopilot later than this many sample intervals (the control period, or the
#: HIGHRES_IMU's measured interval when it streams slower) after its sample (the
#: companion's latency, its process starved or the NMPC's budget spent, plus the autopilot's lateness in
#: sending the sample) arrives after the next sample: the command before it acted over the whole next
#: interval and into the one after, which the diagnosis' delay model (the previous command until the
#: measured delay, within one interval) does not represent; it learns from neither (an autopilot in real
#: time only: a lockstep simulator's clock waits for the command). A delay within the interval is
#: modelled, not skipped: every skip breaks the telescoping of the filtered gyro differences and lets two
#: samples' noise in whole (benchmarks/command_delay.py: a 2.3-4.3 ms delay skipped above half a period
#: took m_hat's standard deviation from 0.023 to 0.044, its largest 50 ms departure from 0.019 to 0.132)
LATE_COMMAND_PERIODS = 1.0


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
    cpu: int | None = None  # the one CPU the loop runs on; None: wherever the scheduler puts it
    min_imu_rate_hz: float = DEFAULT_MIN_IMU_RATE_HZ  # refuse to engage below this measured HIGHRES_IMU rate (0: none)
    autopilot_system: int = contract.AUTOPILOT_SYSTEM_ID  # the only MAVLink source heard
    autopilot_component: int = contract.AUTOPILOT_COMPONENT_ID
    telemetry_limits: TelemetryLimits = field(default_factory=TelemetryLimits)
    telemetry_timeout_s: float = DEFAULT_TELEMETRY_TIMEOUT_S  # stop commanding when the newest HIGHRES_IMU is older (wall s)
    signing_key_path: Path | None = None  # MAVLink 2 signing key file (32 bytes); None: unsigned
    # over DDS, the MAVLink endpoint of alerts (STATUSTEXT) and parameter reads (--gcs); None: they have none
    gcs_url: str | None = None
    read_failsafe_params: bool = True  # read COM_OF_LOSS_T and COM_OBL_RC_ACT at start-up and warn when unsafe
    # the autopilot is a lockstep simulator (declared by the user, --lockstep; never inferred): its clock
    # waits for each command, so each valid HIGHRES_IMU gets exactly one answer and nothing else is
    # sent: no prediction over a wall-clock gap, no command delay modelled, no loss declared on wall time
    lockstep: bool = False
    # how a change of the autopilot's armed / offboard state is confirmed (firmware_bridge.engagement)
    engagement: EngagementSettings = field(default_factory=EngagementSettings)
    # the checks of each stream against the others (firmware_bridge.consistency)
    consistency: ConsistencySettings = field(default_factory=ConsistencySettings)

    def __post_init__(self):
        if not self.min_imu_rate_hz >= 0.0:
            raise ValueError(f"AppSettings.min_imu_rate_hz must be >= 0 Hz, got {self.min_imu_rate_hz}")
        if not (math.isfinite(self.telemetry_timeout_s) and self.telemetry_timeout_s > 0.0):
            raise ValueError(f"AppSettings.telemetry_timeout_s must be finite and > 0 s, got {self.telemetry_timeout_s}")


@dataclass
class AppSummary:
    """Counters of a companion run."""

    cycles: int = 0
    engagements: int = 0
    telemetry_rejected: int = 0  # decoded telemetry refused (rejected_by_kind without wrong_source and bad_frame)
    rejected_by_kind: dict[str, int] = field(default_factory=dict)  # every kind of REJECTION_KINDS, link's included
    imu_refused: int = 0  # refused HIGHRES_IMU samples: no cycle, no answer, no state changed
    time_resyncs: int = 0  # telemetry streams restarted after their time stamps were refused for a while
    commands_held: int = 0  # cycles where the controller's output was unusable and the last command was re-sent
    latency_median_ms: float | None = None
    latency_p99_ms: float | None = None
    cycles_over_period: int = 0  # engaged cycles whose latency exceeded the control period
    late_commands: int = 0  # engaged cycles whose command came later than LATE_COMMAND_PERIODS after the sample: the diagnosis skips their next two samples
    imu_skipped: int = 0  # stale HIGHRES_IMU samples skipped because a newer one was already queued
    imu_interval_median_ms: float | None = None
    imu_rate_hz: float | None = None  # the last measured HIGHRES_IMU rate (over IMU_RATE_WINDOW_S)
    engage_refusals: int = 0  # cycles on which engagement was wanted but the HIGHRES_IMU rate was below the minimum
    predicted_cycles: int = 0  # cycles run on the model's prediction during a telemetry gap
    telemetry_losses: int = 0  # times the telemetry was older than telemetry_timeout_s and commanding stopped
    telemetry_lost_s: float = 0.0  # wall time without telemetry in those losses, s
    imu_held_after_prediction: int = 0  # returning HIGHRES_IMU samples not newer than the last prediction, answered with the last command
    reengage_waits: int = 0  # returning HIGHRES_IMU samples answered with the standby command: attitude or position not yet received after the gap
    heartbeat_conflicts: int = 0  # reversals of the autopilot's reported armed / offboard state within a second: alarms, no change
    heartbeats_unconfirmed: int = 0  # heartbeats reporting another state than the confirmed one that did not change it
    heartbeats_untrusted: int = 0  # unsigned heartbeats on a signing link: delivered, ignored for engagement
    inconsistencies: int = 0  # episodes of a stream contradicting the others (each reported once)
    nmpc_fallback_episodes: int = 0  # runs of NMPC updates on the last accepted plan instead of a solution
    nmpc_fallback_cycles: int = 0
    nmpc_budget_cycles: int = 0  # NMPC updates the cycle budget cut short
    emergency_descents: int = 0  # emergency descents started (no hover for the diagnosed faults)
    emergency_descent_time_s: float | None = None  # autopilot time (s) the first one started
    motors_cut_time_s: float | None = None  # autopilot time (s) the controller cut the motors (no equilibrium at all)
    rotor_loss_manoeuvres: int = 0  # planned manoeuvres started (a rotor lost completely)
    autopilot_params: dict[str, float] = field(default_factory=dict)  # COM_OF_LOSS_T, COM_OBL_RC_ACT as read
    failsafe_warnings: int = 0  # unsafe or unreadable offboard-loss failsafe parameters
    link_warnings: int = 0  # start-up warnings that the link carries no alerts or parameter reads (DDS without --gcs)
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


class _History:
    """The last ``size`` floats, preallocated and touched at once: a long flight's memory does not grow.

    ``count`` is the number ever appended; :meth:`since` the values appended after a count."""

    def __init__(self, size: int = HISTORY_SIZE):
        self._buf = np.full(size, np.nan)
        self.count = 0

    def append(self, value: float) -> None:
        self._buf[self.count % self._buf.size] = value
        self.count += 1

    def __len__(self) -> int:
        return min(self.count, self._buf.size)

    def since(self, count: int) -> np.ndarray:
        """The values appended after the ``count``-th, oldest first (at most ``size``)."""
        n = min(self.count - max(count, 0), self._buf.size)
        if n <= 0:
            return np.empty(0)
        idx = np.arange(self.count - n, self.count) % self._buf.size
        return self._buf[idx]

    def values(self) -> np.ndarray:
        return self.since(0)

    def recent(self, n: int) -> np.ndarray:
        return self.since(self.count - n)

    def __array__(self, dtype=None, copy=None):
        v = self.values()
        return v if dtype is None else v.astype(dtype)


def failsafe_problems(params: Mapping[str, float]) -> list[str]:
    """What is unsafe for direct motor control in PX4's offboard-loss failsafe ``params``
    (COM_OF_LOSS_T in s, COM_OBL_RC_ACT as PX4 numbers it); empty when both are safe."""
    problems = []
    timeout = params.get("COM_OF_LOSS_T")
    if timeout is not None and not timeout <= MAX_SAFE_LOSS_TIMEOUT_S:
        problems.append(f"COM_OF_LOSS_T = {timeout:g} s: the motors hold the last command that long "
                        f"after the companion stops; set at most {MAX_SAFE_LOSS_TIMEOUT_S:g} s (0.5 s recommended)")
    action = params.get("COM_OBL_RC_ACT")
    if action is not None and int(action) not in SAFE_LOSS_ACTIONS:
        problems.append(f"COM_OBL_RC_ACT = {int(action)}: after offboard loss PX4 must Land (4) or Hold (5) by itself; "
                        "Position/Altitude/Manual hand an unattended vehicle to the RC sticks, Return flies away")
    return problems


class CompanionApp:
    """The companion loop (single-threaded). Construct, then :meth:`run`; :meth:`stop` from a signal."""

    def __init__(self, settings: AppSettings, controller: Controller, out: TextIO | None = None):
        self.settings = settings
        self.controller = controller
        self._out = out if out is not None else sys.stdout
        self.thrust_model = ThrustModel(settings.vehicle.thrust_max_n, settings.vehicle.thrust_model_factor)
        key = load_signing_key(settings.signing_key_path) if settings.signing_key_path is not None else None
        if key is not None and is_dds_url(settings.connect_url):
            raise LinkError(f"signing key {settings.signing_key_path}: MAVLink 2 signing does not apply to the DDS link "
                            f"{settings.connect_url!r}")
        self._link: AutopilotLink = open_link(
            settings.connect_url, tlog_path=settings.tlog_path, signing_key=key, gcs_url=settings.gcs_url,
            peer_system=settings.autopilot_system, peer_component=settings.autopilot_component)
        self.validator = TelemetryValidator(settings.telemetry_limits)
        self.engagement = EngagementMonitor(settings.engagement)
        self.consistency = ConsistencyChecker(settings.consistency, gravity_mps2=settings.vehicle.gravity_mps2)
        self._autopilot_time_s = 0.0  # the newest accepted telemetry time stamp: the autopilot's clock, s
        self._telemetry_seq = 0  # telemetry samples accepted so far
        self._attitude_seq = self._position_seq = 0  # the sequence number of the attitude / position kept
        self._lost_seq = 0  # _telemetry_seq when the telemetry was last declared lost
        self._conflict_seen_s: float | None = None  # autopilot time of the last heartbeat conflict
        self.rejected: Counter[str] = Counter()  # what this loop refused after decoding (the link counts its own)
        self.engaged = False
        self.latencies_s = _History()  # engaged cycles: HIGHRES_IMU datagram arrived -> command sent, s
        # engaged cycles: this thread's CPU time from the sample to its command sent, s (the latency
        # without the time the machine gave to others: what the companion itself spends)
        self.cycle_cpu_s = _History()
        self.imu_intervals_s = _History()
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
        self.imu_clock = ImuClock()  # the HIGHRES_IMU samples' rate, pace and lateness
        self.imu_history = ImuHistory(settings.vehicle.gravity_mps2)  # carries attitude and position to each IMU time
        self._clock_mismatch_warned = False
        self._controller_time_s: float | None = None  # the latest sample time the controller has been driven to
        self._refusal_printed_at: float | None = None
        self._last_imu_wall_s: float | None = None  # monotonic time of the last HIGHRES_IMU cycle
        self._last_imu: ImuSample | None = None
        self._predicted_state: np.ndarray | None = None  # the model's state (13; 17 with a motor lag) at _predicted_time_s during a gap
        self._predicted_time_s: float | None = None
        self._predicted_since_measured = False  # the controller's last sample was a predicted one
        self._skip_after_late = False  # the interval after a late command's began on the command before it too
        self._lost_since_s: float | None = None  # monotonic time the telemetry was declared lost
        self._reengage_keeping_diagnosis = False
        # what the next cycle tells the controller (companion.controller.CycleInputs): the delay of the last
        # command measured (s; 0 after an engagement, as in lockstep) and whether the diagnosis skips the sample
        self.command_delay_s = 0.0
        self._skip_next = False
        self.last_report: CycleReport | None = None  # the controller's report of the last cycle it completed
        # alerts, the ground-station view and the start-up warning, from the controller's reports
        self.announcer = Announcer(self._link, self.summary, self._out)
        self._lost_in_flight = False  # engaged when the telemetry was lost: re-engage when it returns (armed + offboard)
        self._params_asked = False  # the failsafe parameters' read started
        self._params_checked = not settings.read_failsafe_params

    @property
    def link(self) -> AutopilotLink:
        """The link to the autopilot (:class:`firmware_bridge.link_protocol.AutopilotLink`); replaceable
        before :meth:`run` (tests put in-memory links in), the announcer's with it."""
        return self._link

    @link.setter
    def link(self, link: AutopilotLink) -> None:
        self._link = link
        self.announcer.link = link

    @property
    def out(self) -> TextIO:
        """Where status lines and warnings are printed."""
        return self._out

    @out.setter
    def out(self, out: TextIO) -> None:
        self._out = out
        self.announcer.out = out

    def stop(self, *_args) -> None:
        """Ask the loop to finish after the current message (signal-handler safe)."""
        self._stop = True

    @property
    def last_imu_time_s(self) -> float | None:
        """Time stamp of the latest accepted HIGHRES_IMU sample, s on the autopilot's clock (None before one)."""
        return self._last_imu_time_s

    # ------------------------------------------------------------------ loop
    def run(self) -> AppSummary:
        """Connect, request the streams, run until stopped; closes the link (and tlog)."""
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            handlers = {s: signal.signal(s, self.stop) for s in (signal.SIGINT, signal.SIGTERM)}
        if self.settings.realtime_priority is not None:
            set_realtime_priority(self.settings.realtime_priority)
        if self.settings.cpu is not None:
            pin_to_cpu(self.settings.cpu)
        start = time.monotonic()
        self.link.connect()
        self.announcer.announce_capabilities()
        blas = single_threaded_blas()  # after the link is open: nothing sent to it is lost meanwhile
        # everything built so far (controller, compiled solver, table) lives for the whole run:
        # out of the collector's sight, a full collection no longer walks it in the middle of a
        # cycle (measured: 46 ms stalls without)
        gc.collect()
        gc.freeze()
        try:
            self.link.request_streams(self.settings.stream_rates_hz)
            next_status = start + self.settings.status_period_s
            next_freeze = start + FREEZE_PERIOD_S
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
                if now >= next_freeze:
                    # what a flight keeps (the controller's cycle records with --record) grows for the whole
                    # run; frozen, a full collection never walks it (measured with the records kept: full
                    # collections every ~49 s, their pauses growing from 20 to 290 ms over 10 minutes, the
                    # last one long enough to set a healthy hover rocking); the young generations are
                    # collected first, so that no cyclic garbage is frozen with it
                    gc.collect(1)
                    gc.freeze()
                    next_freeze = now + FREEZE_PERIOD_S
                self._service_params(now)
                self._drain_arrived()
                now = time.monotonic()
                self._watch_telemetry(now)
                self._drain(self.link.recv(self._receive_timeout_s(now)))
        finally:
            self.link.close()
            blas.restore_original_limits()
            for s, h in handlers.items():
                signal.signal(s, h)
        self.summary.wall_time_s = time.monotonic() - start
        self._finish_summary()
        return self.summary

    def _drain_arrived(self) -> None:
        """Handle everything that has arrived, until nothing is left, before the telemetry's age is
        judged: a stall of this process (also one inside a cycle of this very drain, while the
        autopilot kept sending) is no gap of the link."""
        while (msg := self.link.recv(0.0)) is not None:
            self._drain(msg)

    def _drain(self, msg) -> None:
        """Handle ``msg`` and everything already queued behind it; one cycle, on the newest valid IMU.

        Every message is decoded and validated first: a refused sample is counted and changes
        nothing (it is not timed, queued or answered, and displaces no genuine one). When the loop
        has fallen behind (a slow cycle, a burst on the link), answering stale samples one by one
        would keep every later command late: only the newest valid HIGHRES_IMU gets a cycle and the
        skipped ones are counted. In steady operation nothing is queued.
        """
        pending = None
        while msg is not None:
            received = self.link.last_arrival_perf_s  # when its datagram arrived, before it waited to be read
            imu = self._accepted(msg)
            if imu is not None:
                self._note_imu_stamp(imu.time_s, received)
                if pending is not None:
                    self.summary.imu_skipped += 1
                pending = (imu, msg.time_usec, received)
            msg = self.link.recv(0.0)
        if pending is not None:
            self._cycle(*pending)

    def _on_message(self, msg, received: float) -> None:
        """Handle one message on its own (a valid HIGHRES_IMU gets its cycle at once)."""
        imu = self._accepted(msg)
        if imu is not None:
            self._note_imu_stamp(imu.time_s, received)
            self._cycle(imu, msg.time_usec, received)

    def _accepted(self, msg) -> ImuSample | None:
        """Take in one message: heartbeats and parameters are handled, telemetry decoded and validated
        (attitude and position kept); returns a valid IMU sample for a cycle, else None."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            self._heard_peer = self._heard_peer or self.link.peer.heartbeats > 0
            self._on_heartbeat(msg)
            self._update_engagement()
            return None
        if mtype == "EXTENDED_SYS_STATE":
            if self._trusted(msg):
                self.engagement.extended_sys_state(msg.landed_state, self._autopilot_time_s)
            return None
        if mtype not in contract.TELEMETRY_MESSAGES:
            return None
        try:
            sample = telemetry.decode(msg)
            self.validator.check(sample)
            self.consistency.check(sample)
        except telemetry.TelemetryError as exc:
            self._refuse(msg, exc)
            self._report_inconsistency()
            return None
        self._report_inconsistency()
        self._autopilot_time_s = max(self._autopilot_time_s, sample.time_s)
        self._telemetry_seq += 1
        if isinstance(sample, AttitudeSample):
            self._attitude, self._attitude_seq = sample, self._telemetry_seq
        elif isinstance(sample, PositionSample):
            self._position, self._position_seq = sample, self._telemetry_seq
        else:
            return sample
        return None

    def _trusted(self, msg) -> bool:
        """May ``msg`` change what the companion believes of the autopilot? Without signing any frame the link
        delivers (it hears the autopilot's ids at its address alone); with signing only a signed one. MAVLink lets
        unsigned HEARTBEAT and RADIO_STATUS through a signing link (so that an unsigned radio or ground station can
        still be seen) and the link delivers them, but a signed link refuses them here: an unsigned heartbeat is
        exactly what a forger without the key can send, so it never arms, disarms or changes the mode."""
        return self.link.trusted(msg)

    def _on_heartbeat(self, msg) -> None:
        """Feed a trusted HEARTBEAT to the engagement monitor, on the autopilot's clock; raise a conflict's alarm."""
        if not self._trusted(msg):
            self.summary.heartbeats_untrusted += 1
            return
        monitor = self.engagement
        unconfirmed = monitor.unconfirmed
        event = monitor.heartbeat(*reported_state(msg), self._autopilot_time_s)
        self.summary.heartbeats_unconfirmed += monitor.unconfirmed - unconfirmed
        if event != "conflict":
            return
        self.summary.heartbeat_conflicts += 1
        now = self._autopilot_time_s
        new_episode = self._conflict_seen_s is None or now - self._conflict_seen_s > self.settings.engagement.uncontested_s
        self._conflict_seen_s = now
        n = self.summary.heartbeat_conflicts
        armed, offboard = monitor.confirmed
        held = f"{'armed' if armed else 'disarmed'}{', offboard' if offboard else ''}"
        if new_episode or n <= 10 or n % 100 == 0:
            log.warning("heartbeats disagree within %g s (armed/mode reversed; %d conflicts so far): forged or corrupt "
                        "heartbeats? the confirmed state (%s) is held", self.settings.engagement.conflict_window_s, n, held)
        if new_episode:
            self._status_text(Severity.CRITICAL, f"FTC HEARTBEAT CONFLICT: {held} held")

    def _report_inconsistency(self) -> None:
        """Report each new episode of a stream contradicting the others once (STATUSTEXT, log)."""
        for report in self.consistency.pop_reports():
            self.summary.inconsistencies += 1
            log.warning("%s", report)
            print(report, file=self.out, flush=True)
            self._status_text(Severity.CRITICAL, "FTC " + report.split(":")[0])

    # ------------------------------------------------------------------ link loss
    def _receive_timeout_s(self, now: float) -> float:
        """How long the next receive may wait: until the next predicted cycle or the loss limit while engaged."""
        if not self.engaged or self._last_imu_wall_s is None:
            return 0.1
        period = self.settings.control_period_s
        if self._predicted_time_s is None:
            due = self._last_imu_wall_s + PREDICTION_START_PERIODS * period
        else:
            due = self._last_imu_wall_s + (self._predicted_time_s - self._last_imu.time_s) + period
        due = min(due, self._last_imu_wall_s + self.settings.telemetry_timeout_s)
        return min(0.1, max(0.0, due - now))

    def _watch_telemetry(self, now: float) -> None:
        """While engaged: predicted cycles over a short HIGHRES_IMU gap; past the limit, stop commanding."""
        if not self.engaged or self._last_imu_wall_s is None:
            return
        if not self._autopilot_in_real_time():
            # a lockstep simulator: its clock stops while it (or this process) is descheduled, so a
            # wall-clock gap is no gap of the vehicle's time: no prediction, no loss, the next sample is answered
            return
        age = now - self._last_imu_wall_s
        if age > self.settings.telemetry_timeout_s:
            self._telemetry_lost(age)
            return
        period = self.settings.control_period_s
        if age < PREDICTION_START_PERIODS * period:
            return
        # a predicted cycle at each period of wall time since the last sample, on the autopilot's time line;
        # periods this loop did not wake for get none: their commands would reach the motors only now
        elapsed_periods = math.floor(age / period + 1e-9)
        done = 0 if self._predicted_time_s is None else round((self._predicted_time_s - self._last_imu.time_s) / period)
        if elapsed_periods > done:
            self._predicted_cycle((elapsed_periods - done) * period)

    def _telemetry_lost(self, age_s: float) -> None:
        self.engaged = False
        self._lost_seq = self._telemetry_seq
        self._lost_since_s = time.monotonic() - age_s
        self._reengage_keeping_diagnosis = True
        self._lost_in_flight = True
        self.summary.telemetry_losses += 1
        message = (f"telemetry lost: no HIGHRES_IMU for {age_s:.3f} s (limit {self.settings.telemetry_timeout_s:g} s); "
                   f"stopped commanding after {self.summary.predicted_cycles} predicted cycles so far: "
                   "the autopilot's offboard-loss failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT) takes over")
        log.warning("%s", message)
        print(message, file=self.out, flush=True)
        self._status_text(Severity.WARNING, f"FTC telemetry lost {age_s:.2f}s: commands stopped")

    def _telemetry_returned(self) -> None:
        gap = time.monotonic() - self._lost_since_s
        self.summary.telemetry_lost_s += gap
        self._lost_since_s = None
        message = f"telemetry back after {gap:.3f} s: re-engaging with a fresh reference when armed + offboard"
        log.info("%s", message)
        print(message, file=self.out, flush=True)
        self._status_text(Severity.NOTICE, f"FTC telemetry back after {gap:.2f}s")

    def _predicted_cycle(self, span_s: float) -> None:
        """One cycle on the model's prediction, ``span_s`` (whole periods) past the last measured or predicted state.

        The model is eq. (10) (:mod:`companion.model`; with the vehicle's motor lag, the lagged rotor
        thrusts from the controller's status when it gives them) driven by the last command sent, which
        is what the motors flew since: over a span of several periods (the first prediction of a gap, or
        this process woken late) no other command reached them. Predicting with commands that were
        never sent in time put the prediction tenths of a rad/s off after a 20 ms gap (records of the
        stall-burst benchmark: roll rate 0.08 predicted, 0.82 rad/s measured), and the NMPC's
        answer to that step rocked the vehicle. The controller's m_hat and mass are used when its
        status gives them. The diagnosis skips the sample: a prediction carries no evidence, and it
        holds the last command over the whole span where the diagnosis models the command's measured
        delay and the motors' lag, so learning from it reads the difference as a fault (seen: rotor 3
        at m_hat 1.14 within 60 ms of the prediction that ends a flight)."""
        vehicle = self.settings.vehicle
        report = self.last_report
        lagged = vehicle.motor_time_constant_s > 0.0
        thrust = self.thrust_model.thrust_n(self._last_command)
        if self._predicted_state is None:
            attitude, position = self.imu_history.carried(self._attitude, self._position, self._last_imu)
            x = np.concatenate([position.position_m, position.velocity_mps, self._last_imu.rate_radps, attitude.quaternion])
            if lagged:
                rotors = report.rotor_thrust_n if report is not None and report.rotor_thrust_n is not None else thrust
                x = np.concatenate([x, np.asarray(rotors, dtype=float)])
            t = self._last_imu.time_s
        else:
            x, t = self._predicted_state, self._predicted_time_s
        # m_hat and the mass to the status line's precision (3 and 4 decimals), as the prediction has always had them
        m_hat = np.round(np.asarray(report.m_hat if report is not None else np.ones(4), dtype=float), 3)
        mass_kg = round(report.mass_kg, 4) if report is not None and report.mass_kg is not None else vehicle.mass_kg
        x, imu, attitude, position = predicted(x, t, span_s, thrust, m_hat, mass_kg, vehicle, self.settings.control_period_s)
        t = imu.time_s
        self._predicted_state, self._predicted_time_s = x, t
        self._predicted_since_measured = True
        self._skip_next = False  # this sample is the skip
        command, report = self._controller_command(imu, attitude, position, CycleInputs(self.command_delay_s, learn=False))
        self._controller_time_s = t
        self.link.send_motors(command, int(round(t * 1e6)))
        self.controller.after_command()
        self._last_command = command
        self.summary.predicted_cycles += 1
        self.summary.cycles += 1
        self._window_cycles += 1
        if report is not None:
            self.announcer.defer(report)

    # ------------------------------------------------------------------ autopilot parameters
    def _service_params(self, now: float) -> None:
        """Start reading COM_OF_LOSS_T and COM_OBL_RC_ACT once the autopilot is heard (the link retries); then judge."""
        if self._params_checked or self.link.peer.heartbeats == 0:
            return
        if not self._params_asked:
            self._params_asked = True
            self.link.read_parameters(FAILSAFE_PARAMS)
        readout = self.link.parameters()
        if readout.finished:
            self._judge_failsafe(readout)

    def _judge_failsafe(self, readout: ParameterReadout) -> None:
        """Warn of unsafe or unread offboard-loss failsafe parameters (``readout``, finished)."""
        self._params_checked = True
        params = self.summary.autopilot_params
        params.update({n: v for n, v in readout.values.items() if n in FAILSAFE_PARAMS})
        problems = failsafe_problems(params)
        unread = [n for n in FAILSAFE_PARAMS if n not in params]
        if unread:
            problems.append(f"could not read {', '.join(unread)} from the autopilot ({readout.why_unread}): "
                            "check its offboard-loss failsafe by hand")
        if not problems:
            log.info("offboard-loss failsafe: COM_OF_LOSS_T = %g s, COM_OBL_RC_ACT = %d (%s)", params["COM_OF_LOSS_T"],
                     int(params["COM_OBL_RC_ACT"]), SAFE_LOSS_ACTIONS[int(params["COM_OBL_RC_ACT"])])
            return
        for problem in problems:
            self.summary.failsafe_warnings += 1
            message = f"WARNING unsafe for direct motor control: {problem}"
            log.warning("%s", message)
            print(message, file=self.out, flush=True)

    def _status_text(self, severity: Severity, text: str) -> None:
        """An alert for the pilot (:meth:`companion.announcer.Announcer.status_text`)."""
        self.announcer.status_text(severity, text)

    def _note_imu_stamp(self, time_s: float, arrival_s: float | None = None) -> None:
        """Note a HIGHRES_IMU time stamp and its arrival (:meth:`companion.imu_clock.ImuClock.note`)."""
        self.imu_clock.note(time_s, arrival_s)

    def _sample_lateness_s(self, time_s: float) -> float:
        """How late the autopilot sent the sample stamped ``time_s``, s (:meth:`companion.imu_clock.ImuClock.lateness_s`)."""
        return self.imu_clock.lateness_s(time_s)

    def autopilot_clock_ratio(self) -> float | None:
        """The autopilot's clock against the wall clock (:meth:`companion.imu_clock.ImuClock.clock_ratio`)."""
        return self.imu_clock.clock_ratio()

    def imu_rate_hz(self) -> float | None:
        """The HIGHRES_IMU rate, Hz (:meth:`companion.imu_clock.ImuClock.rate_hz`)."""
        return self.imu_clock.rate_hz()

    def _autopilot_in_real_time(self) -> bool:
        """The autopilot's clock runs at wall pace (a vehicle, or a simulator in real time): what the user
        declared (:attr:`AppSettings.lockstep`), never guessed from the clocks. A declared real-time
        autopilot whose clock runs CLOCK_MISMATCH_RATIO x faster or slower than the wall clock is warned
        of once (a lockstep simulator started without ``--lockstep``?); nothing else changes."""
        if self.settings.lockstep:
            return False
        ratio = self.autopilot_clock_ratio()
        if ratio is not None and not self._clock_mismatch_warned and not 1 / CLOCK_MISMATCH_RATIO < ratio < CLOCK_MISMATCH_RATIO:
            self._clock_mismatch_warned = True
            message = (f"the autopilot's clock runs {ratio:.2f} x the wall clock: a lockstep simulator? "
                       "then run the companion with --lockstep")
            log.warning("%s", message)
            print(message, file=self.out, flush=True)
            self._status_text(Severity.WARNING, f"FTC clock {ratio:.2f}x wall: lockstep?")
        return True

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
        """Count and log a refused telemetry message. It gets no answer: a lockstep autopilot flies the
        next command it receives as the answer to its own sample, so an answer to a forged sample
        would be flown; the motors hold the last command meanwhile."""
        self.rejected[exc.kind] += 1
        self.summary.telemetry_rejected += 1
        if msg.get_type() == "HIGHRES_IMU":
            self.summary.imu_refused += 1
        n = self.summary.telemetry_rejected
        if n <= 10 or n % 1000 == 0:
            log.warning("dropped telemetry (%d so far): %s", n, exc)

    def rejections(self) -> dict[str, int]:
        """Refusals so far by kind (:data:`firmware_bridge.telemetry.REJECTION_KINDS` and
        :data:`firmware_bridge.consistency.CONSISTENCY_REJECTION_KINDS`, with signing also
        :data:`firmware_bridge.link.SIGNING_REJECTION_KINDS`), the link's included."""
        counts = Counter(self.rejected)
        link_counts = self.link.rejection_counts()
        counts["wrong_source"] += link_counts.get("wrong_source", 0)
        counts["bad_frame"] += link_counts.get("bad_frame", 0)
        out = {kind: counts[kind] for kind in telemetry.REJECTION_KINDS + CONSISTENCY_REJECTION_KINDS}
        out.update({kind: n for kind, n in link_counts.items() if kind in SIGNING_REJECTION_KINDS})
        return out

    def _wanted(self) -> bool:
        """Engagement wanted: ``engage_immediately``, or the autopilot's confirmed state is armed + offboard
        (:class:`firmware_bridge.engagement.EngagementMonitor`: a disarm or mode change takes effect two
        consecutive heartbeats after it, 1-2 s on PX4's 1 Hz; one heartbeat never disengages)."""
        return self.settings.engage_immediately or self.engagement.engaged_state

    def _update_engagement(self) -> None:
        if self.engaged and not self._wanted():
            self.engaged = False
            log.info("autopilot left armed + offboard (confirmed by consecutive heartbeats): controller disengaged")
            print(f"disengaged ({self.link.peer.describe()})", file=self.out, flush=True)

    def _cycle(self, imu: ImuSample, time_usec: int, received: float) -> None:
        cpu_start = time.thread_time()
        if self._last_imu_time_s is not None:
            interval = imu.time_s - self._last_imu_time_s
            self.imu_intervals_s.append(interval)
            if self.settings.lockstep and self.engaged and interval > self.settings.telemetry_timeout_s:
                # lockstep: a loss is a gap on the vehicle's clock (the simulator flew on without this
                # process' commands), judged when the next sample shows it; then as in real time
                self._telemetry_lost(interval)
        self._last_imu_time_s = imu.time_s
        if self._lost_since_s is not None:
            self._telemetry_returned()
        if self._attitude is None or self._position is None:
            return  # no complete telemetry yet: nothing to stream
        self._last_imu_wall_s, self._last_imu = time.monotonic(), imu
        if self.engaged and self._controller_time_s is not None and imu.time_s <= self._controller_time_s + 1e-9:
            # the controller has already been driven past this sample by the prediction; a gap after
            # it is predicted on from the prediction's own state and time, never from this older one
            self.summary.imu_held_after_prediction += 1
            self.link.send_motors(self._last_command, time_usec)
            return
        self._predicted_state = self._predicted_time_s = None
        peer = self.link.peer
        wanted = self._wanted()
        if not wanted:
            self._lost_in_flight = False  # the autopilot left offboard: engaging again is a new engagement
        if not self.engaged and wanted and self._lost_in_flight:
            # back after a telemetry loss, still armed + offboard: the vehicle is flying on what the autopilot
            # holds, so re-engage at once (no rate judged across the gap: once engaged it keeps flying), at the
            # measured state of this sample, but only on an attitude and a position received after the loss:
            # until both have come, the sample is answered with the standby command (every valid HIGHRES_IMU
            # gets an answer, whatever its time stamp says: a time-stamp rule could wait for ever on a stream
            # whose stamps are forged ahead), and the next sample that finds both re-engages
            if self._attitude_seq <= self._lost_seq or self._position_seq <= self._lost_seq:
                self.summary.reengage_waits += 1
                self.link.send_motors(self._standby, time_usec)
                self._last_command = self._standby
                self.summary.cycles += 1
                self._window_cycles += 1
                return
            _, fresh = self.imu_history.carried(self._attitude, self._position, imu)
            self._engage(np.array(fresh.position_m), peer)
        elif not self.engaged and wanted and self._rate_allows_engaging():
            self._engage(np.array(self._position.position_m), peer)
        command = self._standby
        if self.engaged:
            # after predicted samples, the rate step from the last one the diagnosis saw to this measured one
            # is the prediction's error, no angular acceleration: a gap
            inputs = CycleInputs(self.command_delay_s, learn=not self._skip_next, after_gap=self._predicted_since_measured)
            self._predicted_since_measured = self._skip_next = False
            command, report = self._controller_command(
                imu, *self.imu_history.carried(self._attitude, self._position, imu), inputs)
            self._controller_time_s = imu.time_s
            if report is not None:
                self.announcer.measured(report)
        self.link.send_motors(command, time_usec)
        self._last_command = command
        if self.engaged:
            latency = time.perf_counter() - received
            self.controller.after_command()
            self.latencies_s.append(latency)
            self.cycle_cpu_s.append(time.thread_time() - cpu_start)
            if latency > self.settings.control_period_s:
                self.summary.cycles_over_period += 1
            real_time = self._autopilot_in_real_time()
            # the command acts from its arrival, about now: this long after the sample on the
            # autopilot's clock, the autopilot's own lateness in sending the sample included
            delay = latency + self._sample_lateness_s(imu.time_s)
            # told with the next sample: the controller's diagnosis models the previous command acting until
            # then (a lockstep simulator's clock waits for the command: 0)
            self.command_delay_s = delay if real_time else 0.0
            if self._skip_after_late:
                self._skip_after_late = False
                self._skip_next = True
            # at 100 Hz telemetry a 5-10 ms delay still acts within the interval, where it is modelled:
            # skipping it (the control period's bound) skipped the diagnosis at a fault's onset, when the
            # NMPC's work grows, and the fault was flown on a stale m_hat (real-time fig4_imu100)
            rate = self.imu_clock.rate_hz()
            interval = max(self.settings.control_period_s, 1.0 / rate if rate else 0.0)
            if delay > LATE_COMMAND_PERIODS * interval and real_time:
                self.summary.late_commands += 1
                self._skip_next = True
                self._skip_after_late = True
        self.summary.cycles += 1
        self._window_cycles += 1

    def _engage(self, position_m: np.ndarray, peer) -> None:
        """Engage the controller to hold ``position_m`` (inertial, z up, m); after a telemetry loss keeping its diagnosis."""
        keep = self._reengage_keeping_diagnosis
        self.controller.engage(position_m, keep_diagnosis=keep)
        self.command_delay_s = 0.0  # no command of this engagement has been sent yet
        if not keep:
            self._skip_next = False  # a diagnosis started afresh has nothing to skip
        self._reengage_keeping_diagnosis = False
        self._lost_in_flight = False
        self.engaged = True
        self.summary.engagements += 1
        print(f"engaged at {np.round(position_m, 3).tolist()} m ({peer.describe()})", file=self.out, flush=True)

    def _controller_command(self, imu, attitude, position, inputs: CycleInputs) -> tuple[np.ndarray, CycleReport | None]:
        """The controller's cycle: its command (normalised) and report; the last command and None when its
        output is unusable or it raised."""
        try:
            thrust, report = self.controller.cycle(imu, attitude, position, inputs)
            command = self.thrust_model.command(thrust)
            self.last_report = report
            return command, report
        except MotorCommandError as exc:
            reason = f"unusable controller output: {exc}"
        except Exception as exc:  # noqa: BLE001 - a flying vehicle must get a command whatever the controller does
            reason = f"controller raised {type(exc).__name__}: {exc}"
        self.summary.commands_held += 1
        n = self.summary.commands_held
        if n <= 10 or n % 1000 == 0:
            log.error("%s; re-sending the last command (%d times so far)", reason, n, exc_info=n <= 3)
        return self._last_command, None

    # ------------------------------------------------------------------ reporting
    def _print_status(self) -> None:
        now = time.monotonic()
        rate = self._window_cycles / max(now - self._window_start, 1e-9)
        self._window_cycles, self._window_start = 0, now
        parts = [f"cycles {rate:6.1f} Hz", f"link {self.link.peer.describe()}", "ENGAGED" if self.engaged else "standby"]
        if self._lost_since_s is not None:
            parts.append(f"TELEMETRY LOST {now - self._lost_since_s:.1f} s (not commanding)")
        if len(self.imu_intervals_s):
            parts.append(f"imu dt {1e3 * float(np.median(self.imu_intervals_s.recent(200))):.2f} ms")
        if len(self.latencies_s):
            recent = self.latencies_s.recent(200) * 1e3
            parts.append(f"latency {np.median(recent):.2f}/{recent.max():.2f} ms")
        s = self.summary
        if s.predicted_cycles or s.telemetry_losses:
            parts.append(f"predicted {s.predicted_cycles} losses {s.telemetry_losses}")
        if s.heartbeat_conflicts:
            parts.append(f"HEARTBEAT CONFLICTS {s.heartbeat_conflicts} (held {self.engagement.confirmed})")
        if s.inconsistencies:
            parts.append(f"INCONSISTENT {', '.join(self.consistency.contradicted()) or 'none now'} ({s.inconsistencies} episodes)")
        if s.nmpc_fallback_episodes or s.nmpc_budget_cycles:
            parts.append(f"NMPC fallback episodes {s.nmpc_fallback_episodes} ({s.nmpc_fallback_cycles} cycles"
                         f"{', now' if self.announcer.fallback_run else ''}) budget cuts {s.nmpc_budget_cycles}")
        if self.engaged and self.last_report is not None:
            parts.extend(format_report(self.last_report))
        refused = {k: n for k, n in self.rejections().items() if n}
        if refused:
            parts.append("rejected " + " ".join(f"{k}={n}" for k, n in refused.items()))
        print(" | ".join(parts), file=self.out, flush=True)

    def _finish_summary(self) -> None:
        self.summary.rejected_by_kind = self.rejections()
        self.summary.time_resyncs = self.validator.resyncs
        if self._lost_since_s is not None:
            self.summary.telemetry_lost_s += time.monotonic() - self._lost_since_s
        if len(self.latencies_s):
            lat = self.latencies_s.values() * 1e3
            self.summary.latency_median_ms = float(np.median(lat))
            self.summary.latency_p99_ms = float(np.percentile(lat, 99))
        if len(self.imu_intervals_s):
            self.summary.imu_interval_median_ms = float(np.median(self.imu_intervals_s.values())) * 1e3
        rate = self.imu_rate_hz()
        if rate is not None:
            self.summary.imu_rate_hz = rate
