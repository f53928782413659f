"""The mock autopilot: the autopilot side of the MAVLink contract around the simulated plant.

It stands where PX4 stands: it streams HEARTBEAT, LOCAL_POSITION_NED,
ATTITUDE_QUATERNION and HIGHRES_IMU (NED/FRD, :mod:`firmware_bridge.telemetry`),
receives SET_ACTUATOR_CONTROL_TARGET and applies it to the plant as motor thrusts
through the contract's thrust model (:mod:`firmware_bridge.motors`). It answers the
commands a companion or a ground station sends (SET_MESSAGE_INTERVAL, ARM_DISARM,
DO_SET_MODE offboard, REQUEST_MESSAGE / AUTOPILOT_VERSION, a minimal parameter set), so
MAVSDK discovers it and reads its telemetry.

Telemetry is sampled at the times of a :class:`~sim.streams.TelemetrySchedule`: each
stream at its rate with the scenario's jitter (``telemetry`` in the scenario; by default
all three once per control period). Between samples the plant integrates at its own rate
and holds the last command (zero-order hold, as an ESC does). In real time a scenario's
``send_delay_max_s`` sends each HIGHRES_IMU up to that long after its sampling, as PX4 does.

Two clocks:
- lockstep: the plant advances to the next sample time; there it sends the messages due
  (LOCAL_POSITION_NED, ATTITUDE_QUATERNION, HIGHRES_IMU, in that order) and, after a
  HIGHRES_IMU, waits for the SET_ACTUATOR_CONTROL_TARGET that answers it and applies it.
  A companion that stops answering does not hang the run: after ``lockstep_timeout_s``
  without an answer the plant advances at wall-clock pace, holding the last command,
  until answers come back. Interval requests are acknowledged, but the scenario's rates stay.
- real time: the plant advances with the wall clock, telemetry goes out at the requested
  rates (MAV_CMD_SET_MESSAGE_INTERVAL; the contract's STREAM_RATES_HZ until asked), at
  most the scenario's rates (what the link carries), and each command acts from its arrival
  (the link's kernel time stamp). When this process is starved (descheduled on a loaded
  machine, stopped) the simulated time does not slip: a real vehicle's physics does not
  pause. On resuming, the plant is integrated over the whole interval as PX4 would have
  flown it: each command that arrived meanwhile from its arrival time, in steps of one
  control period so that the offboard-loss failsafe acts at its time. The telemetry samples
  due in the interval cannot be sent in the past and are not sent: the companion sees a
  downlink outage of that length while its commands kept arriving. Each stall (a wake-up
  more than STALL_PERIODS control periods late) is counted in the summary (``stalls``,
  ``stall_max_s``, ``stall_total_s``, ``stall_samples_lost``) and logged.

Like PX4 it applies commands only while armed and in offboard mode, and it accepts
offboard only once a setpoint stream is running. ``auto_engage`` plays the pilot who
arms and switches to offboard once the stream has run ``auto_engage_after_s``.
Offboard loss (PX4's COM_OF_LOSS_T): with no command for ``loss_timeout_s`` the last
command is held, then the autopilot leaves offboard and applies the failsafe action
(PX4's COM_OBL_RC_ACT; both are parameters it answers and accepts): "hover" (Hold, 5):
level-hover thrust m g / 4 on every motor, open loop, this mock's stand-in for PX4's own
hold; "land" (Land, 4): AUTO.LAND, a built-in PD controller on the true state (healthy
rotors assumed, as PX4's own controllers assume them) descends at 0.5 m/s to the ground
(z = 0 m) and disarms; "cut" (Terminate, 6): motors off.

Link faults (:class:`LinkFaultSettings`, ``--cut``, ``--loss``, ``--bursts``): datagrams
are dropped on the scenario's clock, by direction ("down": autopilot to companion, "up":
companion to autopilot): outages at given times, independent random loss, and seeded
random bursts. In lockstep a dropped HIGHRES_IMU is followed by one period of wall time
(commands that arrive meanwhile are applied), so a companion sees an outage of the
simulated length; a dropped command counts as the answer for pacing.

Signing (``--signing-key``): every frame is signed and only signed frames are applied
(HEARTBEAT and RADIO_STATUS excepted), see :mod:`firmware_bridge.link`.

The mock has no ground unless the scenario gives one (``ground_z_m``: the plant records the
touchdown and stays there; the summary reports it). Until the first engagement the plant is held at its initial
state (the vehicle on a launch stand) while the scenario clock and its fault schedule
run; from then on it flies free. This file uses only the public pieces of ``sim``
(plant, sensors, scenario) and ``firmware_bridge``, never companion internals.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import random
import signal
import struct
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion import model
from companion.config import Vehicle
from companion.records import PLANT_TRUTH
from firmware_bridge import contract, telemetry
from firmware_bridge.contract import (
    DEFAULT_AUTOPILOT_URL,
    PX4_AUTO_SUB_MODE_LOITER,
    PX4_MAIN_MODE_AUTO,
    PX4_MAIN_MODE_OFFBOARD,
    PX4_MAIN_MODE_POSCTL,
    STREAM_RATES_HZ,
    TELEMETRY_MESSAGES,
    px4_custom_mode,
)
from firmware_bridge.link import LinkError, load_signing_key, open_transport
from firmware_bridge.motors import MotorCommandError, ThrustModel, decode_actuator_message
from firmware_bridge.rotations import rotation_matrix
from firmware_bridge.scheduling import pin_to_cpu, set_realtime_priority, single_threaded_blas
from firmware_bridge.transport import is_dds_url, open_link

from .plants import make_plant
from .scenario import Scenario, load_scenario
from .sensors import SensorModel
from .streams import TelemetrySchedule

__all__ = [
    "FailsafeSettings",
    "LinkFaultSettings",
    "LinkFaults",
    "AutopilotSettings",
    "AutopilotCore",
    "AutopilotSummary",
    "MockAutopilot",
    "add_run_arguments",
    "run_from_args",
]

log = logging.getLogger(__name__)

_STREAMABLE = {getattr(mavlink, f"MAVLINK_MSG_ID_{n}"): n for n in TELEMETRY_MESSAGES + ("HEARTBEAT",)}
_OUR_IDS = (0, contract.AUTOPILOT_SYSTEM_ID)  # 0: broadcast
_OUR_COMPONENTS = (0, contract.AUTOPILOT_COMPONENT_ID)
_CUSTOM_MODE_BASE = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


FAILSAFE_ACTIONS = {"land": 4, "hover": 5, "cut": 6}  # this mock's actions -> PX4 COM_OBL_RC_ACT (Land, Hold, Terminate)
_INT_PARAMS = ("COM_OBL_RC_ACT",)  # sent as PX4 sends integers: the int32's bytes in the float field
PX4_AUTO_SUB_MODE_LAND = 6
LAND_SPEED_MPS = 0.5
GROUND_Z_M = 0.0
STALL_PERIODS = 2  # real time: a wake-up this many control periods after a sample was due is a stall of this process
STALL_LOG_SIZE = 100  # the stalls whose time and length the summary lists
SLIP_AFTER_PERIODS = 4  # real time: a stall without a command arriving this far inside both its ends: the companion did not run either


@dataclass(frozen=True)
class FailsafeSettings:
    """Offboard-loss failsafe: hold the last command ``loss_timeout_s`` (PX4 COM_OF_LOSS_T), then ``action``."""

    loss_timeout_s: float = 1.0
    action: str = "hover"  # "hover" (Hold: level-hover thrust per motor), "land" (Land: PD descent) or "cut" (motors off, disarm)

    def __post_init__(self):
        if not self.loss_timeout_s > 0:
            raise ValueError(f"failsafe loss_timeout_s must be > 0, got {self.loss_timeout_s}")
        if self.action not in FAILSAFE_ACTIONS:
            raise ValueError(f"failsafe action must be one of {', '.join(FAILSAFE_ACTIONS)}, got {self.action!r}")


@dataclass(frozen=True)
class LinkFaultSettings:
    """Datagrams the simulated link drops, on the scenario's clock (s).

    ``outages``: (start_s, duration_s, direction) with direction "down" (autopilot to
    companion), "up" or "both"; ``loss_probability``: each datagram going ``loss_direction``
    ("both" by default), independently, from ``loss_start_s`` on;
    ``burst_rate_hz``, ``burst_duration_s``: outages both ways at seeded random (Poisson) times.
    """

    outages: tuple = ()
    loss_probability: float = 0.0
    loss_direction: str = "both"  # which way the random loss acts: "down", "up" or "both"
    loss_start_s: float = 0.0  # the random loss acts from this scenario time on
    burst_rate_hz: float = 0.0
    burst_duration_s: float = 0.1
    seed: int = 0

    def __post_init__(self):
        for i, outage in enumerate(self.outages):
            if len(outage) != 3 or outage[2] not in ("down", "up", "both") or not (outage[0] >= 0 and outage[1] > 0):
                raise ValueError(f"link outage {i}: expected (start_s >= 0, duration_s > 0, 'down'|'up'|'both'), got {outage!r}")
        if self.loss_direction not in ("down", "up", "both"):
            raise ValueError(f"link loss_direction: expected 'down', 'up' or 'both', got {self.loss_direction!r}")
        if not 0.0 <= self.loss_probability < 1.0:
            raise ValueError(f"link loss_probability must be in [0, 1), got {self.loss_probability}")
        if not (self.burst_rate_hz >= 0.0 and self.burst_duration_s > 0.0):
            raise ValueError(f"link bursts: rate >= 0 Hz and duration > 0 s, got {self.burst_rate_hz}, {self.burst_duration_s}")

    @property
    def active(self) -> bool:
        return bool(self.outages) or self.loss_probability > 0.0 or self.burst_rate_hz > 0.0


class LinkFaults:
    """Decides which datagrams the simulated link drops (:class:`LinkFaultSettings`); seeded."""

    def __init__(self, settings: LinkFaultSettings, duration_s: float):
        self.settings = settings
        self._rng = random.Random(settings.seed)
        self.windows = [(float(a), float(a) + float(d), w) for a, d, w in settings.outages]
        if settings.burst_rate_hz > 0.0:
            t = 0.0
            while True:
                t += self._rng.expovariate(settings.burst_rate_hz)
                if t >= duration_s:
                    break
                self.windows.append((t, t + settings.burst_duration_s, "both"))
        self.dropped = {"down": 0, "up": 0}

    def drops(self, direction: str, time_s: float) -> bool:
        """Is a datagram going ``direction`` ("down"/"up") at ``time_s`` lost? Counts it if so."""
        lost = any(a <= time_s < b and w in (direction, "both") for a, b, w in self.windows)
        if (not lost and self.settings.loss_probability > 0.0 and self.settings.loss_direction in (direction, "both")
                and time_s >= self.settings.loss_start_s):
            lost = self._rng.random() < self.settings.loss_probability
        if lost:
            self.dropped[direction] += 1
        return lost


class _FaultyTransport:
    """A link transport that loses datagrams as :class:`LinkFaults` decides, on ``clock()`` (s)."""

    _COMMAND_ID = mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET

    def __init__(self, inner, faults: LinkFaults, clock):
        self.inner, self.faults, self.clock = inner, faults, clock
        self.datagrams = inner.datagrams
        self.dropped_commands = 0  # SET_ACTUATOR_CONTROL_TARGET datagrams lost on the way up
        self.last_send_dropped = False

    @property
    def peer_address(self):
        return self.inner.peer_address

    def pin(self, address) -> None:
        self.inner.pin(address)

    def send(self, buf) -> bool:
        self.last_send_dropped = self.faults.drops("down", self.clock())
        return True if self.last_send_dropped else self.inner.send(buf)

    def recv(self, timeout_s: float):
        got = self.inner.recv(timeout_s)
        if got is not None and self.faults.drops("up", self.clock()):
            data = got[0]
            if len(data) >= 10 and data[0] == 0xFD and int.from_bytes(data[7:10], "little") == self._COMMAND_ID:
                self.dropped_commands += 1
            return None
        return got

    def close(self) -> None:
        self.inner.close()


@dataclass(frozen=True)
class AutopilotSettings:
    """How the mock autopilot runs (see the module docstring)."""

    url: str = DEFAULT_AUTOPILOT_URL
    lockstep: bool = True
    auto_engage: bool = True
    auto_engage_after_s: float = 0.1  # setpoint stream duration (scenario time) before arm + offboard
    failsafe: FailsafeSettings = field(default_factory=FailsafeSettings)
    lockstep_timeout_s: float = 0.5  # wall time to wait for an answer before advancing without
    # lockstep: take the first SET_ACTUATOR_CONTROL_TARGET after each HIGHRES_IMU as its answer, whatever
    # its time_usec, as the contract states it (an autopilot that does not match commands to samples)
    literal_contract: bool = False
    # lockstep: advance the plant no faster than this multiple of real time (1.0: a Gazebo-class
    # simulator at wall pace; 0.5: one slower than real time); 0: as fast as the answers come
    pace: float = 0.0
    wait_for_companion_s: float = 30.0  # give up when no command at all arrives in this wall time
    tlog_path: Path | None = None
    truth_path: Path | None = None  # write the true plant history (npz) here at the end
    rates_hz: dict = field(default_factory=lambda: dict(STREAM_RATES_HZ))  # real-time start-up rates
    link_faults: LinkFaultSettings = field(default_factory=LinkFaultSettings)
    signing_key_path: Path | None = None  # MAVLink 2 signing key file; None: unsigned

    def __post_init__(self):
        if not (math.isfinite(self.pace) and self.pace >= 0.0):
            raise ValueError(f"AutopilotSettings.pace must be a finite multiple of real time >= 0 (0: unpaced), got {self.pace}")
        if (self.literal_contract or self.pace > 0.0) and not self.lockstep:
            raise ValueError("AutopilotSettings.literal_contract and pace apply to lockstep only, not to --realtime")


# ----------------------------------------------------------------------------- core
def geometric_thrusts(vehicle: Vehicle, quaternion, rate_radps, accel_mps2) -> np.ndarray:
    """Rotor thrusts (4, N, within the bounds) that produce the inertial acceleration ``accel_mps2``
    (gravity included, z up): its component on the body z axis as thrust, a geometric attitude PD
    (15 rad/s, damping 0.8, yaw 0) towards the axis along it, healthy rotors' exact allocation."""
    R = rotation_matrix(quaternion)
    accel = np.asarray(accel_mps2, dtype=float)
    thrust = vehicle.mass_kg * float(accel @ R[:, 2])
    b3 = accel / np.linalg.norm(accel)
    b2 = np.cross(b3, [1.0, 0.0, 0.0])
    b2 /= np.linalg.norm(b2)
    Rd = np.column_stack([np.cross(b2, b3), b2, b3])
    E = 0.5 * (Rd.T @ R - R.T @ Rd)
    torque = -np.array(vehicle.inertia_diag) * (225.0 * np.array([E[2, 1], E[0, 2], E[1, 0]]) + 24.0 * np.asarray(rate_radps))
    u = np.linalg.solve(np.array(vehicle.allocation_matrix()), np.concatenate(([thrust], torque)))
    return np.clip(u, vehicle.thrust_min_n, vehicle.thrust_max_n)


