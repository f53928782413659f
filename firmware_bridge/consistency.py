"""Checks of each telemetry stream against the others, after validation: a plausible lie is still a contradiction.

Validation (:mod:`firmware_bridge.validation`) refuses what cannot be a measurement of the vehicle; a forged sample
with plausible values (a gyro offset of 0.5 rad/s, well inside the range) passes it. The three streams measure the
same motion twice over, so such a sample contradicts the others:

- gyro against the attitude stream's rates: HIGHRES_IMU ``xgyro..zgyro`` against ATTITUDE_QUATERNION
  ``rollspeed..yawspeed`` (both body FRD, here the paper's body frame), the attitude's rate carried to the IMU's
  time with the attitude stream's own angular acceleration (the difference of its rates over at least
  ``derivative_baseline_s``), and only from an attitude sample within ``witness_window_s`` of the IMU's (the same instant's, at
  50 Hz attitude and 100 Hz IMU every other IMU sample has one), a contradiction beyond ``gyro_threshold_radps`` +
  ``gyro_step_radps2`` x the carry (the rotors' angular acceleration, which the carried mean does not follow:
  a loop chattering at its telemetry's Nyquist rate moves the rate 0.3 rad/s in 2 ms); between witnesses, the gyro against its own
  last accepted sample: a step beyond ``gyro_threshold_radps`` + ``gyro_step_radps2`` x their time apart;
- the attitude stream against itself: its rates against its quaternion's derivative (the body rate that turns
  the quaternion of ``derivative_baseline_s`` earlier into this one, against the mean of its rates between);
  the attitude's rates witness for the gyro only while the stream agrees with itself;
- accelerometer against the position stream: the specific force rotated to the inertial frame with the attitude
  plus gravity, a = R(q) f - g e3 (z up), against the velocity difference of LOCAL_POSITION_NED over at least
  ``derivative_baseline_s``.

Thresholds from the noise (sim/sensors.py, the ADIS16448 densities of PX4 SITL and the EKF2 + motion capture
estimates): gyro sigma = 0.000339 rad/s/sqrt(Hz) x sqrt(200 Hz) = 0.0048 rad/s per axis on each of the two
rate streams, 0.0068 rad/s on their difference; the angular acceleration over a 20 ms baseline adds
sqrt(2) 0.0048 / 0.02 = 0.34 rad/s^2, x 20 ms carried = 0.007 rad/s: sigma 0.01 rad/s, and ``gyro_threshold_radps``
= 0.15 rad/s is 15 sigma (a false alarm of the noise alone is never seen) and 0.3 of the 0.5 rad/s attack; what
it must also leave alone is the flight's own unmodelled angular jerk (a rotor fault steps the angular acceleration
by tens of rad/s^2: the carried witness is off by that x the carry for one attitude period), which the persistence
window absorbs. Quaternion derivative: attitude error 0.001 rad per sample, sqrt(2) 0.001 / 0.04 s = 0.035 rad/s;
``attitude_threshold_radps`` = 0.3 rad/s is 8.5 sigma. Accelerometer: 0.004 m/s^2/sqrt(Hz) x sqrt(200 Hz)
= 0.057 m/s^2; velocity difference sqrt(2) 0.005 / 0.04 s = 0.18 m/s^2; the attitude's error x g = 0.01 m/s^2:
sigma 0.19 m/s^2, and ``accel_threshold_mps2`` = 1.5 m/s^2 is 8 sigma (the velocity difference lags by half
its baseline: a fault's thrust step of ~1 m/s^2 stays within it).

Persistence: a sample beyond its threshold is refused only while its check has been contradicted for
``persistence_s`` (0.01 s, 2 IMU samples at 200 Hz) with at least ``persistence_samples`` (2) samples beyond it
(measured, in process, on single_fault, fig4_noisy and rotor_loss_1 in lockstep and single_fault at the contract's
50 Hz attitude: the gyro residual never passed 0.095 rad/s, so no window was needed against the flights' own
transients; a longer one lets more forged samples through: 50 ms let 10 through and moved single_fault 0.46 m); the episode ends after ``quiet_s``
without one. The samples within the threshold are accepted throughout: forged samples interleaved with genuine
ones are refused one by one, the genuine ones fly on. Each refusal is a TelemetryError of kind "inconsistent"
(:data:`CONSISTENCY_REJECTION_KINDS`), each episode reported once (:meth:`ConsistencyChecker.pop_reports`).
Times are the samples' own (s, the autopilot's clock).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from .rotations import rotate
from .samples import AttitudeSample, ImuSample, PositionSample, float_list
from .telemetry import TelemetryError

__all__ = ["CONSISTENCY_REJECTION_KINDS", "ConsistencySettings", "ConsistencyChecker", "rotate", "quaternion_rate"]

CONSISTENCY_REJECTION_KINDS = ("inconsistent",)
"""Refusals of a sample that contradicts the other streams beyond its threshold for longer than the persistence window."""


@dataclass(frozen=True)
class ConsistencySettings:
    """Thresholds (rad/s, m/s^2), windows (s on the autopilot's clock); see the module docstring for their derivation."""

    enabled: bool = True
    # refuse the gyro samples that contradict the attitude stream or step beyond what the rotors give (else
    # report them only); it defeats a forged 0.5 rad/s gyro offset (tests/test_consistency.py). It was off
    # while the witness was the attitude's rates carried up to 50 ms: in lockstep SITL with 5 % of the
    # telemetry lost, a rotor fault's transient made genuine samples contradict it by 0.19-0.51 rad/s for
    # 0.17-0.21 s. Within witness_window_s, no genuine flight of the suite is contradicted
    refuse_gyro: bool = True
    gyro_threshold_radps: float = 0.15
    attitude_threshold_radps: float = 0.3
    accel_threshold_mps2: float = 1.5
    derivative_baseline_s: float = 0.02
    quaternion_baseline_s: float = 0.04
    max_carry_s: float = 0.05  # an attitude older than this (s) rotates no accelerometer sample
    # the gyro is checked only against an attitude sample within this of it (s): the body rate moves by
    # |alpha| x the carry, and the flights' own angular accelerations reach 20 rad/s^2 (p99; 59 at most) in
    # the noisy 100 Hz Fig. 4, 0.4 rad/s over the 20 ms a 50 Hz attitude may be old: carried that far, the
    # witness contradicted genuine samples 13-27 times a flight. Under a period (5 ms at 200 Hz): with the
    # attitude sample of the same instant lost, the one before it is no witness (5 ms of a rotor fault's
    # transient with lost commands moved the rate by 0.15-0.22 rad/s); same-instant samples jittered +-1 ms are
    # within it
    witness_window_s: float = 0.0025
    # between witnesses, each gyro sample against the last accepted one: a step beyond gyro_threshold_radps
    # + this x the time between them (rad/s^2) is a contradiction of the stream with itself. 200 rad/s^2 is
    # more than the flights' own (59 at most in the noisy 100 Hz Fig. 4) and half of what the Clover's rotors
    # can give about roll (4 x 0.083 m x 9.96 N / 2 / 0.0043 kg m^2 = 383); a forged sample 1 ms after a
    # genuine one must be 0.35 rad/s off to be caught
    gyro_step_radps2: float = 200.0
    persistence_s: float = 0.01
    persistence_samples: int = 2
    quiet_s: float = 0.25

    def __post_init__(self):
        for name in ("gyro_threshold_radps", "attitude_threshold_radps", "accel_threshold_mps2", "derivative_baseline_s",
                     "quaternion_baseline_s", "max_carry_s", "witness_window_s", "gyro_step_radps2", "persistence_s",
                     "quiet_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ConsistencySettings.{name} must be finite and > 0, got {value}")
        if self.persistence_samples < 1:
            raise ValueError(f"ConsistencySettings.persistence_samples must be >= 1, got {self.persistence_samples}")


def quaternion_rate(q0, q1, dt_s: float) -> tuple[float, float, float]:
    """The constant body rate (rad/s, body frame) that turns ``q0`` into ``q1`` in ``dt_s``: 2 log(q0^-1 q1) / dt."""
    w0, x0, y0, z0 = q0
    w1, x1, y1, z1 = q1
    # q0^-1 q1 = (w0, -v0) (w1, v1)
    w = w0 * w1 + (x0 * x1 + y0 * y1 + z0 * z1)
    vx = w0 * x1 - w1 * x0 - (y0 * z1 - z0 * y1)
    vy = w0 * y1 - w1 * y0 - (z0 * x1 - x0 * z1)
    vz = w0 * z1 - w1 * z0 - (x0 * y1 - y0 * x1)
    if w < 0.0:
        w, vx, vy, vz = -w, -vx, -vy, -vz
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    k = 2.0 * math.atan2(s, w) / s if s > 1e-12 else 2.0
    return vx * k / dt_s, vy * k / dt_s, vz * k / dt_s


class _Check:
    """One comparison's persistence: contradicted once samples beyond the threshold have gone on for the window."""

    def __init__(self, name: str, settings: ConsistencySettings):
        self.name, self.settings = name, settings
        self.since_s: float | None = None  # the first sample beyond the threshold of the current run
        self.last_bad_s: float | None = None
        self.count = 0
        self.active = False
        self.episodes = 0
        self.reported_episode = 0
        self.worst = 0.0

    def note(self, residual: float, threshold: float, time_s: float) -> bool:
        """Note a residual at ``time_s``; True when this sample is to be refused."""
        if residual <= threshold and self.last_bad_s is None:
            return False  # the common case, in short: no run to end, nothing to note
        s = self.settings
        if self.last_bad_s is not None and (time_s - self.last_bad_s > s.quiet_s or time_s < self.since_s):
            self.since_s = self.last_bad_s = None
            self.count, self.active, self.worst = 0, False, 0.0
        if residual <= threshold:
            return False
        if self.since_s is None:
            self.since_s = time_s
        self.last_bad_s = time_s
        self.count += 1
        self.worst = max(self.worst, residual)
        if not self.active and self.count >= s.persistence_samples and time_s - self.since_s >= s.persistence_s:
            self.active = True
            self.episodes += 1
            return True
        return self.active


class ConsistencyChecker:
    """Checks each accepted sample against the others' latest; :meth:`check` raises TelemetryError("inconsistent").

    Only samples that passed validation are given to it (and only accepted ones are remembered). The histories
    hold plain floats, taken from each sample once: the arithmetic is on 3- and 4-vectors, where numpy's per-call
    overhead costs far more than the products."""

    def __init__(self, settings: ConsistencySettings | None = None, gravity_mps2: float = 9.80665):
        self.settings = s = settings if settings is not None else ConsistencySettings()
        self.gravity_mps2 = float(gravity_mps2)
        self.checks = {name: _Check(name, self.settings) for name in ("gyro", "attitude", "accel")}
        self.refused = 0
        self._horizon_s = max(s.quaternion_baseline_s, s.derivative_baseline_s) + s.max_carry_s
        # (time s, quaternion, rate rad/s, |rate|^2, the rates' trapezoid (rad) over the interval back to the entry before
        # it: 0.5 (rate + its rate) x the time between, None for the first after a clock restart), each computed once
        self._attitudes: deque[tuple[float, list[float], list[float], float, tuple | None]] = deque()
        self._positions: deque[tuple[float, list[float]]] = deque()  # (time s, velocity m/s)
        # (time s, a = R f - g e3, m/s^2) of accepted IMU samples, in time order (cleared when the clock restarts)
        self._accels: deque[tuple[float, tuple[float, float, float]]] = deque(maxlen=200)
        self._reports: list[str] = []
        self.last_residuals: dict[str, float] = {}
        self._last_gyro: tuple[float, list[float]] | None = None  # (time s, rate rad/s) of the last accepted IMU sample

    # ------------------------------------------------------------------ public
    def check(self, sample) -> None:
        """Accept ``sample`` (remembered as the witness of the others) or raise TelemetryError of kind "inconsistent"."""
        if not self.settings.enabled:
            return
        if isinstance(sample, ImuSample):
            self._check_imu(sample)
        elif isinstance(sample, AttitudeSample):
            time_s, quaternion, rate = float(sample.time_s), float_list(sample.quaternion), float_list(sample.rate_radps)
            r0, r1, r2 = rate
            spin2 = r0 * r0 + r1 * r1 + r2 * r2
            interval = self._check_attitude(time_s, quaternion, rate, spin2)
            self._keep(self._attitudes, (time_s, quaternion, rate, spin2, interval))
        elif isinstance(sample, PositionSample):
            entry = (float(sample.time_s), float_list(sample.velocity_mps))
            self._check_position(entry)
            self._keep(self._positions, entry)

    def pop_reports(self) -> list[str]:
        """The episodes begun since the last call, each once, as messages naming the streams and the figures."""
        if not self._reports:
            return []
        out, self._reports = self._reports, []
        return out

    def contradicted(self) -> list[str]:
        """The checks contradicted now."""
        return [name for name, c in self.checks.items() if c.active]

    # ------------------------------------------------------------------ the checks
    def _keep(self, history: deque, entry) -> None:
        time_s = entry[0]
        if history and time_s < history[-1][0]:
            history.clear()  # the autopilot's clock restarted
        history.append(entry)
        while len(history) > 2 and time_s - history[1][0] > self._horizon_s:
            history.popleft()

    def _refuse(self, check: _Check, stream: str, what: str, residual: float, threshold: float, unit: str, time_s: float,
                refuse: bool = True):
        if refuse:
            self.refused += 1
        if check.reported_episode != check.episodes:
            check.reported_episode = check.episodes
            self._reports.append(
                f"{stream} inconsistent: {what} by {residual:.3g} {unit} (threshold {threshold:g}) for "
                f"{time_s - check.since_s:.3f} s at t={time_s:.3f} s; "
                + ("its samples beyond it are refused while it lasts" if refuse else "reported, not refused"))
        if not refuse:
            return
        raise TelemetryError(f"{stream} time {time_s:.6f} s: {what} by {residual:.4g} {unit}, beyond {threshold:g} "
                             f"for {time_s - check.since_s:.3f} s", "inconsistent")

    def _attitude_rate_at(self, time_s: float) -> list[float] | None:
        """The attitude stream's body rate carried to ``time_s`` (rad/s), or None without a recent witness."""
        atts = self._attitudes
        if not atts:
            return None
        last_s, _, rate, _, _ = atts[-1]
        if abs(time_s - last_s) > self.settings.witness_window_s:
            return None
        baseline = self.settings.derivative_baseline_s
        for base_s, _, base_rate, _, _ in reversed(atts):  # noqa: B007 - the loop stops at the base
            if last_s - base_s >= baseline:
                break
        else:
            return rate
        span = last_s - base_s
        if span > 2 * baseline + self.settings.max_carry_s:
            return rate
        carry = time_s - last_s
        (r0, r1, r2), (b0, b1, b2) = rate, base_rate
        return [r0 + (r0 - b0) / span * carry, r1 + (r1 - b1) / span * carry, r2 + (r2 - b2) / span * carry]

    def _check_imu(self, imu: ImuSample) -> None:
        s = self.settings
        time_s = float(imu.time_s)
        g0, g1, g2 = gyro = float_list(imu.rate_radps)
        witness = self._attitude_rate_at(time_s)
        if witness is not None and not self.checks["attitude"].active:
            w0, w1, w2 = witness
            r = max(abs(g0 - w0), abs(g1 - w1), abs(g2 - w2))
            # the carried witness follows the attitude stream's mean angular acceleration, not the rotors'
            # instant one: between the two instants the rate may also move by what the rotors give
            threshold = s.gyro_threshold_radps + s.gyro_step_radps2 * abs(time_s - self._attitudes[-1][0])
            self.last_residuals["gyro"] = r
            if self.checks["gyro"].note(r, threshold, time_s):
                self._refuse(self.checks["gyro"], "HIGHRES_IMU", "gyro contradicts ATTITUDE_QUATERNION's rates",
                             r, threshold, "rad/s", time_s, refuse=s.refuse_gyro)
        elif self._last_gyro is not None and 0.0 < time_s - self._last_gyro[0] <= s.max_carry_s:
            last_s, (l0, l1, l2) = self._last_gyro
            r = max(abs(g0 - l0), abs(g1 - l1), abs(g2 - l2))
            threshold = s.gyro_threshold_radps + s.gyro_step_radps2 * (time_s - last_s)
            self.last_residuals["gyro_step"] = r
            if self.checks["gyro"].note(r, threshold, time_s):
                self._refuse(self.checks["gyro"], "HIGHRES_IMU", "gyro steps from its last sample beyond what the rotors give",
                             r, threshold, "rad/s", time_s, refuse=s.refuse_gyro)
        self._last_gyro = (time_s, gyro)
        atts, accels = self._attitudes, self._accels
        if atts and abs(time_s - atts[-1][0]) <= s.max_carry_s:
            ax, ay, az = rotate(atts[-1][1], float_list(imu.specific_force_mps2))
            if accels and time_s < accels[-1][0]:
                accels.clear()  # the autopilot's clock restarted
            accels.append((time_s, (ax, ay, az - self.gravity_mps2)))

    def _check_position(self, pos: tuple[float, list[float]]) -> None:
        """The mean inertial acceleration of the accepted IMU samples over the position stream's last baseline
        against its velocity difference over the same span: no lag between the two, noise alone."""
        s = self.settings
        time_s, velocity = pos
        for base_s, base_velocity in reversed(self._positions):  # noqa: B007 - the loop stops at the base
            if time_s - base_s >= s.quaternion_baseline_s:
                break
        else:
            return
        span = time_s - base_s
        if span > 2 * s.quaternion_baseline_s + s.max_carry_s:
            return
        n, a0, a1, a2 = 0, 0.0, 0.0, 0.0  # the accelerations stamped in (base_s, time_s]: their count and sums
        for t, (x, y, z) in reversed(self._accels):
            if t <= base_s:
                break
            if t <= time_s:
                n += 1
                a0, a1, a2 = a0 + x, a1 + y, a2 + z
        if n < 2:
            return
        r = max(abs(a0 / n - (velocity[0] - base_velocity[0]) / span), abs(a1 / n - (velocity[1] - base_velocity[1]) / span),
                abs(a2 / n - (velocity[2] - base_velocity[2]) / span))
        self.last_residuals["accel"] = r
        if self.checks["accel"].note(r, s.accel_threshold_mps2, time_s):
            self._refuse(self.checks["accel"], "HIGHRES_IMU", "accelerometer contradicts LOCAL_POSITION_NED's velocity "
                         "differences", r, s.accel_threshold_mps2, "m/s^2", time_s, refuse=False)

    def _check_attitude(self, time_s: float, quaternion: list[float], rate: list[float], spin2: float) -> tuple | None:
        """The attitude stream against itself (its rates against its quaternion's derivative); ``spin2``: |rate|^2.
        Returns the sample's trapezoid back to the newest kept entry, None without one (or before it: a restart)."""
        s = self.settings
        atts = self._attitudes
        if not atts:
            return None
        # back from this sample to the base (the newest at least a baseline older): the largest |rate|^2 and the
        # integral of the rates over the span (trapezoids, this sample's computed here, the kept entries' stored)
        (p0, p1, p2), (newest_s, _, (r0, r1, r2), _, _) = rate, atts[-1]
        h = time_s - newest_s
        d0, d1, d2 = interval = (0.5 * (p0 + r0) * h, 0.5 * (p1 + r1) * h, 0.5 * (p2 + r2) * h)
        kept = None if time_s < newest_s else interval  # the entry's own once kept: none for a restarted clock's first
        m0 = m1 = m2 = 0.0
        baseline = s.quaternion_baseline_s
        for t0, base_quaternion, _, n2, older in reversed(atts):  # noqa: B007 - the loop stops at the base
            if n2 > spin2:
                spin2 = n2
            m0 += d0
            m1 += d1
            m2 += d2
            if time_s - t0 >= baseline:
                break
            if older is None:  # the oldest entry (the first after a restart): no base
                return kept
            d0, d1, d2 = older
        else:
            return kept
        dt = time_s - t0
        if dt > 2 * s.quaternion_baseline_s + s.max_carry_s:
            return kept
        spin = math.sqrt(spin2)
        if spin * dt > 1.0:
            return kept  # more than a radian between the two: the derivative would alias
        w0, w1, w2 = quaternion_rate(base_quaternion, quaternion, dt)
        # the mean of a turning rate vector is not the rate of the composed rotation (coning): |w|^2 dt / 2 allowed
        threshold = s.attitude_threshold_radps + 0.5 * spin * spin * dt
        r = max(abs(w0 - m0 / dt), abs(w1 - m1 / dt), abs(w2 - m2 / dt))
        self.last_residuals["attitude"] = r
        if self.checks["attitude"].note(r, threshold, time_s):
            self._refuse(self.checks["attitude"], "ATTITUDE_QUATERNION", "its rates contradict its quaternion's derivative",
                         r, threshold, "rad/s", time_s, refuse=False)
        return kept
