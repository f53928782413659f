"""Estimate of the external force and torque beyond the fault-aware model of eq. (10).

Offset-free control: the NMPC predicts with eq. (10), which knows rotor thrust, gravity, the
rotational drag D omega and the gyroscopic term, and nothing else. Wind, frame and rotor drag
push a real vehicle off its reference by a steady offset that no weight removes. This module
estimates that remainder as a force F_ext (N, inertial frame, z up) and a torque tau_ext (N m,
body frame: x forward, y left, z up), which enter the NMPC's model as parameters held over the
horizon (:func:`companion.model.state_derivative`) and correct the equilibrium's thrust and
tilt references (:func:`disturbed_reference`).

Observer. Two second-order Luenberger observers, one per channel, on the model itself:

    v_hat' = a(x, m_hat * u) + F_hat / mass + 2 w_F (v - v_hat),   F_hat' = mass w_F^2 (v - v_hat)
    omega_hat' = alpha(x, m_hat * u) + J^-1 tau_hat + 2 w_T (omega - omega_hat),
    tau_hat' = J w_T^2 (omega - omega_hat)

discretised per sample interval with the gains that put the sampled error's poles at e^(-w dt)
(:func:`_gains`; 2 w dt and w^2 dt, the first-order gains, would move them to -8 and -13 rad/s
at w = 10 rad/s and dt = 5 ms)
with a, alpha the translational and angular accelerations of eq. (10)
(:func:`companion.model.state_derivative`, the same expression as the NMPC's), evaluated at the
state measured at the start of each interval with the thrust believed to have acted over it
(the command, or the motor-lag model's mean) times the diagnosed effectiveness m_hat: what is
estimated is what lies beyond the fault-aware model, not the fault. For a constant disturbance
the error obeys e'' + 2 w e' + w^2 e = 0 (both poles at -w): the estimate of a step d is
d (1 - (1 + w t) e^(-w t)), 95 % after 4.74 / w (0.24 s at the default force bandwidth of
20 rad/s, 0.95 s at the torque's 5 rad/s). White velocity noise of standard deviation sigma per
sample (interval dt) passes to F_hat / mass with the variance sigma^2 dt w^3 / 4: 0.01 m/s every
5 ms gives 32 mm/s^2 (rms) at 20 rad/s. The force bandwidth is set by the wind: by its transient
(a vehicle that starts in a 2 m/s wind, RotorPy, aerodynamics on, 0.7 N, is back within 1 cm RMS
over 1-3 s at 8-12 rad/s and not at 5: 12.5 mm) and by its gusts (0.5 m/s, 2 s correlation: a
force that moves by 0.7 N in a second, against which the error grows with the estimate's lag, the
NMPC's own position loop having about 9 N/m of stiffness with the Table II weights). In a second
wind (-1.5, 2.5, 0) m/s, seeds 8 and 9, the RMS over 1-3 s was 13.2 / 13.6 mm at 10 rad/s and
9.0 / 9.6 mm at 20; the noisy Fig. 4 on the paper backend changes the command's cycle-to-cycle
spread by 6 % (0.88 -> 0.93 N).

What it can see, and what the faults keep (``separate_torque_from_faults``, on by default). The
diagnosis (eq. 6) has four rows (the body-z specific force and the three torques) for the four rotor
thrusts, so any torque the model lacks can be read as a change of effectiveness: the four directions
of the rotors span the rows. What tells a torque from a fault is time and structure: a fault is a
step of one rotor's effectiveness, a torque from a centre of mass off the rotors' centre, a wind or
rotor drag builds up or stays. So this observer predicts with the effectiveness the faults explain
(:attr:`companion.diagnosis.FaultDiagnosis.fault_effectiveness`: m_hat for a reported or lost rotor,
1 for the others), and the diagnosis fits the rotors to the torque beyond this estimate: the part of a
healthy rotor's departure that persists is learnt here, at the torque channel's bandwidth, and m_hat
returns to 1, while a fault's step is m_hat's first (the torque is held while the diagnosis is
transient, below) and, once reported, its own. Measured on the paper backend with the centre of mass
1 cm ahead (0.080 N m of pitch): the torque to 1 %, m_hat within 0.01 of 1 and no fault reported;
fitted into m_hat instead, the front rotors read 0.89, the rear 1.14, and rotors 1 and 3 were
reported. On RotorPy's air, spinning after Fig. 4's second fault, the healthy rotors read 0.98 and
1.04 instead of 0.905 and 1.235 (rotor 2 had been reported at 19.5 s). At engagement the estimate
starts from zero, so the diagnosis confirms no fault for the torque channel's settling time (0.95 s
at 5 rad/s): what is there from the start is a disturbance, and a fault is a change. What cannot be
told apart: a healthy rotor that slowly loses effectiveness (a degrading motor) is taken up as a
torque and flown so, not reported; and along a reported rotor's own direction the torque is not
observable beside its m_hat, which keeps it. The vertical force stays the diagnosis': its common mode
is the mass (:mod:`companion.diagnosis`), and this observer reads only what that does not take (while
it is held at a gap, a saturated gyro, the clip of its ratio). The horizontal force, which the
diagnosis never looks at (it reads only the body-z specific force), is this observer's own: it is the
wind's offset. A horizontal force on a tilted vehicle has a component along body z, which the
accelerometer reads: the diagnosis books it as thrust and F_z gets the opposite share, so the model's
sum is the true force though neither part alone is (measured: 0.8 N along x, 0.1 rad of tilt, F_z =
0.08 N).

Clamps (physically plausible bounds, per axis): |F_ext| at most ``force_limit_weight_fraction``
x the weight, |tau_ext| at most ``torque_limit_authority_fraction`` x the torque range the rotors
have about that axis (|row of T| x (u_max - u_min)). The clamp acts on the observer's state, so
it does not wind up.

Fault transients. While a fault develops, m_hat lags the rotors and the model's residual is the
fault itself; an observer that learnt from it would keep part of the fault as a disturbance,
and the NMPC would compensate it twice once m_hat has caught up. So the estimate is **held**
(frozen, and the observed velocity and rate re-synchronised to the measurement so nothing is
integrated meanwhile) while the diagnosis is transient: any m_hat farther than
``transient_effectiveness_step`` (0.1, the diagnosis' fault threshold) from its own low-pass of
``transient_time_constant_s`` (0.2 s), in thrust: |m_hat - m_slow| u above the step times the hover
thrust (the model's error is (m_hat - m) u, and a rotor run near u_min reads m_hat noise that grows
as 1 / u: judged on m_hat alone, rotor 4 near half the hover thrust after Fig. 4's second fault held
the torque most of the time on RotorPy in a 2.9 m/s wind, and read 1.22 instead of 1.04), and for
``hold_s`` (0.5 s) after the last such cycle; and
while the caller says so (a rotor-loss manoeuvre, an emergency descent, motors cut). Freezing
rather than slowing: the fault is not observable apart from a disturbance until m_hat has
settled, and the disturbance (wind) changes on a scale of seconds, so holding its last value for
half a second loses little, while any learning rate during the transient absorbs a share of the
fault. m_hat's noise (standard deviation 0.006-0.044 per direction in hover) stays well inside
the step. What is held is what m_hat enters: the torque (every rotor's thrust makes it) and the
force along the thrust axis (body z; the model's acceleration has m_hat only as the size of the
thrust along it). The force across that axis, a wind's on a vehicle near level, keeps learning
through a diagnosis transient: a wrong m_hat puts nothing there. Frozen too, it was a wind's gusts
left unestimated for seconds: a rotor run near half the hover thrust (Fig. 4's class-b
equilibrium after the second fault, rotor 4) reads m_hat noise that crosses the step every few
tenths of a second, and held the force 85 % of the time (RotorPy, a 2.9 m/s wind: 0.4-0.5 N
unestimated, 52 mm off; learning across the axis, 17-20 mm). The caller's hold and a saturated gyro
still freeze everything. m_hat follows a fault step through the diagnosis' 30 Hz and 10 Hz low-passes (time
constants 5 and 16 ms), so a Fig. 4 fault (a 0.4 or 0.5 drop) crosses the 0.1 step roughly 10 ms
in, when an observer of 20 rad/s has taken up about (w t)^2 / 2 = 2 % of it.

What it cannot learn from. A sample whose interval the loop does not vouch for: after a gap or a
predicted span, or closing an interval over which a command arrived late (the thrust that acted was
not the one believed). Unheld, those samples put the real-time noisy Fig. 4 over MAVLink 91 mm off
(6.6 mm with the observer off, the same machine); skipped, 2.9-3.1 mm against 2.7-3.0 mm off, three
flights each on a quiet machine. Nor a gyro sample at the end of its range (the held spinning
no-DES-no-penalty flight of Fig. 5 keeps its -5.209 rad/s; learnt from, -5.237).

A sample after a gap (more than ``GAP_S`` after the last) restarts the observed states at the
measurement and keeps the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_bridge.rotations import rotation_rows
from firmware_bridge.samples import clip, float_list

from . import model
from .config import DisturbanceSettings, Vehicle
from .diagnosis import GYRO_SATURATED_FRACTION

__all__ = ["GAP_S", "DisturbanceEstimate", "DisturbanceObserver", "disturbed_reference", "settling_time_s", "thrust_per_torque"]

#: a sample more than this long (s) after the previous one follows a gap: nothing is learnt across it
GAP_S = 0.1
#: an equilibrium reference with body rates and tilt below these is a still hover, which a horizontal
#: force tilts (:func:`disturbed_reference`)
STILL_RATE_RADPS = 0.05
STILL_TILT = 1e-4


def settling_time_s(bandwidth_radps: float, fraction: float = 0.95) -> float:
    """Time (s) after which a step is estimated to ``fraction``: (1 + w t) e^(-w t) = 1 - fraction."""
    target = 1.0 - fraction
    s = 1.0
    for _ in range(60):  # Newton on g(s) = (1 + s) e^-s - target, g' = -s e^-s, s = w t
        s -= ((1.0 + s) * math.exp(-s) - target) / (-s * math.exp(-s))
    return s / bandwidth_radps


@dataclass(frozen=True)
class DisturbanceEstimate:
    """The observer's output.

    Attributes:
        force_n: external force (3, N, inertial frame, z up).
        torque_nm: external torque (3, N m, body frame).
        held: the estimate is frozen this cycle (a manoeuvre, a saturated gyro, disabled), or, in a
            diagnosis transient, its torque and its force along the thrust axis (across it, it learns on).
    """

    force_n: tuple[float, float, float]
    torque_nm: tuple[float, float, float]
    held: bool

    @classmethod
    def zero(cls) -> DisturbanceEstimate:
        return cls((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)


class DisturbanceObserver:
    """Luenberger observer of the external force and torque (module docstring); one update per cycle.

    Args:
        vehicle: the controller's vehicle (inertia, gravity, torque map, thrust range).
        settings: gains and limits (``disturbance`` of the controller YAML).
    """

    def __init__(self, vehicle: Vehicle, settings: DisturbanceSettings):
        self.vehicle = vehicle
        self.settings = settings
        self._inertia = tuple(float(j) for j in vehicle.inertia_diag)
        self._saturated_radps = GYRO_SATURATED_FRACTION * vehicle.gyro_limit_radps
        self._hover_n = vehicle.hover_thrust_n
        span = vehicle.thrust_max_n - vehicle.thrust_min_n
        self.torque_limit_nm = np.array(
            [settings.torque_limit_authority_fraction * span * sum(abs(c) for c in row) for row in vehicle.torque_map()]
        )
        self._torque_limit = self.torque_limit_nm.tolist()
        self.reset()

    def reset(self) -> None:
        """Forget everything: zero estimate, no previous sample."""
        # the state is plain floats: the arithmetic is on 3- and 4-vectors, where numpy's per-call overhead
        # costs far more than the products (the same operations, element by element)
        self._prev = None  # (t, x13, mass) of the previous sample
        self._v_hat = (0.0, 0.0, 0.0)
        self._w_hat = (0.0, 0.0, 0.0)
        self.force_n = (0.0, 0.0, 0.0)
        self.torque_nm = (0.0, 0.0, 0.0)
        self._m_slow = None
        self._hold_until_s = -math.inf  # a full hold (the caller's, a saturated gyro) until then
        self._transient_until_s = -math.inf  # a diagnosis transient until then: torque and thrust-axis force held
        self.held = True
        self.held_cycles = 0

    def restart(self) -> None:
        """Keep the estimate, forget the previous sample (the next one restarts the observed states)."""
        self._prev = None

    def force_limit_n(self, mass_kg: float) -> float:
        """Per-axis bound of the force estimate (N) for the mass ``mass_kg``."""
        return self.settings.force_limit_weight_fraction * mass_kg * self.vehicle.gravity_mps2

    @property
    def estimate(self) -> DisturbanceEstimate:
        if not self.settings.enabled:
            return DisturbanceEstimate.zero()
        return DisturbanceEstimate(self.force_n, self.torque_nm, self.held)

    def update(self, time_s: float, x, thrust_n, effectiveness, mass_kg: float, hold: bool = False,
               model_effectiveness=None) -> DisturbanceEstimate:
        """One cycle at ``time_s`` (s) with the measured state ``x`` (13: inertial position m, velocity
        m/s, body rate rad/s, quaternion). ``thrust_n`` (4, N) is the thrust believed to have acted over
        the interval that ends now (before effectiveness), ``effectiveness`` the diagnosed m_hat (4),
        ``mass_kg`` the diagnosed mass. ``hold``: the caller's reason to freeze the estimate (a rotor-loss
        manoeuvre, a descent). ``model_effectiveness`` (4; default ``effectiveness``): the effectiveness
        the prediction uses, :attr:`companion.diagnosis.FaultDiagnosis.fault_effectiveness` when the
        torque is told from the faults (``separate_torque_from_faults``); the transient is judged on
        ``effectiveness``. Returns the estimate (zero when disabled)."""
        s = self.settings
        t = float(time_s)
        x = float_list(x)[: model.STATE_SIZE]
        m_hat = float_list(effectiveness)
        m_model = m_hat if model_effectiveness is None else float_list(model_effectiveness)
        thrust = float_list(thrust_n)
        if not s.enabled:
            self._prev = None
            return DisturbanceEstimate.zero()
        prev, self._prev = self._prev, (t, x, float(mass_kg))
        v, w = x[3:6], x[6:9]
        if prev is None or not 0.0 < t - prev[0] <= GAP_S:
            self._v_hat, self._w_hat = v, w
            self._m_slow = m_hat
            self.held = True
            return self.estimate
        dt = t - prev[0]
        # a diagnosis transient: m_hat away from its own low-pass
        k = 1.0 - math.exp(-dt / s.transient_time_constant_s)
        self._m_slow = m_slow = [a + k * (b - a) for a, b in zip(self._m_slow, m_hat)]
        # a gyro at the end of its range reads the range, not the rate: the torque channel would learn the
        # difference as a torque (as the diagnosis would as a fault), so it is held like a transient
        saturated = max(map(abs, w + prev[1][6:9])) >= self._saturated_radps
        if hold or saturated:
            self._hold_until_s = t + s.hold_s
        # judged in thrust (the model's error is (m_hat - m) u): a rotor run near u_min reads m_hat noise that
        # grows as 1 / u, which would hold the estimate for nothing its small thrust does
        if max(abs(b - a) * u for a, b, u in zip(m_slow, m_hat, thrust)) > s.transient_effectiveness_step * self._hover_n:
            self._transient_until_s = t + s.hold_s
        if t < self._hold_until_s:
            self._v_hat, self._w_hat = v, w
            self.held = True
            self.held_cycles += 1
            return self.estimate
        transient = t < self._transient_until_s
        self.held = transient
        self.held_cycles += transient
        # eq. (10) over the interval, from the state at its start, with m_hat * u (no disturbance)
        mass = prev[2]
        xdot = model.state_derivative(prev[1], thrust, m_model, self.vehicle, mass).tolist()
        # predict, then correct with the innovation; gains k1 = 1 - a^2, k2 = (1 - a)^2 / dt (a = e^(-w dt))
        # put both poles of the sampled error at a: the continuous observer's double pole at -w, exactly
        k1f, k2f = _gains(s.force_bandwidth_radps, dt)
        limit, gain = self.force_limit_n(mass), mass * k2f
        v_pred = [v_hat_i + dt * (acc_i + f_i / mass) for v_hat_i, acc_i, f_i in zip(self._v_hat, xdot[3:6], self.force_n)]
        e_v = [v_i - p_i for v_i, p_i in zip(v, v_pred)]
        if transient:
            # m_hat enters the model's acceleration only as the size of the thrust, along the body z axis
            # (at the interval's start, where the prediction was made): a diagnosis transient corrupts the
            # innovation along that axis alone. Across it (the horizontal force of a wind on a vehicle near
            # level) the estimate keeps learning; along it the observed velocity is re-synchronised
            r = rotation_rows(prev[1][9:13])
            b3 = (r[0][2], r[1][2], r[2][2])
            along = sum(e * b for e, b in zip(e_v, b3))
            across = [e - along * b for e, b in zip(e_v, b3)]
            v_hat = [p_i + k1f * c + along * b for p_i, c, b in zip(v_pred, across, b3)]
            force = [clip(f_i + gain * c, -limit, limit) for f_i, c in zip(self.force_n, across)]
            # the torque is the rotors' own (every m_hat enters it): held, the observed rate re-synchronised
            self._v_hat, self._w_hat, self.force_n = v_hat, w, tuple(force)
            return self.estimate
        v_hat = [p_i + k1f * e for p_i, e in zip(v_pred, e_v)]
        force = [clip(f_i + gain * e, -limit, limit) for f_i, e in zip(self.force_n, e_v)]
        k1t, k2t = _gains(s.torque_bandwidth_radps, dt)
        w_hat, torque = [], []
        for w_hat_i, alpha_i, tq_i, j, lim, w_i in zip(self._w_hat, xdot[6:9], self.torque_nm, self._inertia, self._torque_limit, w):
            w_pred = w_hat_i + dt * (alpha_i + tq_i / j)
            e_w = w_i - w_pred
            w_hat.append(w_pred + k1t * e_w)
            torque.append(clip(tq_i + j * k2t * e_w, -lim, lim))
        self._v_hat, self._w_hat, self.force_n, self.torque_nm = v_hat, w_hat, tuple(force), tuple(torque)
        return self.estimate


def _gains(bandwidth_radps: float, dt_s: float) -> tuple[float, float]:
    """Observer gains (k1, dimensionless; k2, 1/s) for the interval ``dt_s``: with the prediction
    v- = v_hat + dt (a + d_hat) and the innovation e = v - v-, v_hat = v- + k1 e and d_hat += k2 e,
    the sampled error's characteristic polynomial is z^2 - (2 - k1 - k2 dt) z + (1 - k1), which
    (z - a)^2, a = e^(-w dt), fixes as k1 = 1 - a^2, k2 dt = (1 - a)^2."""
    a = math.exp(-bandwidth_radps * dt_s)
    return 1.0 - a * a, (1.0 - a) ** 2 / dt_s


def disturbed_reference(thrust_ref_n, tilt_ref: float, rate_ref_radps, force_n, mass_kg: float, gravity_mps2: float,
                        torque_nm=(0.0, 0.0, 0.0), effectiveness=(1.0, 1.0, 1.0, 1.0), thrust_per_torque=None):
    """The equilibrium's thrust (4, N) and tilt ((q1^2 + q2^2)) references under the external force
    ``force_n`` (3, N, inertial z up) and torque ``torque_nm`` (3, N m, body frame). Returns
    ``(thrust_ref_n, tilt_ref)``.

    The table's equilibrium (eq. 8) balances the weight m g alone. The rotors must instead balance
    m g e3 - F_ext. Always: the vertical part, every thrust scaled by (m g - F_z) / (m g). For a still
    hover (body rates and tilt of the reference ~0: no fault, or one the vehicle holds level), the
    horizontal part too: the thrust scaled by |m g e3 - F_ext| / (m g) and the tilt reference
    (1 - cos tilt) / 2 with cos tilt = (m g - F_z) / |m g e3 - F_ext| (its direction is the
    position loop's, which the NMPC closes). A spinning equilibrium (classes b-d) would need a
    tilt that turns with the yaw: left to the NMPC's model, which has F_ext.

    The torque, for a still hover and given ``thrust_per_torque`` (4 x 3, N per N m: the last three
    columns of the inverse of [1 1 1 1; T], T the vehicle's :meth:`~companion.config.Vehicle.torque_map`,
    :func:`thrust_per_torque`): the commands change by the du that makes T diag(m_hat) du = -tau_ext
    with the total thrust unchanged (``effectiveness`` = m_hat; no rotor below 0.05), so the reference
    the NMPC tracks is balanced as its model is. A spinning equilibrium keeps the
    table's thrusts: its yaw balance is its spin, which such a du would move (tried about roll and
    pitch alone: with the centre of mass 1 cm off, Fig. 4's second fault drifted 4.4 m instead of
    0.25 m in 10 s on the paper backend).
    """
    f = [float(c) for c in force_n]
    weight = mass_kg * gravity_mps2
    lift = max(weight - f[2], 0.1 * weight)  # the vertical thrust needed (a force beyond the weight is clamped out)
    still = max(abs(float(r)) for r in rate_ref_radps) < STILL_RATE_RADPS and tilt_ref < STILL_TILT
    if still:
        total = math.sqrt(lift * lift + f[0] * f[0] + f[1] * f[1])
        scale = total / weight
        tilt = min(max(tilt_ref + 0.5 * (1.0 - lift / total), 0.0), 1.0)
    else:
        scale, tilt = lift / weight, tilt_ref
    thrust = [float(u) * scale for u in thrust_ref_n]
    if still and thrust_per_torque is not None:
        t1, t2, t3 = torque_nm
        m_hat = float_list(effectiveness)
        if (t1 or t2 or t3) and min(m_hat) > 0.05:
            thrust = [u - (a * t1 + b * t2 + c * t3) / m for u, (a, b, c), m in zip(thrust, thrust_per_torque, m_hat)]
    return tuple(thrust), tilt


def thrust_per_torque(vehicle: Vehicle) -> list[list[float]]:
    """The effective rotor thrusts (4 x 3, N per N m) that make a unit torque about each body axis with no
    total thrust: the last three columns of the inverse of [1 1 1 1; T] (T the rotors' torque rows)."""
    rows = np.vstack([np.ones(4), np.array(vehicle.torque_map())])
    return np.linalg.inv(rows)[:, 1:].tolist()