class AutopilotCore:
    """The autopilot's state machine around the plant, without any I/O.

    ``handle(msg)`` returns the replies to a message; ``telemetry()`` the three
    messages for the current time; ``step()`` advances the plant one period.
    """

    def __init__(self, scenario: Scenario, settings: AutopilotSettings):
        self.scenario = scenario
        self.settings = settings
        self.vehicle = scenario.plant_vehicle  # what flies, which may differ from the companion's model
        self.period_s = scenario.control_period_s
        self.thrust_model = ThrustModel(self.vehicle.thrust_max_n, self.vehicle.thrust_model_factor)
        self.plant = make_plant(scenario)  # the scenario's plant.backend, flying scenario.plant_vehicle
        self.plant.reset(0.0, scenario.initial_state)
        self.sensors = SensorModel(scenario.sensors, seed=scenario.seed, gyro_range_radps=scenario.plant_vehicle.gyro_limit_radps)
        self.history = []  # (time_s, true state, true effectiveness, applied thrust N) after each engaged step, with truth_path
        self.armed = False
        self.main_mode = PX4_MAIN_MODE_POSCTL
        self.sub_mode = 0
        self.last_command: np.ndarray | None = None
        self.last_command_time_s: float | None = None
        self.stream_started_s: float | None = None
        self.engaged_at_s: float | None = None
        self.failsafe_at_s: float | None = None
        self.landed_at_s: float | None = None
        self._failsafe_action: str | None = None  # the action taken at failsafe_at_s
        self._land_target_m: np.ndarray | None = None
        self.rates_hz = dict(settings.rates_hz)  # requested (real time)
        self._now_us = 0  # the autopilot's clock, integer microseconds (the plant's time, without rounding drift)
        rates = scenario.stream_rates_hz if settings.lockstep else {n: self.streamed_rate_hz(n) for n in TELEMETRY_MESSAGES}
        self.schedule = TelemetrySchedule.for_scenario(scenario, rates)
        self.counts = {"commands": 0, "commands_rejected": 0, "commands_stale": 0, "commands_ahead": 0}
        self.state_changed = False  # set when armed/mode changed; the runner sends a heartbeat at once
        self.max_position_error_m = 0.0
        self.min_altitude_m = float(scenario.initial_state[2])
        self._reference_m = np.array(scenario.initial_state[model.POSITION])
        self._hover = np.full(4, self.vehicle.hover_thrust_n)
        self._params = {
            "COM_OF_LOSS_T": settings.failsafe.loss_timeout_s,
            "COM_OBL_RC_ACT": float(FAILSAFE_ACTIONS[settings.failsafe.action]),
            "THR_MDL_FAC": self.vehicle.thrust_model_factor,
            "MAV_SYS_ID": float(contract.AUTOPILOT_SYSTEM_ID),
            "MAV_TYPE": float(mavlink.MAV_TYPE_QUADROTOR),
            "SYS_AUTOSTART": 4001.0,
        }

    # ------------------------------------------------------------------ state
    @property
    def time_s(self) -> float:
        return self.plant.time_s

    @property
    def offboard(self) -> bool:
        return self.main_mode == PX4_MAIN_MODE_OFFBOARD

    @property
    def finished(self) -> bool:
        return self.time_s >= self.scenario.duration_s - 1e-9

    def heartbeat(self):
        """HEARTBEAT: quadrotor, PX4, custom mode enabled (+ armed flag), PX4 main mode << 16."""
        base = _CUSTOM_MODE_BASE | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
            px4_custom_mode(self.main_mode, self.sub_mode), status, 3,
        )

    def _set_state(self, armed=None, main_mode=None, sub_mode=0):
        if armed is not None and armed != self.armed:
            self.armed = armed
            self.state_changed = True
            log.info("t=%.3f s: %s", self.time_s, "armed" if armed else "disarmed")
        if main_mode is not None and (main_mode, sub_mode) != (self.main_mode, self.sub_mode):
            self.main_mode, self.sub_mode = main_mode, sub_mode
            self.state_changed = True
            log.info("t=%.3f s: main mode %d", self.time_s, main_mode)
        if self.armed and self.offboard and self.engaged_at_s is None:
            self.engaged_at_s = self.time_s

    @property
    def loss_timeout_s(self) -> float:
        """COM_OF_LOSS_T now (s): the parameter, which a PARAM_SET may change."""
        return self._params["COM_OF_LOSS_T"]

    @property
    def failsafe_action(self) -> str:
        """The action COM_OBL_RC_ACT selects now (values this mock does not fly act as Hold)."""
        value = int(self._params["COM_OBL_RC_ACT"])
        return next((name for name, v in FAILSAFE_ACTIONS.items() if v == value), "hover")

    def _stream_running(self) -> bool:
        return self.last_command_time_s is not None and self.time_s - self.last_command_time_s < self.loss_timeout_s

    # ------------------------------------------------------------------ telemetry
    @property
    def now_us(self) -> int:
        """The autopilot's clock (integer microseconds): the time of the plant's state."""
        return self._now_us

    def streamed_rate_hz(self, name: str) -> float:
        """Real time: the rate ``name`` goes out at, the requested one up to what the scenario's link carries (Hz)."""
        requested = self.rates_hz.get(name, 0.0)
        cap = self.scenario.link_rates_hz.get(name)
        return requested if cap is None else min(requested, cap)

    def telemetry(self, names=TELEMETRY_MESSAGES) -> dict:
        """The messages ``names`` (default all three) sampled now, by name, in TELEMETRY_MESSAGES (sending) order."""
        t, x = self._now_us / 1e6, self.plant.state
        out = {}
        if "HIGHRES_IMU" in names:  # noise drawn in this order (the runner's): the seeded sequence
            out["HIGHRES_IMU"] = telemetry.encode_highres_imu(self.sensors.imu(t, x, self.plant.specific_force_mps2))
        if "ATTITUDE_QUATERNION" in names:
            out["ATTITUDE_QUATERNION"] = telemetry.encode_attitude_quaternion(self.sensors.attitude(t, x))
        if "LOCAL_POSITION_NED" in names:
            out["LOCAL_POSITION_NED"] = telemetry.encode_local_position_ned(self.sensors.position(t, x))
        return {name: out[name] for name in TELEMETRY_MESSAGES if name in out}

    # ------------------------------------------------------------------ messages
    def handle(self, msg) -> list:
        """Process one received message; returns the reply messages (possibly none)."""
        mtype = msg.get_type()
        if mtype == contract.COMMAND_MESSAGE:
            self.accept_command(msg)
            return []
        if mtype == "COMMAND_LONG":
            if msg.target_system not in _OUR_IDS or msg.target_component not in _OUR_COMPONENTS:
                return []
            return self._command(msg)
        if mtype == "PARAM_REQUEST_LIST":
            names = sorted(self._params)
            return [self._param_value(n, i, len(names)) for i, n in enumerate(names)]
        if mtype == "PARAM_REQUEST_READ":
            names = sorted(self._params)
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            name = name.rstrip("\x00")
            if msg.param_index >= 0 and msg.param_index < len(names):
                name = names[msg.param_index]
            if name in self._params:
                return [self._param_value(name, names.index(name), len(names))]
            return []
        if mtype == "PARAM_SET":
            names = sorted(self._params)
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace").rstrip("\x00")
            value = msg.param_value
            if name in _INT_PARAMS:
                value = float(struct.unpack("<i", struct.pack("<f", value))[0])
            if name in self._params and math.isfinite(value) and (name != "COM_OF_LOSS_T" or value > 0):
                self._params[name] = float(value)
                return [self._param_value(name, names.index(name), len(names))]
            return []
        return []

    def accept_command(self, msg) -> bool:
        """Store a SET_ACTUATOR_CONTROL_TARGET as the latest command; False if rejected."""
        if msg.target_system not in _OUR_IDS or msg.target_component not in _OUR_COMPONENTS:
            return False
        try:
            command = decode_actuator_message(msg)
        except MotorCommandError as exc:
            self.counts["commands_rejected"] += 1
            log.warning("rejected command at t=%.3f s: %s", self.time_s, exc)
            return False
        self.counts["commands"] += 1
        self.last_command = command
        self.last_command_time_s = self.time_s
        if self.stream_started_s is None:
            self.stream_started_s = self.time_s
        return True

    def _ack(self, command, result):
        return mavlink.MAVLink_command_ack_message(command, result, 0, 0, 0, 0)

    def _param_value(self, name, index, count):
        if name in _INT_PARAMS:  # as PX4: an INT32 parameter's bytes in the float field
            value = struct.unpack("<f", struct.pack("<i", int(self._params[name])))[0]
            return mavlink.MAVLink_param_value_message(name.encode(), value, mavlink.MAV_PARAM_TYPE_INT32, count, index)
        return mavlink.MAVLink_param_value_message(
            name.encode(), float(self._params[name]), mavlink.MAV_PARAM_TYPE_REAL32, count, index
        )

    def _command(self, msg) -> list:
        cmd = msg.command
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(msg.param1), msg.param2
            name = _STREAMABLE.get(msg_id)
            if name is None:
                return [self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED)]
            if name != "HEARTBEAT":
                if interval_us < 0:
                    self.rates_hz[name] = 0.0
                elif interval_us == 0:
                    self.rates_hz[name] = STREAM_RATES_HZ[name]
                else:
                    self.rates_hz[name] = 1e6 / interval_us
                if not self.settings.lockstep:
                    self.schedule.set_rate(name, self.streamed_rate_hz(name), self._now_us)
            return [self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)]
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = msg.param1 >= 0.5
            if arm and not self._stream_running() and not self.armed:
                # PX4 arms without a stream too, but this mock only flies under offboard control
                log.info("arming accepted without a setpoint stream (motors apply hover thrust until offboard)")
            self._set_state(armed=arm)
            return [self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)]
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            base, main = int(msg.param1), int(msg.param2)
            if not base & _CUSTOM_MODE_BASE:
                return [self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED)]
            if main == PX4_MAIN_MODE_OFFBOARD and not self._stream_running():
                return [self._ack(cmd, mavlink.MAV_RESULT_DENIED)]  # as PX4: no setpoint stream, no offboard
            self._set_state(main_mode=main, sub_mode=int(msg.param3))
            return [self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED)]
        if cmd in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            wanted = int(msg.param1) if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE else mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            reply = self._requested_message(wanted)
            if reply is None:
                return [self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED)]
            return [self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED), reply]
        return [self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED)]

    def _requested_message(self, msg_id):
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE  # as PX4
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            )
            version = (1 << 24) | (13 << 16) | (0 << 8) | 255  # reports itself as a PX4 v1.13.0 release
            return mavlink.MAVLink_autopilot_version_message(
                caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4D4F434B, [0] * 18
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        return None

    # ------------------------------------------------------------------ plant
    def warm_up(self) -> None:
        """Make the plant load (or build) its integrator now rather than at the first engaged period."""
        self.plant.step(self._hover, self.period_s)
        self.plant.reset(0.0, self.scenario.initial_state)

    def applied_thrust_n(self) -> np.ndarray:
        """Motor thrusts (N) the autopilot applies now; runs the offboard-loss failsafe."""
        if self.offboard and self.armed:
            timeout = self.loss_timeout_s
            if self.last_command is not None and self.time_s - self.last_command_time_s <= timeout + 1e-9:
                return self.thrust_model.thrust_n(self.last_command)
            action = self.failsafe_action
            self.failsafe_at_s, self._failsafe_action = self.time_s, action
            log.warning("t=%.3f s: offboard setpoints lost for > %.3f s: failsafe '%s'", self.time_s, timeout, action)
            if action == "cut":
                self._set_state(armed=False, main_mode=PX4_MAIN_MODE_AUTO, sub_mode=PX4_AUTO_SUB_MODE_LOITER)
            elif action == "land":
                self._land_target_m = np.array(self.plant.state[model.POSITION])
                self._set_state(main_mode=PX4_MAIN_MODE_AUTO, sub_mode=PX4_AUTO_SUB_MODE_LAND)
            else:
                self._set_state(main_mode=PX4_MAIN_MODE_AUTO, sub_mode=PX4_AUTO_SUB_MODE_LOITER)
        if not self.armed:
            return np.zeros(4)
        if self.failsafe_at_s is not None and self._failsafe_action == "cut":
            return np.zeros(4)
        if self.main_mode == PX4_MAIN_MODE_AUTO and self.sub_mode == PX4_AUTO_SUB_MODE_LAND and self._land_target_m is not None:
            return self._land_thrust_n()
        return self._hover.copy()  # armed, not offboard: this mock's stand-in for PX4's own hold

    def _land_thrust_n(self) -> np.ndarray:
        """AUTO.LAND: hold the failsafe's north/west position, descend at LAND_SPEED_MPS (PD on the true state,
        geometric attitude PD, healthy allocation: a fault the companion was flying is not known here)."""
        v, x = self.vehicle, self.plant.state
        p, vel = x[model.POSITION], x[model.VELOCITY]
        accel = np.array([
            -4.0 * (p[0] - self._land_target_m[0]) - 3.2 * vel[0],
            -4.0 * (p[1] - self._land_target_m[1]) - 3.2 * vel[1],
            -3.2 * (vel[2] + LAND_SPEED_MPS) + v.gravity_mps2,
        ])
        return geometric_thrusts(v, x[model.QUATERNION], x[model.RATE], accel)


    def maybe_auto_engage(self) -> None:
        """Play the pilot: arm and switch to offboard once the setpoint stream has run long enough."""
        if (
            self.settings.auto_engage and self.engaged_at_s is None and self.stream_started_s is not None
            and self._stream_running() and self.time_s - self.stream_started_s >= self.settings.auto_engage_after_s - 1e-9
        ):
            self._set_state(armed=True, main_mode=PX4_MAIN_MODE_OFFBOARD)

    def advance_to_us(self, t_us: int) -> None:
        """Advance the plant to ``t_us`` (integer microseconds) holding the applied thrust; no-op if not later."""
        if t_us > self._now_us:
            self.step((t_us - self._now_us) / 1e6)
            self._now_us = t_us

    def catch_up_to_us(self, t_us: int) -> None:
        """Advance to ``t_us`` (integer microseconds) in steps of at most one control period, so that the
        offboard-loss failsafe and the auto-engagement are judged every period of a long interval."""
        period_us = round(self.period_s * 1e6)
        while t_us > self._now_us:
            self.advance_to_us(min(t_us, self._now_us + period_us))

    def step(self, duration_s: float | None = None) -> None:
        """Advance the plant ``duration_s`` (default one control period) with the applied thrust."""
        duration_s = self.period_s if duration_s is None else duration_s
        self._now_us += round(duration_s * 1e6)
        self.maybe_auto_engage()
        thrust = self.applied_thrust_n()
        if self.engaged_at_s is None:
            # on the launch stand: the scenario clock runs, the vehicle does not move
            self.plant.reset(self.time_s + duration_s, self.scenario.initial_state)
            return
        if self.landed_at_s is not None:  # on the ground, disarmed
            self.plant.reset(self.time_s + duration_s, self.plant.state)
            return
        self.plant.step(thrust, duration_s)
        x = self.plant.state
        if self._land_target_m is not None and self.armed and float(x[2]) <= GROUND_Z_M:
            self.landed_at_s = self.plant.time_s
            log.warning("t=%.3f s: landed at %s m: disarmed", self.landed_at_s, np.round(x[model.POSITION], 3).tolist())
            x = np.array(x)
            x[model.VELOCITY], x[model.RATE] = 0.0, 0.0
            self.plant.reset(self.plant.time_s, x)
            self._set_state(armed=False)
        if self.settings.truth_path is not None:  # kept only when asked for: a long flight's list would grow without bound
            self.history.append((self.plant.time_s, x, self.plant.effectiveness, thrust))
        self.max_position_error_m = max(self.max_position_error_m, float(np.linalg.norm(x[model.POSITION] - self._reference_m)))
        self.min_altitude_m = min(self.min_altitude_m, float(x[2]))


# ----------------------------------------------------------------------------- summary
@dataclass
class AutopilotSummary:
    """What happened in a run; printed at the end and available as JSON."""

    scenario: str
    mode: str
    sim_time_s: float
    wall_time_s: float
    cycles: int
    commands: int
    commands_rejected: int
    commands_stale: int
    lockstep_timeouts: int
    missed_cycles: int
    engaged_at_s: float | None
    failsafe_at_s: float | None
    failsafe_action: str | None
    landed_at_s: float | None
    max_position_error_m: float
    min_altitude_m: float
    final_position_m: list
    final_tilt_deg: float
    final_effectiveness: list
    command_round_trip_median_ms: float | None
    command_round_trip_p99_ms: float | None
    touchdown: dict | None = None  # the plant's first ground contact (scenario ground_z_m)
    commands_ahead: int = 0  # lockstep: commands for a time not reached yet (a companion's prediction), ignored
    dropped_down: int = 0  # datagrams the simulated link lost, autopilot -> companion
    dropped_up: int = 0  # and companion -> autopilot
    rejected_by_signing: dict = field(default_factory=dict)
    stalls: int = 0  # real time: this process starved for more than STALL_PERIODS control periods
    stall_total_s: float = 0.0  # their total length, s (caught up: the telemetry of that time not sent; or slipped)
    stall_max_s: float = 0.0  # the longest, s
    stall_samples_lost: int = 0  # HIGHRES_IMU samples due during the caught-up stalls, not sent
    stall_log: list = field(default_factory=list)  # [scenario time s at the wake-up, length s, slipped 0/1] of the first STALL_LOG_SIZE stalls
    slips: int = 0  # stalls in which no command arrived (the whole machine frozen): the simulated time slipped
    slipped_s: float = 0.0  # simulated time lost to them, s (sim_time_s falls short of the wall time by this)

    def table(self) -> str:
        rows = [(k, v) for k, v in asdict(self).items()]
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{width}}  {_fmt(v)}" for k, v in rows)

    def to_json(self) -> str:
        return json.dumps(asdict(self))


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"  # nested: the stall log
    return str(v)


