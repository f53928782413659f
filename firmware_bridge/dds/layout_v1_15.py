"""The layouts of the messages that changed in v1.15, as they are from v1.15 on (to v1.18).

OffboardControlMode has seven flags: ``actuator`` became ``thrust_and_torque`` and ``direct_actuator``; VehicleCommand's
``source_component`` is a uint16 (mode executors, ids from 1000).
"""


from dataclasses import dataclass

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import float32, float64, uint8, uint16, uint32, uint64

from .types import TYPE_PREFIX

__all__ = ["OffboardControlMode_", "VehicleCommand_", "direct_actuator_mode", "offboard_direct_actuator"]


@dataclass
class OffboardControlMode_(IdlStruct, typename=TYPE_PREFIX + "OffboardControlMode_"):
    """offboard_control_mode (v1.15 and later): which setpoints the offboard stream carries; its rate is the proof of life."""

    timestamp: uint64 = 0
    position: bool = False
    velocity: bool = False
    acceleration: bool = False
    attitude: bool = False
    body_rate: bool = False
    thrust_and_torque: bool = False
    direct_actuator: bool = False


@dataclass
class VehicleCommand_(IdlStruct, typename=TYPE_PREFIX + "VehicleCommand_"):
    """vehicle_command (v1.15 and later): a MAVLink COMMAND_LONG's fields."""

    timestamp: uint64 = 0
    param1: float32 = 0.0
    param2: float32 = 0.0
    param3: float32 = 0.0
    param4: float32 = 0.0
    param5: float64 = 0.0
    param6: float64 = 0.0
    param7: float32 = 0.0
    command: uint32 = 0
    target_system: uint8 = 0
    target_component: uint8 = 0
    source_system: uint8 = 0
    source_component: uint16 = 0
    confirmation: uint8 = 0
    from_external: bool = True


def direct_actuator_mode(sample: OffboardControlMode_) -> bool:
    """True if ``sample`` announces direct actuator control (and nothing else)."""
    flags = (sample.position, sample.velocity, sample.acceleration, sample.attitude, sample.body_rate, sample.thrust_and_torque)
    return sample.direct_actuator and not any(flags)


def offboard_direct_actuator() -> OffboardControlMode_:
    """The proof-of-life sample of a direct actuator stream, stamped by PX4 on receipt."""
    return OffboardControlMode_(timestamp=0, direct_actuator=True)
