"""The MAVLink contract between the companion and the autopilot, in one place.

Both ends read it: the companion (:mod:`companion.app`) and the mock autopilot
(:mod:`sim.autopilot`); ``docs/mavlink-contract.md`` describes it in full. It holds the
identities, the default endpoints, the message set, the stream rates and PX4's mode
numbers. The control period is not part of it: both ends take it from the controller
settings (``companion/defaults/controller.yaml``, ``sampling_period_s``) and the scenario,
and the IMU rate below is one sample per 5 ms period of those settings.

The companion is an onboard computer, never a ground station: HEARTBEAT type
MAV_TYPE_ONBOARD_CONTROLLER from component 191 (MAV_COMP_ID_ONBOARD_COMPUTER). It hears
only the autopilot's ids (AUTOPILOT_SYSTEM_ID / AUTOPILOT_COMPONENT_ID unless configured),
at the address their first HEARTBEAT came from (:class:`firmware_bridge.link.MavlinkLink`).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

__all__ = [
    "AUTOPILOT_SYSTEM_ID",
    "AUTOPILOT_COMPONENT_ID",
    "COMPANION_SYSTEM_ID",
    "COMPANION_COMPONENT_ID",
    "COMPANION_MAV_TYPE",
    "COMPANION_MAV_AUTOPILOT",
    "DEFAULT_COMPANION_URL",
    "DEFAULT_AUTOPILOT_URL",
    "TELEMETRY_MESSAGES",
    "COMMAND_MESSAGE",
    "STREAM_RATES_HZ",
    "PX4_MAIN_MODE_POSCTL",
    "PX4_MAIN_MODE_AUTO",
    "PX4_MAIN_MODE_OFFBOARD",
    "PX4_AUTO_SUB_MODE_LOITER",
    "px4_custom_mode",
]

AUTOPILOT_SYSTEM_ID = 1
AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
COMPANION_SYSTEM_ID = 1  # the companion belongs to the vehicle's system
COMPANION_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
COMPANION_MAV_TYPE = mavlink.MAV_TYPE_ONBOARD_CONTROLLER  # HEARTBEAT.type of the companion
COMPANION_MAV_AUTOPILOT = mavlink.MAV_AUTOPILOT_INVALID  # HEARTBEAT.autopilot: not a flight controller

DEFAULT_COMPANION_URL = "udpin:0.0.0.0:14540"  # listens, as on PX4 SITL's onboard port
DEFAULT_AUTOPILOT_URL = "udpout:127.0.0.1:14540"

TELEMETRY_MESSAGES = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "HIGHRES_IMU")
"""Autopilot -> companion, in the order the lockstep autopilot sends them each period."""

COMMAND_MESSAGE = "SET_ACTUATOR_CONTROL_TARGET"
"""Companion -> autopilot, one per HIGHRES_IMU, echoing its time_usec."""

STREAM_RATES_HZ = {"HIGHRES_IMU": 200.0, "ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 50.0}
"""What the companion requests and the autopilot streams until asked otherwise (real time).

HIGHRES_IMU: one per 5 ms control period. Attitude and position: at least 50 Hz; the
companion carries them forward to each IMU time. In lockstep the autopilot samples at the
scenario's telemetry rates (default one of each per period) whatever is requested.
"""

PX4_MAIN_MODE_POSCTL = 3
PX4_MAIN_MODE_AUTO = 4
PX4_MAIN_MODE_OFFBOARD = 6
PX4_AUTO_SUB_MODE_LOITER = 3


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's HEARTBEAT.custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return ((sub_mode & 0xFF) << 24) | ((main_mode & 0xFF) << 16)
