"""Typed telemetry: MAVLink HIGHRES_IMU / ATTITUDE_QUATERNION / LOCAL_POSITION_NED
<-> :mod:`firmware_bridge.samples` in the paper's frames.

Decoding converts PX4's NED/FRD into the paper's frames (:mod:`firmware_bridge.frames`)
and checks every field: a NaN, an infinity, a quaternion whose norm is off 1 by more than
1 % or a HIGHRES_IMU whose accelerometer/gyro bits are missing raises :class:`TelemetryError`
naming the message and the field, with its ``kind`` (one of :data:`REJECTION_KINDS`). The
error concerns one message only; callers drop it and go on reading the stream. Ranges and
time stamps are checked next, by :class:`firmware_bridge.validation.TelemetryValidator`.

Encoding is the autopilot's side (the mock autopilot and tests): samples in the paper's
frames into MAVLink message objects, which a link packs and sends.

Times: HIGHRES_IMU carries ``time_usec``, the two others ``time_boot_ms``; samples carry
seconds on the autopilot's clock.
"""

from __future__ import annotations

import math
import operator

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import frames
from .samples import AttitudeSample, ImuSample, MeasurementError, PositionSample, all_finite

__all__ = [
    "REJECTION_KINDS",
    "TelemetryError",
    "HIGHRES_IMU_ACCEL_GYRO_BITS",
    "QUATERNION_NORM_TOLERANCE",
    "decode_highres_imu",
    "decode_attitude_quaternion",
    "decode_local_position_ned",
    "decode",
    "encode_highres_imu",
    "encode_attitude_quaternion",
    "encode_local_position_ned",
]

HIGHRES_IMU_ACCEL_GYRO_BITS = 0b111111
"""fields_updated bits 0-5: xacc, yacc, zacc, xgyro, ygyro, zgyro."""

QUATERNION_NORM_TOLERANCE = 0.01
"""|q| outside 1 +/- this is corrupt: an estimator's float32 quaternion is unit to ~1e-7."""

REJECTION_KINDS = (
    "wrong_source",  # not the autopilot's ids, or not from its pinned address (the link)
    "bad_frame",  # bad CRC, unknown message, truncated or unparsable bytes (the link)
    "non_finite",  # a NaN or an infinity in a field
    "out_of_range",  # a value outside the physical limits (validation.TelemetryLimits)
    "quaternion_norm",  # |q| off 1 by more than 1 %
    "incomplete",  # HIGHRES_IMU without its accelerometer/gyro bits
    "time_backwards",  # older than the last accepted sample of its stream
    "time_future",  # too far ahead of the last accepted sample of its stream
    "duplicate",  # the same time stamp as the last accepted sample of its stream
)
"""Every reason an input is refused, in the order the companion reports them."""


class TelemetryError(MeasurementError):
    """A telemetry message has a corrupt field; the message names message and field, ``kind`` the reason."""

    def __init__(self, message: str, kind: str = "out_of_range"):
        super().__init__(message)
        self.kind = kind


class _Fields:
    """Names of a message's fields and their getter (``operator.attrgetter``, made once: making one per message
    costs as much as reading the fields)."""

    __slots__ = ("names", "get")

    def __init__(self, *names: str):
        self.names, self.get = names, operator.attrgetter(*names)


_IMU_FIELDS = _Fields("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro")
_QUATERNION_FIELDS = _Fields("q1", "q2", "q3", "q4")
_RATE_FIELDS = _Fields("rollspeed", "pitchspeed", "yawspeed")
_POSITION_FIELDS = _Fields("x", "y", "z", "vx", "vy", "vz")


def _fields(msg, fields: _Fields):
    """The ``fields`` of ``msg``, finite numbers (as floats where they are not numbers already); TelemetryError
    ("non_finite") naming the first that is not one."""
    values = fields.get(msg)
    try:
        if all_finite(values):
            return values
    except (TypeError, ValueError):
        pass
    out = []
    for name, value in zip(fields.names, values):
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise TelemetryError(f"{msg.get_type()}.{name} is not a number: {value!r}", "non_finite") from None
        if not math.isfinite(value):
            raise TelemetryError(f"{msg.get_type()}.{name} is not finite: {value}", "non_finite")
        out.append(value)
    return out


def _check_type(msg, expected):
    if msg.get_type() != expected:
        raise TelemetryError(f"expected {expected}, got {msg.get_type()}", "bad_frame")


# ----------------------------------------------------------------------------- decode
def decode_highres_imu(msg) -> ImuSample:
    """HIGHRES_IMU -> ImuSample (specific force and body rates, paper body frame)."""
    _check_type(msg, "HIGHRES_IMU")
    return _highres_imu(msg)