# ----------------------------------------------------------------------------- runner
class MockAutopilot:
    """Runs an :class:`AutopilotCore` on a MAVLink (or DDS, ``dds:`` URL) link in lockstep or real time."""

    def __init__(self, scenario: Scenario, settings: AutopilotSettings):
        self.core = AutopilotCore(scenario, settings)
        self.settings = settings
        key = load_signing_key(settings.signing_key_path) if settings.signing_key_path is not None else None
        if is_dds_url(settings.url) and (key is not None or settings.link_faults.active):
            raise LinkError(f"link {settings.url!r}: signing and simulated link faults are MAVLink's only, not DDS's")
        self.link = open_link(
            settings.url, role="autopilot", system_id=contract.AUTOPILOT_SYSTEM_ID, component_id=contract.AUTOPILOT_COMPONENT_ID,
            peer_system=contract.COMPANION_SYSTEM_ID, peer_component=contract.COMPANION_COMPONENT_ID,
            heartbeat=self.core.heartbeat, tlog_path=settings.tlog_path,
            source_filter=False,  # like PX4, it serves any ground station as well as the companion
            signing_key=key,
        )
        self.faults = LinkFaults(settings.link_faults, scenario.duration_s) if settings.link_faults.active else None
        self._transport: _FaultyTransport | None = None
        self._stop = False
        self._cycles = 0
        self._lockstep_timeouts = 0
        self._round_trips_s = deque(maxlen=100_000)
        self._imu_sent: dict[int, float] = {}  # time_usec -> perf_counter when sent (real time)
        self._first_usec: int | None = None  # time_usec of the first HIGHRES_IMU sent
        self._last_answered_usec = -1
        self._unanswered_usec: list[int] = []  # real time: samples still unanswered when the next went out
        self._stalls = 0  # real time: times this process woke more than STALL_PERIODS periods late
        self._stall_total_s = 0.0
        self._stall_max_s = 0.0
        self._stall_samples_lost = 0  # HIGHRES_IMU samples due during the stalls, not sent
        self._stall_log: list[list[float]] = []
        self._slips = 0  # stalls in which the companion did not run either: the simulated time slipped
        self._slipped_s = 0.0

    def stop(self, *_args) -> None:
        """Ask the run loop to finish (signal-handler safe)."""
        self._stop = True

    # ------------------------------------------------------------------ I/O helpers
    def _dispatch(self, msg, expected_usec=None) -> bool:
        """Handle one message; True if it is the command answering ``expected_usec``."""
        core = self.core
        answered = False
        if msg.get_type() == contract.COMMAND_MESSAGE:
            if self.settings.literal_contract and expected_usec is not None:
                return self.core.accept_command(msg)
            sent = self._imu_sent.pop(msg.time_usec, None)
            if sent is not None:
                self._round_trips_s.append(time.perf_counter() - sent)
                self._last_answered_usec = max(self._last_answered_usec, msg.time_usec)
            if expected_usec is not None and self._first_usec is not None and self._first_usec <= msg.time_usec < expected_usec:
                core.counts["commands_stale"] += 1  # answers an earlier cycle: arrived too late
                return False
            if expected_usec is not None and msg.time_usec > expected_usec:
                # lockstep: a command for a time not reached yet is a companion's prediction made
                # while this process stalled; the answer to the sample sent is what counts
                core.counts["commands_ahead"] += 1
                return False
            answered = core.accept_command(msg)
        else:
            for reply in core.handle(msg):
                self.link.send(reply)
        self._flush_state_change()
        return answered

    def _flush_state_change(self):
        if self.core.state_changed:
            self.core.state_changed = False
            self.link.send(self.core.heartbeat())

    def _send_telemetry(self, names=TELEMETRY_MESSAGES, msgs=None):
        """Sample and send ``names`` now (or send ``msgs``, sampled before); returns the time (us) of the
        HIGHRES_IMU sent, or None."""
        msgs = self.core.telemetry(names) if msgs is None else msgs
        for name in TELEMETRY_MESSAGES:
            if name in msgs:
                self.link.send(msgs[name])
        usec = None
        if "HIGHRES_IMU" in msgs:
            usec = msgs["HIGHRES_IMU"].time_usec
            if len(self._imu_sent) > 64:  # unanswered samples: forget the oldest
                for k in sorted(self._imu_sent)[:-32]:
                    del self._imu_sent[k]
            self._imu_sent[usec] = time.perf_counter()
            if self._first_usec is None:
                self._first_usec = usec
        return usec

    # ------------------------------------------------------------------ run
    def run(self) -> AutopilotSummary:
        """Connect, fly the scenario, close; returns the summary."""
        blas = single_threaded_blas()  # the plant shares the machine with the companion's loop
        self.core.warm_up()
        # what is built so far lives for the whole run: out of the collector's sight, so that a full
        # collection does not walk it in the middle of a period (as the companion does)
        gc.collect()
        gc.freeze()
        wall0 = time.monotonic()
        if self.faults is not None:
            self._transport = _FaultyTransport(open_transport(self.settings.url), self.faults, lambda: self.core.time_s)
            self.link.connect(self._transport)
        else:
            self.link.connect()
        try:
            if self.settings.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.link.close()
            blas.restore_original_limits()
            if self.settings.truth_path is not None:
                self._save_truth(self.settings.truth_path)
        return self._summary(time.monotonic() - wall0)

    def _save_truth(self, path) -> None:
        """The plant's true history (paper frames, SI), for metrics: only the simulator knows it."""
        h = self.core.history
        PLANT_TRUTH.write(
            path,
            time_s=[r[0] for r in h],
            state=[r[1] for r in h],
            effectiveness=[r[2] for r in h],
            applied_thrust_n=[r[3] for r in h],
            reference_position_m=self.core._reference_m,
        )

    def _run_lockstep(self):
        core = self.core
        imu_period_s = 1.0 / core.schedule.rate_hz("HIGHRES_IMU")
        end_us = round(core.scenario.duration_s * 1e6)
        waiting_since = time.monotonic()
        # until the companion's first command: re-send the first sample (it may not be listening yet). What of
        # it was due is taken off the schedule, so that once answered it is not sent again (a repeat is
        # refused, unanswered). It holds all three streams, those due later too (a jittered schedule may start
        # one after the others): the companion answers a complete sample only. Sampled once: however long the
        # companion takes to start, the sensors' seeded noise draws the same
        due = core.schedule.pop_due(core.now_us)
        first_msgs = core.telemetry(TELEMETRY_MESSAGES)
        while not self._stop and core.last_command is None:
            if time.monotonic() - waiting_since > self.settings.wait_for_companion_s:
                log.error("no SET_ACTUATOR_CONTROL_TARGET within %.1f s: giving up", self.settings.wait_for_companion_s)
                return
            usec = self._send_telemetry(msgs=first_msgs)
            self._wait_for_answer(usec, 0.2)
        if "HIGHRES_IMU" in due:
            self._cycles += 1  # the first sample, answered: a cycle like the others
        lost = False
        paced_from = (time.monotonic(), core.now_us)
        while not self._stop and not core.finished:
            if self.settings.pace > 0.0:
                due = paced_from[0] + (core.now_us - paced_from[1]) * 1e-6 / self.settings.pace
                time.sleep(max(0.0, due - time.monotonic()))
            t_us = core.schedule.next_us()
            if t_us is None or t_us >= end_us:
                core.advance_to_us(end_us)
                self._flush_state_change()
                break
            core.advance_to_us(t_us)
            self._flush_state_change()
            usec = self._send_telemetry(core.schedule.pop_due(t_us))
            if usec is None:
                continue
            self._cycles += 1
            if self._transport is not None and self._transport.last_send_dropped:
                self._pass_wall_time(imu_period_s)  # the sample was lost: the companion sees a gap in real time
                continue
            answered = self._wait_for_answer(usec, imu_period_s if lost else self.settings.lockstep_timeout_s)
            if not answered:
                self._lockstep_timeouts += 1
                if not lost:
                    log.warning("t=%.3f s: no answer within %.3f s: advancing at wall-clock pace", core.time_s, self.settings.lockstep_timeout_s)
            lost = not answered

    def _wait_for_answer(self, usec, timeout_s) -> bool:
        deadline = time.monotonic() + timeout_s
        dropped = self._transport.dropped_commands if self._transport is not None else 0
        while not self._stop:
            if self._transport is not None and self._transport.dropped_commands > dropped:
                return True  # the answer was lost on the way: for pacing it came
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            # with link faults: short receives, so that an answer lost on the way is noticed at once
            msg = self.link.recv(remaining if self._transport is None else min(remaining, 0.002))
            if msg is None:
                if self._transport is None:
                    return False
                continue
            if self._dispatch(msg, usec):
                return True
        return False

    def _pass_wall_time(self, duration_s: float) -> None:
        """Lockstep after a lost sample: let ``duration_s`` of wall time pass, applying what arrives."""
        deadline = time.monotonic() + duration_s
        while not self._stop:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            msg = self.link.recv(remaining)
            if msg is not None:
                self._dispatch(msg)

    def _arrival_us(self, t_wall0: float) -> int:
        """The autopilot-clock time (us) the last received message arrived at: the link's kernel time
        stamp (CLOCK_REALTIME) on the wall clock ``t_wall0`` starts (perf_counter s), never later than now."""
        now = time.perf_counter()
        arrival_ns = getattr(self.link, "last_arrival_ns", 0)
        at = arrival_ns * 1e-9 - (time.time() - now) if arrival_ns else now
        return round((min(at, now) - t_wall0) * 1e6)

    def _run_realtime(self):
        """The real-time loop: the plant follows the wall clock and each command acts from its arrival.

        When this process is starved (descheduled, stopped) while the companion kept running (its
        commands kept arriving), the vehicle's physics does not pause, as a real one's does not: on
        resuming, the plant is integrated over the whole interval, each command that arrived meanwhile
        applied from its arrival time (the link's kernel time stamp), in steps of one control period so
        that the offboard-loss failsafe acts at its time, as PX4 would have. The telemetry samples due
        in the interval were never sent: the companion sees a downlink outage of that length (the
        uplink kept working). When no command arrived inside the interval, SLIP_AFTER_PERIODS periods
        clear of either end (the companion's reaction to the last sample, and a command it sent on
        resuming a moment before this process), the companion did not run either: the whole
        machine was frozen (a virtual machine descheduled by its host), which no real vehicle, whose
        autopilot and companion are separate computers, goes through. Then the simulated time slips,
        as Gazebo's does at a real-time factor below 1: the plant resumes where it stopped and the
        interval is counted as slipped. Each stall (woken more than STALL_PERIODS control periods
        after a sample was due) is counted, with its length, the samples not sent and whether it slipped."""
        core, period = self.core, self.core.period_s
        period_us = round(period * 1e6)
        end_us = round(core.scenario.duration_s * 1e6)
        t_wall0 = time.perf_counter() - core.now_us / 1e6  # the wall time (perf_counter s) of simulated time 0
        last_imu_usec = None
        pending = None  # (message, arrival us) received but arrived after the sample time due
        send_delay_max_s = core.scenario.telemetry.send_delay_max_s
        send_rng = np.random.default_rng((core.scenario.seed, 0x5E4D))

        def wall_us():
            return round((time.perf_counter() - t_wall0) * 1e6)

        while not self._stop and not core.finished:
            # the plant advances at least once per control period (the failsafe runs there)
            target_us = min(core.now_us + period_us, end_us)
            t_due = core.schedule.next_us()
            if t_due is not None:
                target_us = min(target_us, max(t_due, core.now_us))
            while not self._stop:
                if pending is None:
                    remaining = t_wall0 + target_us / 1e6 - time.perf_counter()
                    if remaining <= 0:
                        break
                    msg = self.link.recv(remaining)
                    if msg is None:
                        continue
                    pending = (msg, self._arrival_us(t_wall0))
                msg, at_us = pending
                if at_us > target_us:
                    break  # arrived after the sample time due: it acts from its arrival, after the sample
                pending = None
                core.catch_up_to_us(at_us)  # the previous command acted until it arrived
                self._dispatch(msg)
            now_us = min(wall_us(), end_us)
            late_us = now_us - target_us
            stalled = late_us > STALL_PERIODS * period_us
            # everything that arrived while the plant was behind the wall clock, each from its arrival
            backlog = []
            while not self._stop:
                if pending is None:
                    msg = self.link.recv(0.0)
                    if msg is None:
                        break
                    pending = (msg, self._arrival_us(t_wall0))
                if pending[1] > now_us:
                    break
                backlog.append(pending)
                pending = None
            margin_us = SLIP_AFTER_PERIODS * period_us
            companion_ran = any(m.get_type() == contract.COMMAND_MESSAGE and target_us + margin_us < at < now_us - margin_us
                                for m, at in backlog)
            if stalled and late_us > 2 * margin_us and not companion_ran:
                # the whole machine was frozen: the simulated time slips by the interval (see the docstring)
                t_wall0 += late_us / 1e6
                self._note_stall(late_us, core.schedule, target_us, slipped=True)
                for msg, _ in backlog:
                    self._dispatch(msg)  # from where the plant stopped
                now_us = target_us
            else:
                if stalled:
                    self._note_stall(late_us, core.schedule, now_us, slipped=False)
                for msg, at_us in backlog:
                    core.catch_up_to_us(min(at_us, end_us))
                    self._dispatch(msg)
            core.catch_up_to_us(max(target_us, now_us))
            due = core.schedule.pop_due(core.now_us)
            if "HIGHRES_IMU" in due and last_imu_usec is not None and last_imu_usec in self._imu_sent:
                self._imu_sent.pop(last_imu_usec)
                self._unanswered_usec.append(last_imu_usec)  # not answered before the next sample
            if due:
                if "HIGHRES_IMU" in due and send_delay_max_s > 0.0:
                    time.sleep(send_rng.uniform(0.0, send_delay_max_s))  # sent late, stamped at its sampling
                usec = self._send_telemetry(due)
                if usec is not None:
                    last_imu_usec = usec
                    self._cycles += 1
            self._flush_state_change()

    def _note_stall(self, late_us: int, schedule: TelemetrySchedule, now_us: int, slipped: bool) -> None:
        """Count a stall of this process ``late_us`` long: caught up (the HIGHRES_IMU samples due in it not
        sent) or, when the companion did not run either, ``slipped``."""
        self._stalls += 1
        self._stall_total_s += late_us / 1e6
        self._stall_max_s = max(self._stall_max_s, late_us / 1e6)
        if slipped:
            self._slips += 1
            self._slipped_s += late_us / 1e6
        else:
            rate = schedule.rate_hz("HIGHRES_IMU")
            self._stall_samples_lost += int(late_us / 1e6 * rate) if rate > 0 else 0
        if len(self._stall_log) < STALL_LOG_SIZE:
            self._stall_log.append([now_us / 1e6, late_us / 1e6, int(slipped)])
        if self._stalls <= 10 or self._stalls % 100 == 0:
            what = ("no command arrived meanwhile (the companion did not run either): the simulated time slipped"
                    if slipped else "the plant caught up with the wall clock, each command applied from its arrival; "
                    "the telemetry of that time was not sent")
            log.warning("t=%.3f s: this process was starved for %.3f s (stall %d): %s", now_us / 1e6, late_us / 1e6,
                        self._stalls, what)

    def _summary(self, wall_s) -> AutopilotSummary:
        core = self.core
        x = core.plant.state
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * model.tilt_measure(x[model.QUATERNION])))))
        rt = np.array(self._round_trips_s) * 1e3
        return AutopilotSummary(
            scenario=core.scenario.name,
            mode="lockstep" if self.settings.lockstep else "realtime",
            sim_time_s=core.time_s,
            wall_time_s=wall_s,
            cycles=self._cycles,
            commands=core.counts["commands"],
            commands_rejected=core.counts["commands_rejected"],
            commands_stale=core.counts["commands_stale"],
            lockstep_timeouts=self._lockstep_timeouts,
            # a cycle is missed if its answer came late or never while the companion was
            # streaming (unanswered samples after its last answer are a stopped stream, not misses)
            missed_cycles=sum(1 for u in self._unanswered_usec if u < self._last_answered_usec),
            engaged_at_s=core.engaged_at_s,
            failsafe_at_s=core.failsafe_at_s,
            failsafe_action=core._failsafe_action,
            landed_at_s=core.landed_at_s,
            max_position_error_m=core.max_position_error_m,
            min_altitude_m=core.min_altitude_m,
            final_position_m=[float(v) for v in x[model.POSITION]],
            final_tilt_deg=tilt,
            final_effectiveness=[float(v) for v in core.plant.effectiveness],
            command_round_trip_median_ms=float(np.median(rt)) if rt.size else None,
            command_round_trip_p99_ms=float(np.percentile(rt, 99)) if rt.size else None,
            touchdown=core.plant.touchdown,
            commands_ahead=core.counts["commands_ahead"],
            dropped_down=self.faults.dropped["down"] if self.faults is not None else 0,
            dropped_up=self.faults.dropped["up"] if self.faults is not None else 0,
            stalls=self._stalls,
            stall_total_s=self._stall_total_s,
            stall_max_s=self._stall_max_s,
            stall_samples_lost=self._stall_samples_lost,
            stall_log=self._stall_log,
            slips=self._slips,
            slipped_s=self._slipped_s,
            rejected_by_signing=(
                {k: getattr(self.link.stats, k) for k in ("unsigned", "bad_signature", "replayed")}
                if getattr(self.link, "signing", None) is not None else {}  # a DDS link has none
            ),
        )


