"""Physical limits and time-stamp order of decoded telemetry, checked before the controller sees it.

:mod:`firmware_bridge.telemetry` refuses what cannot be a measurement (NaN, infinity, a
quaternion that is not a rotation, an IMU sample without its bits). What can be one but
not of this vehicle is refused here: a specific force above 16 g, a body rate beyond the
gyro's range, a position outside the flying box, a speed above the limit; and a time stamp
that repeats, goes backwards or leaps ahead of its stream. Each refusal is a
:class:`~firmware_bridge.telemetry.TelemetryError` with its ``kind``; the validator's state
(the last accepted time of each stream) changes only when a sample is accepted.

Time: each of the three streams (HIGHRES_IMU, ATTITUDE_QUATERNION, LOCAL_POSITION_NED) must
advance. A sample may be ahead of the last accepted one of its stream by at most
``future_tolerance_s`` plus ``clock_rate_max`` times the wall time elapsed since that one was
accepted (a lockstep simulation advances 5 ms per cycle, whatever the wall clock does).
So that one corrupt time stamp cannot silence a stream for good (every later sample would
be "backwards"), a stream whose samples have been refused for their time stamps alone for
``resync_after_s`` of wall time restarts on the next sample that passes its value checks
(an autopilot reboot restarts its clock the same way); :attr:`TelemetryValidator.resyncs`
counts it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .samples import AttitudeSample, ImuSample, PositionSample, float_list
from .telemetry import TelemetryError

__all__ = ["STANDARD_GRAVITY_MPS2", "DEFAULT_GYRO_RANGE_RADPS", "TelemetryLimits", "TelemetryValidator"]

STANDARD_GRAVITY_MPS2 = 9.80665
DEFAULT_GYRO_RANGE_RADPS = math.radians(2000.0)  # the common MEMS range (ICM-20689, BMI088, ADIS16448)


@dataclass(frozen=True)
class TelemetryLimits:
    """What a measurement of the vehicle may be.

    ``specific_force_max_mps2``: |specific force| (m/s^2, default 16 g, the accelerometers'
    range); ``gyro_range_radps``: |rate| per axis (rad/s, default 2000 deg/s); position box
    (m, paper inertial frame: x north, y west, z up) and ``speed_max_mps`` (m/s); time checks
    as the module docstring says (s, s of autopilot time per s of wall time, s).
    """

    specific_force_max_mps2: float = 16.0 * STANDARD_GRAVITY_MPS2
    gyro_range_radps: float = DEFAULT_GYRO_RANGE_RADPS
    position_min_m: tuple[float, float, float] = (-1000.0, -1000.0, -100.0)
    position_max_m: tuple[float, float, float] = (1000.0, 1000.0, 1000.0)
    speed_max_mps: float = 100.0
    future_tolerance_s: float = 1.0
    clock_rate_max: float = 2.0
    resync_after_s: float = 1.0

    def __post_init__(self):
        for name in ("specific_force_max_mps2", "gyro_range_radps", "speed_max_mps", "future_tolerance_s",
                     "clock_rate_max", "resync_after_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"TelemetryLimits.{name} must be finite and > 0, got {value}")
        lo, hi = np.asarray(self.position_min_m, dtype=float), np.asarray(self.position_max_m, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(
                f"TelemetryLimits position box must be 3 finite values each with min < max, got "
                f"{list(self.position_min_m)} .. {list(self.position_max_m)}"
            )


_STREAM = {ImuSample: "HIGHRES_IMU", AttitudeSample: "ATTITUDE_QUATERNION", PositionSample: "LOCAL_POSITION_NED"}


class TelemetryValidator:
    """Checks decoded samples against :class:`TelemetryLimits` and their stream's time line.

    :meth:`check` raises TelemetryError (with ``kind``) or accepts the sample; ``resyncs``
    counts the restarted streams.
    """

    def __init__(self, limits: TelemetryLimits | None = None, clock=time.monotonic):
        self.limits = limits if limits is not None else TelemetryLimits()
        self._clock = clock
        self._lo = [float(v) for v in self.limits.position_min_m]
        self._hi = [float(v) for v in self.limits.position_max_m]
        self._last: dict[str, tuple[float, float]] = {}  # stream -> (sample time s, wall time accepted s)
        self._time_refused_since: dict[str, float] = {}  # stream -> wall time of the first of a run of time refusals
        self.resyncs = 0
        # sample type -> (its stream, its value checks): one lookup per sample
        self._value_checks = {ImuSample: (_STREAM[ImuSample], self._check_imu),
                              AttitudeSample: (_STREAM[AttitudeSample], self._check_rate),
                              PositionSample: (_STREAM[PositionSample], self._check_position)}

    def check(self, sample) -> None:
        """Accept ``sample`` (an ImuSample, AttitudeSample or PositionSample) or raise TelemetryError."""
        stream, check_values = self._value_checks[type(sample)]
        check_values(stream, sample)
        self._check_time(stream, sample.time_s)

    # each sample type's own checks, in plain float arithmetic on the 3-vectors: numpy's per-call overhead
    # is most of the cost otherwise
    def _check_imu(self, stream: str, sample: ImuSample) -> None:
        lim = self.limits
        fx, fy, fz = float_list(sample.specific_force_mps2)
        force = math.sqrt(fx * fx + fy * fy + fz * fz)
        if force > lim.specific_force_max_mps2:
            raise TelemetryError(f"{stream}: |specific force| {force:.6g} m/s^2 above {lim.specific_force_max_mps2:.6g}")
        self._check_rate(stream, sample)

    def _check_rate(self, stream: str, sample: ImuSample | AttitudeSample) -> None:
        rate = max(map(abs, float_list(sample.rate_radps)))
        if rate > self.limits.gyro_range_radps:
            raise TelemetryError(f"{stream}: body rate {rate:.6g} rad/s beyond the gyro range {self.limits.gyro_range_radps:.6g}")

    def _check_position(self, stream: str, sample: PositionSample) -> None:
        p = float_list(sample.position_m)
        (x, y, z), (lo_x, lo_y, lo_z), (hi_x, hi_y, hi_z) = p, self._lo, self._hi
        if x < lo_x or x > hi_x or y < lo_y or y > hi_y or z < lo_z or z > hi_z:
            raise TelemetryError(f"{stream}: position {p} m outside the box {self._lo} .. {self._hi}")
        vx, vy, vz = float_list(sample.velocity_mps)
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed > self.limits.speed_max_mps:
            raise TelemetryError(f"{stream}: speed {speed:.6g} m/s above {self.limits.speed_max_mps:.6g}")

    def _check_time(self, stream: str, time_s: float) -> None:
        now = self._clock()
        last = self._last.get(stream)
        if last is not None:
            kind = None
            last_time, accepted_at = last
            if time_s == last_time:
                kind, why = "duplicate", "repeats the last accepted time stamp"
            elif time_s < last_time:
                kind, why = "time_backwards", f"is {last_time - time_s:.6g} s older than the last accepted sample"
            elif time_s - last_time > self.limits.future_tolerance_s + self.limits.clock_rate_max * (now - accepted_at):
                kind, why = "time_future", f"is {time_s - last_time:.6g} s ahead of the last accepted sample"
            if kind is not None:
                since = self._time_refused_since.setdefault(stream, now)
                if now - since < self.limits.resync_after_s:
                    raise TelemetryError(f"{stream} time {time_s:.6f} s {why}", kind)
                self.resyncs += 1
        if self._time_refused_since:
            self._time_refused_since.pop(stream, None)
        self._last[stream] = (time_s, now)