def _highres_imu(msg) -> ImuSample:
    if (msg.fields_updated & HIGHRES_IMU_ACCEL_GYRO_BITS) != HIGHRES_IMU_ACCEL_GYRO_BITS:
        raise TelemetryError(
            f"HIGHRES_IMU.fields_updated = {msg.fields_updated:#06x}: accelerometer/gyro bits 0-5 not all set (stale sample)",
            "incomplete",
        )
    ax, ay, az, gx, gy, gz = _fields(msg, _IMU_FIELDS)
    return ImuSample(time_s=msg.time_usec * 1e-6, specific_force_mps2=frames.flipped(ax, ay, az), rate_radps=frames.flipped(gx, gy, gz))


def decode_attitude_quaternion(msg) -> AttitudeSample:
    """ATTITUDE_QUATERNION -> AttitudeSample (unit quaternion body->inertial, paper frames)."""
    _check_type(msg, "ATTITUDE_QUATERNION")
    return _attitude_quaternion(msg)


def _attitude_quaternion(msg) -> AttitudeSample:
    w, x, y, z = _fields(msg, _QUATERNION_FIELDS)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise TelemetryError(
            f"ATTITUDE_QUATERNION.q1..q4 has norm {norm:.6g}, not a rotation (expected 1 +/- {QUATERNION_NORM_TOLERANCE:g})",
            "quaternion_norm",
        )
    roll, pitch, yaw = _fields(msg, _RATE_FIELDS)
    return AttitudeSample(time_s=msg.time_boot_ms * 1e-3, quaternion=frames.quaternion_flipped(w / norm, x / norm, y / norm, z / norm),
                          rate_radps=frames.flipped(roll, pitch, yaw))


def decode_local_position_ned(msg) -> PositionSample:
    """LOCAL_POSITION_NED -> PositionSample (paper inertial frame, z up)."""
    _check_type(msg, "LOCAL_POSITION_NED")
    return _local_position_ned(msg)


def _local_position_ned(msg) -> PositionSample:
    x, y, z, vx, vy, vz = _fields(msg, _POSITION_FIELDS)
    return PositionSample(time_s=msg.time_boot_ms * 1e-3, position_m=frames.flipped(x, y, z), velocity_mps=frames.flipped(vx, vy, vz))


#: by type: the decoders without the check of the type they were chosen by
_DECODERS = {
    "HIGHRES_IMU": _highres_imu,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "LOCAL_POSITION_NED": _local_position_ned,
}


def decode(msg):
    """The typed sample of a telemetry message, or None for any other message type.

    Raises TelemetryError for a corrupt telemetry message.
    """
    decoder = _DECODERS.get(msg.get_type())
    return None if decoder is None else decoder(msg)


# ----------------------------------------------------------------------------- encode
def _finite(name, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise TelemetryError(f"cannot encode {name}: not finite: {arr.tolist()}")
    return arr


def encode_highres_imu(sample: ImuSample):
    """ImuSample -> HIGHRES_IMU (FRD), accelerometer and gyro marked updated."""
    acc = frames.body_to_frd(_finite("ImuSample.specific_force_mps2", sample.specific_force_mps2))
    gyro = frames.body_to_frd(_finite("ImuSample.rate_radps", sample.rate_radps))
    return mavlink.MAVLink_highres_imu_message(
        int(round(sample.time_s * 1e6)),
        *(float(v) for v in acc),
        *(float(v) for v in gyro),
        0.0, 0.0, 0.0,  # magnetometer: not simulated
        0.0, 0.0, 0.0, 0.0,  # abs/diff pressure, pressure altitude, temperature
        HIGHRES_IMU_ACCEL_GYRO_BITS,
        0,
    )


def encode_attitude_quaternion(sample: AttitudeSample):
    """AttitudeSample -> ATTITUDE_QUATERNION (FRD->NED quaternion, FRD rates)."""
    q = frames.quaternion_paper_to_ned(_finite("AttitudeSample.quaternion", sample.quaternion))
    rates = frames.body_to_frd(_finite("AttitudeSample.rate_radps", sample.rate_radps))
    return mavlink.MAVLink_attitude_quaternion_message(
        _time_boot_ms(sample.time_s),
        *(float(v) for v in q),
        *(float(v) for v in rates),
        [0.0, 0.0, 0.0, 0.0],
    )


def encode_local_position_ned(sample: PositionSample):
    """PositionSample -> LOCAL_POSITION_NED."""
    pos = frames.paper_to_ned(_finite("PositionSample.position_m", sample.position_m))
    vel = frames.paper_to_ned(_finite("PositionSample.velocity_mps", sample.velocity_mps))
    return mavlink.MAVLink_local_position_ned_message(
        _time_boot_ms(sample.time_s), *(float(v) for v in pos), *(float(v) for v in vel)
    )


def _time_boot_ms(time_s: float) -> int:
    return int(round(time_s * 1e3)) & 0xFFFFFFFF
