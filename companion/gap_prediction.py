"""The state carried over time the telemetry does not cover: attitude and position brought to the IMU
sample's time, and the model's prediction over a telemetry gap.

:class:`ImuHistory` brings the latest ATTITUDE_QUATERNION and LOCAL_POSITION_NED (which may stream slower
than HIGHRES_IMU) to the IMU sample's time, every cycle, through the IMU samples since them. :func:`predicted` flies the model (eq. 10,
:mod:`companion.model`) over a gap in the HIGHRES_IMU stream, for the cycles the companion runs without
measurements (:class:`companion.app.CompanionApp`). Paper frames (inertial z up, body z up), SI units.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from firmware_bridge.rotations import normalized, rotate
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample, float_list

from . import model
from .config import Vehicle

__all__ = ["MAX_PROPAGATION_S", "ImuHistory", "predicted"]

MAX_PROPAGATION_S = 0.1  # older attitude/position samples are passed on as they are


class ImuHistory:
    """The HIGHRES_IMU samples of the last MAX_PROPAGATION_S, which carry the slower streams to each IMU time.

    ATTITUDE_QUATERNION and LOCAL_POSITION_NED may stream slower than HIGHRES_IMU (PX4 defaults; the
    contract's 50 Hz requested here, 30 Hz for the position on a serial link), so the latest of each can
    be a few IMU periods old. The controller needs one consistent state at the IMU time, and a velocity
    held for 20 ms is enough to destabilise the NMPC's stiff vertical loop (s6 = 1.06e4). So, as an
    estimator's prediction step does, :meth:`carried` integrates every IMU sample since the attitude or
    position sample, each standing for the interval back to the sample before it (the thrust the motors
    flew over that interval is what the accelerometer reads at its end): the quaternion is rotated by
    each gyro rate (q <- q * exp(omega h / 2), body frame), the velocity integrated with each measured
    acceleration a = Q(q) f - g e3 (f the accelerometer's specific force), the position with
    p + v h + a h^2 / 2. Carrying with the newest sample alone over the whole age of the position sample
    gave the newest command's acceleration a weight of that age (33 ms at 30 Hz) instead of one IMU
    period: the NMPC answered its own command, and at 100 Hz telemetry the thrust chattered between the
    bounds (thrust sum steps above 3 N in 193 of 2000 cycles of the noisy Fig. 4; 2 when integrated).
    Samples older than MAX_PROPAGATION_S are passed on as they are, as are samples newer than the IMU's.
    Paper frames, SI units.
    """

    def __init__(self, gravity_mps2: float):
        self.gravity_mps2 = float(gravity_mps2)
        self._samples: deque = deque()  # (time_s, body rate (3 floats, rad/s), inertial acceleration (3 floats, m/s^2))

    def clear(self) -> None:
        """Forget the samples (a new engagement, or a gap longer than MAX_PROPAGATION_S)."""
        self._samples.clear()

    def carried(self, attitude: AttitudeSample, position: PositionSample, imu: ImuSample):
        """Attitude, position and velocity carried forward to ``imu``'s time; ``imu`` joins the history
        (the same time stamp again replaces it)."""
        t = float(imu.time_s)
        samples = self._samples
        while samples and samples[-1][0] >= t:
            samples.pop()  # the same sample again, or time went back: the newer ones no longer apply
        while samples and samples[0][0] < t - MAX_PROPAGATION_S:
            samples.popleft()
        # plain floats throughout: the arithmetic on numpy scalars of the samples' arrays costs several times more
        rate = float_list(imu.rate_radps)
        t0 = float(attitude.time_s)
        q = float_list(attitude.quaternion)
        if 0.0 < t - t0 <= MAX_PROPAGATION_S:
            for ts, w, _ in samples:
                if ts > t0:
                    q = _rotated(q, w, ts - t0)
                    t0 = ts
            q = _rotated(q, rate, t - t0)
            n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            q = [c / n for c in q]
            attitude = AttitudeSample(t, np.array(q), imu.rate_radps)
        accel = rotate(q, float_list(imu.specific_force_mps2))
        accel[2] -= self.gravity_mps2
        t0 = float(position.time_s)
        if 0.0 < t - t0 <= MAX_PROPAGATION_S:
            p = float_list(position.position_m)
            v = float_list(position.velocity_mps)
            for ts, _, a in (*(s for s in samples if s[0] > t0), (t, None, accel)):
                h = ts - t0
                p = [p[k] + v[k] * h + 0.5 * a[k] * h * h for k in range(3)]
                v = [v[k] + a[k] * h for k in range(3)]
                t0 = ts
            position = PositionSample(t, np.array(p), np.array(v))
        samples.append((t, rate, accel))
        return attitude, position


def _rotated(q: list, rate: list, h: float) -> list:
    """q * exp(omega h / 2): ``q`` (scalar first) turned by the body rate ``rate`` over ``h`` seconds."""
    wx, wy, wz = rate[0] * h, rate[1] * h, rate[2] * h
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    if angle < 1e-12:
        return q
    s = math.sin(0.5 * angle) / angle
    c = math.cos(0.5 * angle)
    bx, by, bz = wx * s, wy * s, wz * s
    aw, ax, ay, az = q
    return [aw * c - ax * bx - ay * by - az * bz,
            aw * bx + ax * c + ay * bz - az * by,
            aw * by - ax * bz + ay * c + az * bx,
            aw * bz + ax * by - ay * bx + az * c]


def predicted(x: np.ndarray, time_s: float, span_s: float, thrust_n: np.ndarray, m_hat: np.ndarray, mass_kg: float,
              vehicle: Vehicle, period_s: float) -> tuple[np.ndarray, ImuSample, AttitudeSample, PositionSample]:
    """The model's state ``span_s`` after ``x`` at ``time_s`` (s), and the samples it would give.

    ``x``: the 13-state (position, velocity, body rate, quaternion), with the 4 lagged rotor thrusts (N)
    appended when the vehicle has a motor lag; ``thrust_n`` (4, N): the command the motors flew over the
    span; ``m_hat`` (4) and ``mass_kg``: the controller's estimates. RK4 in steps of about ``period_s``.
    Returns the state at ``time_s + span_s`` and the IMU (specific force and rate, body), attitude and
    position samples of that state, stamped then."""
    lagged = vehicle.motor_time_constant_s > 0.0
    steps = max(1, round(span_s / period_s))
    for _ in range(steps):
        if lagged:
            x = model.actuated_rk4_step(x, thrust_n, m_hat, span_s / steps, vehicle, mass_kg)
        else:
            x = model.rk4_step(x, thrust_n, m_hat, span_s / steps, vehicle, mass_kg)
    x = np.asarray(x, dtype=float).ravel()
    x[model.QUATERNION] = normalized(x[model.QUATERNION])
    t = time_s + span_s
    acting = x[model.STATE_SIZE:] if lagged else thrust_n
    force = np.asarray(model.specific_force_body(acting, m_hat, vehicle), dtype=float) * (vehicle.mass_kg / mass_kg)
    imu = ImuSample(t, force, x[model.RATE].copy())
    attitude = AttitudeSample(t, x[model.QUATERNION].copy(), x[model.RATE].copy())
    position = PositionSample(t, x[model.POSITION].copy(), x[model.VELOCITY].copy())
    return x, imu, attitude, position