# ----------------------------------------------------------------------------- CLI
def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``python -m sim run`` (sim/__main__.py adds them to its sub-parser)."""
    parser.add_argument("--scenario", required=True, help="scenario YAML file or packaged name (e.g. fig4)")
    clock = parser.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", dest="lockstep", action="store_true", default=True, help="wait for each command (default)")
    clock.add_argument("--realtime", dest="lockstep", action="store_false", help="advance with the wall clock")
    parser.add_argument("--connect", default=DEFAULT_AUTOPILOT_URL, help=f"link URL (default {DEFAULT_AUTOPILOT_URL}; dds://?domain=0&namespace= for PX4 v1.14+'s DDS topics)")
    parser.add_argument("--tlog", type=Path, default=None, help="record all traffic to this .tlog")
    parser.add_argument("--no-auto-engage", dest="auto_engage", action="store_false", help="wait for ARM and DO_SET_MODE commands")
    parser.add_argument("--loss-timeout", type=float, default=1.0, help="offboard loss timeout, s (PX4 COM_OF_LOSS_T)")
    parser.add_argument("--failsafe", choices=tuple(FAILSAFE_ACTIONS), default="hover",
                        help="action after offboard loss (PX4 COM_OBL_RC_ACT): hover = Hold, land = Land, cut = Terminate")
    parser.add_argument("--lockstep-timeout", type=float, default=0.5, help="wall time to wait for a command, s")
    parser.add_argument("--literal-contract", action="store_true",
                        help="lockstep: take the first command after each HIGHRES_IMU as its answer, whatever its time_usec")
    parser.add_argument("--pace", type=float, default=0.0, metavar="X",
                        help="lockstep: advance no faster than X times real time (0: as fast as the answers come)")
    parser.add_argument("--wait-for-companion", type=float, default=30.0, help="give up after this long without any command, s")
    parser.add_argument("--summary-json", type=Path, default=None, help="also write the summary here as JSON")
    parser.add_argument("--truth", type=Path, default=None, help="write the true plant history (npz) here")
    parser.add_argument("--rt-priority", type=int, default=None, help="run under SCHED_FIFO at this priority (1..99; Linux, root)")
    parser.add_argument("--cpu", type=int, default=None, help="run on this CPU only (Linux)")
    parser.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                        help="MAVLink 2 signing: 32-byte key file (raw or 64 hex digits); sign everything, apply only signed frames")
    parser.add_argument("--cut", nargs=3, action="append", default=[], metavar=("START_S", "DURATION_S", "DIRECTION"),
                        help="simulated link outage on the scenario clock; DIRECTION down (telemetry), up (commands) or both; repeatable")
    parser.add_argument("--loss", type=float, default=0.0, metavar="P", help="simulated random loss of each datagram (0..1)")
    parser.add_argument("--loss-direction", choices=("down", "up", "both"), default="both",
                        help="which way --loss acts: down (telemetry), up (commands) or both (default)")
    parser.add_argument("--loss-after", type=float, default=0.0, metavar="S", help="--loss acts from this scenario time on, s")
    parser.add_argument("--bursts", type=float, nargs=2, default=(0.0, 0.1), metavar=("RATE_HZ", "DURATION_S"),
                        help="simulated outages both ways at seeded random times: mean rate and length")
    parser.add_argument("--link-seed", type=int, default=0, help="seed of the simulated link's random loss and bursts")


def run_from_args(args: argparse.Namespace) -> int:
    """Run the mock autopilot from parsed :func:`add_run_arguments` options; prints the summary."""
    scenario = load_scenario(args.scenario)
    try:
        outages = tuple((float(a), float(d), w) for a, d, w in args.cut)
    except ValueError:
        raise ValueError(f"--cut: expected START_S DURATION_S DIRECTION with numbers, got {args.cut}") from None
    faults = LinkFaultSettings(outages=outages, loss_probability=args.loss, loss_direction=args.loss_direction,
                               loss_start_s=args.loss_after,
                               burst_rate_hz=args.bursts[0],
                               burst_duration_s=args.bursts[1], seed=args.link_seed)
    if args.signing_key is not None:
        load_signing_key(args.signing_key)  # a bad key file fails before the flight
    settings = AutopilotSettings(
        url=args.connect,
        lockstep=args.lockstep,
        auto_engage=args.auto_engage,
        failsafe=FailsafeSettings(loss_timeout_s=args.loss_timeout, action=args.failsafe),
        lockstep_timeout_s=args.lockstep_timeout,
        literal_contract=args.literal_contract,
        pace=args.pace,
        wait_for_companion_s=args.wait_for_companion,
        tlog_path=args.tlog,
        truth_path=args.truth,
        link_faults=faults,
        signing_key_path=args.signing_key,
    )
    if args.rt_priority is not None:
        set_realtime_priority(args.rt_priority)
    if args.cpu is not None:
        pin_to_cpu(args.cpu)
    autopilot = MockAutopilot(scenario, settings)
    previous = {s: signal.signal(s, autopilot.stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = autopilot.run()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    print(summary.table())
    if args.summary_json is not None:
        args.summary_json.write_text(summary.to_json())
    return 0 if summary.commands > 0 else 1
