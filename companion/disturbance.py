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
(``gains`` in ``disturbance.c``; 2 w dt and w^2 dt, the first-order gains, would move them to -8 and -13 rad/s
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

import ctypes
import functools
import math
from dataclasses import dataclass
from importlib import resources

import casadi as ca
import numpy as np

from firmware_bridge.samples import float_list

from . import model
from .build import build_library
from .compiled import generate_c, layout, layout_header, pack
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


#: The compiled update's three double arrays (``disturbance.c`` reads them by the offsets of ``obs_layout.h``).
#: Settings: the sample gap (s), the transient's low-pass time constant (s), the saturated gyro (rad/s), the hold
#: (s), the transient threshold in thrust (N), the bandwidths (rad/s), the force clamp's weight fraction, gravity
#: (m/s^2), the inertia diagonal (kg m^2) and the torque clamp (N m).
CFG_LAYOUT, CFG_SIZE = layout(
    ("gap_s", 1), ("transient_time_constant_s", 1), ("saturated_radps", 1), ("hold_s", 1), ("transient_thrust_n", 1),
    ("force_bandwidth_radps", 1), ("torque_bandwidth_radps", 1), ("force_limit_weight_fraction", 1),
    ("gravity_mps2", 1), ("inertia_kgm2", 3), ("torque_limit_nm", 3),
)
#: State: the previous sample (a flag, its time s, the mass kg and the state 13), the observed velocity (m/s,
#: inertial) and body rate (rad/s), the estimate (N, N m), m_hat's low-pass, the times (s) a full hold and a
#: transient end, held (0/1) and the cycles held.
ST_LAYOUT, ST_SIZE = layout(
    ("has_prev", 1), ("prev_time_s", 1), ("prev_mass_kg", 1), ("prev_state", model.STATE_SIZE), ("v_hat", 3),
    ("w_hat", 3), ("force_n", 3), ("torque_nm", 3), ("m_slow", 4), ("hold_until_s", 1), ("transient_until_s", 1),
    ("held", 1), ("held_cycles", 1),
)
#: Input: the sample's time (s) and state (13), the thrust believed to have acted (N), m_hat, the effectiveness
#: the prediction uses, the diagnosed mass (kg) and the caller's hold (0/1).
IN_LAYOUT, IN_SIZE = layout(
    ("time_s", 1), ("state", model.STATE_SIZE), ("thrust_n", 4), ("effectiveness", 4), ("model_effectiveness", 4),
    ("mass_kg", 1), ("hold", 1),
)
_BLOCKS = (("OBS_CFG", CFG_LAYOUT, CFG_SIZE), ("OBS_ST", ST_LAYOUT, ST_SIZE), ("OBS_IN", IN_LAYOUT, IN_SIZE))


def _acceleration_function(vehicle: Vehicle) -> ca.Function:
    """casadi: (x 13, thrust 4 N, effectiveness 4, mass kg) -> the translational (m/s^2, inertial) and angular
    (rad/s^2, body) accelerations of eq. (10) without a disturbance, :func:`companion.model.state_derivative`'s."""
    x, u, m, mass = ca.SX.sym("x", model.STATE_SIZE), ca.SX.sym("u", 4), ca.SX.sym("m", 4), ca.SX.sym("mass")
    xdot = model.state_derivative(x, u, m, vehicle, mass)
    return ca.Function("ftc_obs_acceleration", [x, u, m, mass], [xdot[3:9]])


@functools.lru_cache(maxsize=8)
def _load_kernel(vehicle: Vehicle):
    """The compiled update for ``vehicle``'s model (built into ``cache_dir('disturbance')``, or loaded from it)."""
    sources = generate_c([_acceleration_function(vehicle)], "ftc_obs_model")
    sources["disturbance.c"] = (resources.files(__package__) / "disturbance.c").read_text()
    sources["obs_layout.h"] = layout_header(__name__, _BLOCKS)
    build = build_library("ftc_observer", sources, kind="disturbance", casadi_version=ca.__version__)
    update = ctypes.CDLL(str(build.library)).ftc_observer_update
    update.restype = None
    update.argtypes = [ctypes.c_void_p] * 3
    return update


class DisturbanceObserver:
    """Luenberger observer of the external force and torque (module docstring); one update per cycle.

    The update is compiled C (``disturbance.c``, with eq. 10's accelerations generated from
    :func:`companion.model.state_derivative`): its arithmetic on a dozen numbers costs ~20 us in Python.

    Args:
        vehicle: the controller's vehicle (inertia, gravity, torque map, thrust range).
        settings: gains and limits (``disturbance`` of the controller YAML).
    """

    def __init__(self, vehicle: Vehicle, settings: DisturbanceSettings):
        self.vehicle = vehicle
        self.settings = settings
        span = vehicle.thrust_max_n - vehicle.thrust_min_n
        self.torque_limit_nm = np.array(
            [settings.torque_limit_authority_fraction * span * sum(abs(c) for c in row) for row in vehicle.torque_map()]
        )
        self._update = _load_kernel(vehicle)
        self._cfg = pack(
            CFG_LAYOUT, CFG_SIZE,
            gap_s=GAP_S,
            transient_time_constant_s=settings.transient_time_constant_s,
            saturated_radps=GYRO_SATURATED_FRACTION * vehicle.gyro_limit_radps,
            hold_s=settings.hold_s,
            transient_thrust_n=settings.transient_effectiveness_step * vehicle.hover_thrust_n,
            force_bandwidth_radps=settings.force_bandwidth_radps,
            torque_bandwidth_radps=settings.torque_bandwidth_radps,
            force_limit_weight_fraction=settings.force_limit_weight_fraction,
            gravity_mps2=vehicle.gravity_mps2,
            inertia_kgm2=vehicle.inertia_diag,
            torque_limit_nm=self.torque_limit_nm,
        )
        self._st, self._in = np.zeros(ST_SIZE), np.zeros(IN_SIZE)
        self._pointers = (self._cfg.ctypes.data, self._st.ctypes.data, self._in.ctypes.data)
        self.reset()

    def reset(self) -> None:
        """Forget everything: zero estimate, no previous sample."""
        st = self._st
        st[:] = 0.0
        st[ST_LAYOUT["hold_until_s"]] = -math.inf  # a full hold (the caller's, a saturated gyro) until then
        st[ST_LAYOUT["transient_until_s"]] = -math.inf  # a diagnosis transient until then: torque and thrust-axis force held
        st[ST_LAYOUT["held"]] = 1.0
        self._read()

    def restart(self) -> None:
        """Keep the estimate, forget the previous sample (the next one restarts the observed states)."""
        self._st[ST_LAYOUT["has_prev"]] = 0.0

    def _read(self) -> None:
        st = self._st.tolist()
        self.force_n, self.torque_nm = tuple(st[_FORCE]), tuple(st[_TORQUE])
        self.held, self.held_cycles = st[_HELD] != 0.0, int(st[_HELD_CYCLES])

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
        if not self.settings.enabled:
            self.restart()
            return DisturbanceEstimate.zero()
        m_hat = float_list(effectiveness)
        self._in[:] = [float(time_s), *float_list(x)[: model.STATE_SIZE], *float_list(thrust_n), *m_hat,
                       *(m_hat if model_effectiveness is None else float_list(model_effectiveness)),
                       float(mass_kg), 1.0 if hold else 0.0]
        self._update(*self._pointers)
        self._read()
        return self.estimate


_FORCE, _TORQUE = ST_LAYOUT["force_n"], ST_LAYOUT["torque_nm"]
_HELD, _HELD_CYCLES = ST_LAYOUT["held"].start, ST_LAYOUT["held_cycles"].start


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
    return np.linalg.inv(np.array(vehicle.allocation_matrix()))[:, 1:].tolist()
