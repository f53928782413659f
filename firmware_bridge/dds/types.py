"""IDL types of the PX4 topics whose layout is the same in every supported release (v1.14 to v1.18).

Each class is one uORB message as PX4's uXRCE-DDS bridge puts it on the wire: XCDR1, little
endian, fields in the order of PX4's ``msg/*.msg`` file, type name
``px4_msgs::msg::dds_::<Type>_``. Units and frames are PX4's (SI, FRD body, NED earth);
:mod:`firmware_bridge.dds.link` turns them into the contract's messages and
:mod:`firmware_bridge.frames` into the paper's frames.

``VehicleLocalPosition_`` and ``VehicleStatus_`` are the leading fields of those messages,
the ones this bridge reads: CDR is sequential, so a longer sample decodes into them and the
fields after them (which differ between releases: vehicle_local_position v0 and v1,
vehicle_status v0, v1 and v4) are never looked at. The mock autopilot publishes just these
leading fields.
"""


from dataclasses import dataclass, field

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, int32, uint8, uint16, uint32, uint64

__all__ = [
    "TYPE_PREFIX",
    "MOTOR_CONTROLS",
    "SensorCombined_",
    "VehicleAttitude_",
    "VehicleLocalPosition_",
    "VehicleStatus_",
    "ActuatorMotors_",
    "ARMING_STATE_DISARMED",
    "ARMING_STATE_ARMED",
    "NAVIGATION_STATE_POSCTL",
    "NAVIGATION_STATE_AUTO_LOITER",
    "NAVIGATION_STATE_OFFBOARD",
]

TYPE_PREFIX = "px4_msgs::msg::dds_::"
MOTOR_CONTROLS = 12  # ActuatorMotors.NUM_CONTROLS

ARMING_STATE_DISARMED = 1
ARMING_STATE_ARMED = 2
NAVIGATION_STATE_POSCTL = 2
NAVIGATION_STATE_AUTO_LOITER = 4
NAVIGATION_STATE_OFFBOARD = 14


@dataclass
class SensorCombined_(IdlStruct, typename=TYPE_PREFIX + "SensorCombined_"):
    """sensor_combined: gyro (rad/s, FRD) and accelerometer (m/s^2, FRD); ``timestamp`` us since boot is the gyro's."""

    timestamp: uint64 = 0
    gyro_rad: array[float32, 3] = field(default_factory=lambda: [0.0] * 3)
    gyro_integral_dt: uint32 = 0  # us
    accelerometer_timestamp_relative: int32 = 0  # us, added to timestamp
    accelerometer_m_s2: array[float32, 3] = field(default_factory=lambda: [0.0] * 3)
    accelerometer_integral_dt: uint32 = 0  # us
    accelerometer_clipping: uint8 = 0
    gyro_clipping: uint8 = 0
    accel_calibration_count: uint8 = 0
    gyro_calibration_count: uint8 = 0


@dataclass
class VehicleAttitude_(IdlStruct, typename=TYPE_PREFIX + "VehicleAttitude_"):
    """vehicle_attitude: quaternion (w, x, y, z) rotating FRD body vectors into NED."""

    timestamp: uint64 = 0
    timestamp_sample: uint64 = 0  # us since boot, of the raw data
    q: array[float32, 4] = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])
    delta_q_reset: array[float32, 4] = field(default_factory=lambda: [0.0] * 4)
    quat_reset_counter: uint8 = 0


@dataclass
class VehicleLocalPosition_(IdlStruct, typename=TYPE_PREFIX + "VehicleLocalPosition_"):
    """vehicle_local_position, leading fields through the velocity: NED position (m) and velocity (m/s)."""

    timestamp: uint64 = 0
    timestamp_sample: uint64 = 0
    xy_valid: bool = False
    z_valid: bool = False
    v_xy_valid: bool = False
    v_z_valid: bool = False
    x: float32 = 0.0
    y: float32 = 0.0
    z: float32 = 0.0
    delta_xy: array[float32, 2] = field(default_factory=lambda: [0.0] * 2)
    xy_reset_counter: uint8 = 0
    delta_z: float32 = 0.0
    z_reset_counter: uint8 = 0
    vx: float32 = 0.0
    vy: float32 = 0.0
    vz: float32 = 0.0


@dataclass
class VehicleStatus_(IdlStruct, typename=TYPE_PREFIX + "VehicleStatus_"):
    """vehicle_status, leading fields through ``nav_state``: arming state and the active mode."""

    timestamp: uint64 = 0
    armed_time: uint64 = 0
    takeoff_time: uint64 = 0
    arming_state: uint8 = ARMING_STATE_DISARMED
    latest_arming_reason: uint8 = 0
    latest_disarming_reason: uint8 = 0
    nav_state_timestamp: uint64 = 0
    nav_state_user_intention: uint8 = 0
    nav_state: uint8 = 0


@dataclass
class ActuatorMotors_(IdlStruct, typename=TYPE_PREFIX + "ActuatorMotors_"):
    """actuator_motors: ``control`` in [-1, 1] per motor ([0, 1] unless reversible), NaN = stopped."""

    timestamp: uint64 = 0  # 0: PX4 stamps the time of receipt
    timestamp_sample: uint64 = 0  # us: the sample this command answers (the companion echoes sensor_combined.timestamp)
    reversible_flags: uint16 = 0
    control: array[float32, MOTOR_CONTROLS] = field(default_factory=lambda: [float("nan")] * MOTOR_CONTROLS)
