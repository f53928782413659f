"""Rotor thrust estimation and fault diagnosis (Sec. III-B, eq. 6).

Each IMU sample gives four equations linear in the four effective rotor thrusts
f_i = m_i u_i (N), from the model's equations of motion:

    specific force along body z:  a_z = sum(f) / mass
    Euler's equation:             T f = J omega_dot + D omega + omega x J omega

The estimate f_hat is their least-squares solution (the system is square and
invertible for a quad-X; least squares keeps it well defined for redundant rows).
omega_dot is the difference quotient of consecutive gyro samples; over that interval
the previous command u(t - dt) acted, so the effectiveness of eq. (6) is
m_hat_i = f_hat_i(t - dt) / u_i(t - dt).

Filtering (the LPF of Fig. 2): f_hat is linear in the noisy measurements, so one
first-order low-pass on f_hat filters them; the same filter runs on the command before
the ratio is taken, so the ratio stays unbiased while the command moves. A second
low-pass smooths m_hat. The ratio's noise grows as 1 / u, so this second low-pass runs per rotor
at a rate weighted by min(1, (u / u_inf)^2), u_inf = ``informative_thrust_fraction`` x the hover
thrust: a least-squares weight on each sample's evidence. A rotor run near u_min (the diagonal
partner of a lost rotor, a healthy rotor beside a weak one) keeps its m_hat instead of reading
the amplified noise as a fault. The sample interval is measured from the IMU time
stamps, never assumed (a PX4 link may deliver 50-180 Hz instead of 200 Hz). A sample
after a gap (more than GAP_INTERVALS of the last interval: lost samples, a link outage; or
one the caller marks, :meth:`FaultDiagnosis.mark_gap`: the first measured sample after
predicted ones) is not learnt from: the gyro difference over a gap is not an angular acceleration.
Nor is an interval that begins or ends on a saturated gyro sample (an axis at the end of the
vehicle's ``gyro_limit_radps``, :data:`GYRO_SATURATED_FRACTION`): the gyro then reads its range.
The interval after a gap is measured afresh: a gap judged against one short interval (a sample
stamped late, the next on time) must not make every later interval a gap, which would freeze m_hat.
An interval over which the commands were not the ones believed (one arrived after the next sample,
so the command before it acted beyond the interval that the delay model covers) is skipped the same
way, :meth:`FaultDiagnosis.skip_next`, but it loses no time: a departing rotor's confirmation runs on,
as it does when a loaded machine sends every few commands late.

Actuators: the ratio is taken against the thrust the rotors are believed to have
produced over the interval: the command when the motors do not lag, else the mean of
the first-order lag model over the interval (the caller passes it; see
:func:`companion.model.mean_lagged_thrust`). Comparing with the raw command would read a
lag as a fault whenever the command moves.

Isolation (what a fault event needs): a rotor's yaw torque is k f (k = 0.0088 m on the Clover), an
order of magnitude weaker than its roll and pitch torque (arm 0.083 m), so the yaw row of the least
squares amplifies the gyro's noise about tenfold. Measured in ten minutes of real-time healthy hover:
m_hat - 1 along the yaw direction (rotors 1 and 2 up, 3 and 4 down) had a standard deviation of
0.044, along roll and pitch 0.006, in common 0.014; the largest departure held 50 ms (0.098, against
the 0.1 threshold) was one along it. No single rotor's fault departs along the yaw direction alone.
So the faults are fitted to the thrust deficit r = (m_hat - 1) u (N, u the filtered command) with
the yaw direction a free nuisance, the generalized likelihood-ratio test's fit when the yaw noise is
unbounded: r = sum_i -delta_i u_i e_i + beta v, v = A^-1 e_yaw (A the rows of the least squares; v
the thrusts a yaw torque alone moves, where the yaw noise of f_hat goes; in m_hat it is v / u). The
rotors are taken greedily among those departed below 1 - ``fault_threshold``: the one whose loss
delta_i, fitted with those already taken, is largest beyond the threshold, until none is. Losses only:
no fault makes a rotor give more than its healthy thrust, and a rotor read above it is a torque the
model lacks (on RotorPy's air, spinning after Fig. 4's second fault, rotor 4 read 1.11-1.27 and was
reported as a fault; a wrong inertia reads so too), flown through m_hat but not reported. A single
fault of depth d gives delta = d exactly and takes no other rotor (by itself, with the nuisance free,
its partners would read d / 3); a pair's depths are fitted together once one of
them is taken. The one case this costs: an equal loss d on a diagonal pair lies partly along the yaw
direction, and its first rotor is fitted alone as 2 d / 3, so a pair loss below 0.15 is not
reported (the controller, flying m_hat, still flies it). Replayed on that flight's records, no
rotor was taken; the largest single-rotor depth held 50 ms beside a departure on its side was
0.018. Only a rotor so taken departs. The controller still flies m_hat itself (eq. 6): isolation
only decides what is reported.

A torque the model lacks (a centre of mass off the rotors' centre, rotor drag, wind) is not the
rotors': the caller passes the disturbance observer's estimate of it, and the rotors are fitted to the
rows without it (see :mod:`companion.disturbance`, which learns it with the rotors no fault is
reported on at full effectiveness, :attr:`FaultDiagnosis.fault_effectiveness`). No fault is
confirmed in a quiet time: after engagement, while that estimate, starting from zero, takes up what
was there before (:meth:`FaultDiagnosis.reset`), and while the planned manoeuvre after a rotor loss
is flown (:meth:`FaultDiagnosis.quiet_until`).

A lost rotor (the controller flies its loss, :meth:`FaultDiagnosis.declare_lost`) stays lost until
:meth:`FaultDiagnosis.reset` (a new engagement): its m_hat is 0 and the other three are fitted to the
specific-force, roll and pitch rows alone, and the yaw row's remainder is reported as a yaw torque
the model lacks (:attr:`FaultDiagnosis.unexplained_yaw_torque_nm`). The reasons are physical. A lost
rotor is commanded near u_min, so its own ratio f_hat / u divides the estimate's noise and every
unmodelled torque by a small u, and with three unknowns and four rows an unmodelled yaw torque is
read as thrust of some rotor. Rotor drag is such a torque on the spinning vehicle: on RotorPy's
aerodynamics (rotor 1 lost, 5-7 rad/s of spin) the four-row fit read m_hat = (0.04-0.17, 0.94-2.78,
0.43-0.92, 0.65-0.88) for the true (0, 1, 1, 1), ending and restarting the manoeuvre 12 times; fitted
without the lost rotor, (0, 0.83-1.21, 0.98-1.11, 0.93-1.02), with an unexplained yaw torque of -0.026
to -0.038 N m at 5.2-6.5 rad/s: 0.004-0.007 N m s of damping beyond the model's d_3 = 0.010 (rotor
drag of three rotors, 3 k_d Omega r^2, is about 0.004 at that thrust). A rotor that came back (a motor that
restarted) is not observable while it is commanded near u_min beside such a torque, so nothing
releases it in flight.

Collective scale: a wrong mass (payload, battery), a wrong thrust constant or battery sag
changes all four ratios alike. In hover only their common ratio, thrust per command
over mass, is observable from the specific force; splitting it into mass and thrust
constant would need rotational excitation with a known inertia. It is attributed to the
mass: the estimate ``mass_kg`` replaces the vehicle's mass in the specific-force row of
the least squares (exact for a payload; for a thrust-constant error exact in translation,
with the torque model off by the same ratio). It adapts only while the m_hat of the rotors no
fault is reported on (all four, or the three beside a reported or lost one) agree within
``collective_spread`` (a common mode, measured by their median; a rotor fault is not one), quickly
for ``calibration_s`` after engagement and after each fault event, slowly afterwards, within
``mass_range``. A reported rotor's m_hat is relative to this scale, and the air's share of the
thrust moves with the operating point a fault sets: on RotorPy's air in a 2 m/s wind, Fig. 4's
first fault left the three healthy rotors reading 0.87-0.91 a second later, and with the scale
frozen while a fault was present they raised three false alarms. A
common-mode departure raises no fault event. What cannot be told apart, by physics: an
equal loss on all four rotors is the same as added mass, and is absorbed as mass.
"""

from __future__ import annotations

import ctypes
import functools
import math
import struct
from dataclasses import dataclass
from importlib import resources

import numpy as np

from firmware_bridge.samples import ImuSample, all_finite, float_list, require_finite

from .build import build_library
from .compiled import layout, layout_header
from .config import DiagnosisSettings, Vehicle

__all__ = ["FaultEvent", "ThrustEstimator", "FaultDiagnosis", "GAP_INTERVALS", "GYRO_SATURATED_FRACTION", "REARM_S"]

GAP_INTERVALS = 3.0
"""A sample more than this many of the last intervals after the previous one follows a gap: it
restarts the difference quotient instead of entering it."""

REARM_S = 1.0
"""A rotor whose fault was reported raises another event only after its m_hat has been back within
tolerance for this long (s)."""

GYRO_SATURATED_FRACTION = 0.999
"""A gyro axis reading at least this fraction of the vehicle's ``gyro_limit_radps`` is saturated: an
interval that begins or ends on such a sample is not learnt from."""


@dataclass(frozen=True)
class FaultEvent:
    """A rotor whose effectiveness departed from 1, isolated from the yaw direction, for the confirmation time."""

    time_s: float
    rotor: int  # 1..4, PX4 motor number
    effectiveness: float


class ThrustEstimator:
    """Least-squares effective thrust (N) of each rotor from specific force and angular acceleration (eq. 6),
    compiled (``diagnosis.c``; :class:`FaultDiagnosis` runs the same code on every sample)."""

    def __init__(self, vehicle: Vehicle):
        self.vehicle = vehicle
        rows = np.array(vehicle.allocation_matrix())
        self._pinv = np.linalg.pinv(rows)
        #: the compiled code's settings (:data:`CFG_LAYOUT`) of the least squares: the pseudoinverse (the
        #: system is square and invertible for a quad-X), per lost rotor the inverse of the other three's
        #: specific-force, roll and pitch rows, their yaw row and their indices, and J and D
        self.settings_array = np.zeros(CFG_SIZE)
        self.settings_array[CFG_LAYOUT["pseudoinverse"]] = self._pinv.ravel()
        for lost in range(4):
            others = [k for k in range(4) if k != lost]
            start = CFG_LAYOUT["without"].start + lost * WITHOUT_SIZE
            self.settings_array[start:start + WITHOUT_SIZE] = [*np.linalg.inv(rows[:3, others]).ravel(), *rows[3, others], *others]
        self.settings_array[CFG_LAYOUT["inertia_kgm2"]] = vehicle.inertia_diag
        self.settings_array[CFG_LAYOUT["drag"]] = vehicle.drag_diag
        self._thrusts = _load_library().ftc_diagnosis_thrusts
        self._in, self._f = np.zeros(12), np.zeros(4)

    def estimate(self, specific_force_z_mps2: float, rate_radps, angular_acceleration_radps2, mass_kg=None,
                 external_torque_nm=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Effective thrusts f_hat (4, N) given body-z specific force (m/s^2), body rates (rad/s)
        and their derivative (rad/s^2), for the vehicle mass ``mass_kg`` (default the vehicle's), with
        ``external_torque_nm`` (3, N m, body frame) the part of the torque the rotors did not make."""
        return self._solve(-1, specific_force_z_mps2, rate_radps, angular_acceleration_radps2, mass_kg, external_torque_nm)[0]

    def estimate_without(self, lost: int, specific_force_z_mps2: float, rate_radps, angular_acceleration_radps2,
                         mass_kg=None, external_torque_nm=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, float]:
        """Effective thrusts f_hat (4, N) with rotor ``lost`` (index 0..3) producing none, and the yaw
        torque (N m, body z) that the other three do not explain.

        The three are fitted to the specific-force, roll and pitch rows alone (three rotors at three
        corners of the frame: a square system), so the yaw row, the one that amplifies the gyro's
        noise tenfold and that any unmodelled yaw torque (rotor drag on a spinning vehicle) corrupts,
        does not bias them: its remainder is returned instead."""
        return self._solve(lost, specific_force_z_mps2, rate_radps, angular_acceleration_radps2, mass_kg, external_torque_nm)

    def _solve(self, lost, fz, rate, acceleration, mass_kg, external) -> tuple[np.ndarray, float]:
        mass = self.vehicle.mass_kg if mass_kg is None else mass_kg
        self._in[:] = [fz, mass, *rate, *acceleration, *external, lost]
        yaw = self._thrusts(self.settings_array.ctypes.data, self._in.ctypes.data, self._f.ctypes.data)
        return self._f.copy(), yaw

    @property
    def yaw_direction(self) -> np.ndarray:
        """Unit vector (4) of the thrusts a yaw torque alone moves: where the gyro's yaw noise goes."""
        v = self._pinv[:, 3]
        return v / np.linalg.norm(v)


#: one lost rotor's block of the settings: the 3 x 3 inverse (row-major), the yaw row (3), the others' indices (3)
WITHOUT_SIZE = 15
#: The compiled step's three double arrays (``diagnosis.c`` reads them by the offsets of ``diag_layout.h``).
#: Settings: the pseudoinverse (4 x 4, row-major), the four lost-rotor blocks, the inertia and drag diagonals,
#: the low-passes' time constants (s) and the informative thrust (N).
CFG_LAYOUT, CFG_SIZE = layout(
    ("pseudoinverse", 16), ("without", 4 * WITHOUT_SIZE), ("inertia_kgm2", 3), ("drag", 3),
    ("filter_time_constant_s", 1), ("effectiveness_time_constant_s", 1), ("informative_thrust_n", 1),
)
#: State: the filtered thrust estimate and command (N, each with a flag: started), m_hat, the unexplained yaw torque (N m).
ST_LAYOUT, ST_SIZE = layout(
    ("thrust_n", 4), ("has_thrust", 1), ("command_n", 4), ("has_command", 1), ("effectiveness", 4),
    ("unexplained_yaw_torque_nm", 1),
)
#: Input: the interval (s), the body-z specific force (m/s^2), the rate now and before (rad/s), the thrust
#: believed commanded (N), the external torque (N m), the mass (kg) and the lost rotor (index, -1: none).
IN_LAYOUT, IN_SIZE = layout(
    ("dt_s", 1), ("specific_force_z_mps2", 1), ("rate_radps", 3), ("previous_rate_radps", 3), ("command_n", 4),
    ("external_torque_nm", 3), ("mass_kg", 1), ("lost", 1),
)
_BLOCKS = (("DIAG_CFG", CFG_LAYOUT, CFG_SIZE), ("DIAG_ST", ST_LAYOUT, ST_SIZE), ("DIAG_IN", IN_LAYOUT, IN_SIZE))


@functools.lru_cache(maxsize=1)
def _load_library() -> ctypes.CDLL:
    """The compiled least squares and per-sample step (built into ``cache_dir('diagnosis')``, or loaded from it)."""
    sources = {"diagnosis.c": (resources.files(__package__) / "diagnosis.c").read_text(),
               "diag_layout.h": layout_header(__name__, _BLOCKS, {"DIAG_WITHOUT_SIZE": WITHOUT_SIZE})}
    lib = ctypes.CDLL(str(build_library("ftc_diagnosis", sources, kind="diagnosis").library))
    lib.ftc_diagnosis_step.restype = None
    lib.ftc_diagnosis_step.argtypes = [ctypes.c_void_p] * 3
    lib.ftc_diagnosis_thrusts.restype = ctypes.c_double
    lib.ftc_diagnosis_thrusts.argtypes = [ctypes.c_void_p] * 3
    return lib


def _time_constant_s(cutoff_hz: float) -> float:
    return 1.0 / (2.0 * math.pi * cutoff_hz)


_M, _U, _F = ST_LAYOUT["effectiveness"], ST_LAYOUT["command_n"], ST_LAYOUT["thrust_n"]
_YAW = ST_LAYOUT["unexplained_yaw_torque_nm"].start


class FaultDiagnosis:
    """Online effectiveness m_hat (>= 0, may exceed 1) and fault events, one update per IMU sample."""

    def __init__(self, vehicle: Vehicle, settings: DiagnosisSettings):
        self.vehicle = vehicle
        self.settings = settings
        estimator = ThrustEstimator(vehicle)
        self._informative_n = settings.informative_thrust_fraction * vehicle.hover_thrust_n
        self._saturated_radps = GYRO_SATURATED_FRACTION * vehicle.gyro_limit_radps
        # the thrusts a yaw torque alone moves (the yaw column of the least squares' inverse): the
        # isolation's nuisance (see the module docstring)
        self._yaw = [float(x) for x in estimator.yaw_direction]
        self._step = _load_library().ftc_diagnosis_step
        self._cfg = estimator.settings_array.copy()
        self._cfg[CFG_LAYOUT["filter_time_constant_s"]] = _time_constant_s(settings.filter_cutoff_hz)
        self._cfg[CFG_LAYOUT["effectiveness_time_constant_s"]] = _time_constant_s(settings.effectiveness_cutoff_hz)
        self._cfg[CFG_LAYOUT["informative_thrust_n"]] = self._informative_n
        self._st, self._in = np.zeros(ST_SIZE), np.zeros(IN_SIZE)
        self._write_in = struct.Struct(f"{IN_SIZE}d").pack_into  # floats into _in: half the cost of numpy's sequence assignment
        self._pointers = (self._cfg.ctypes.data, self._st.ctypes.data, self._in.ctypes.data)
        # views of m_hat and f_hat in the state the C step reads and writes (never reallocated): scaled in place
        self._m_view, self._f_view = self._st[_M], self._st[_F]
        self.reset()

    def reset(self, quiet_s: float = 0.0) -> None:
        """Forget history: m_hat = 1 (healthy) until evidence arrives. ``quiet_s``: no fault is confirmed
        until this long (s) after the first sample (:meth:`quiet_until`): the time a disturbance estimate
        that starts from zero needs to take up a torque that was there before (a centre of mass off the
        rotors' centre reads, until then, as two rotors weaker and two stronger). The same after each
        fault event for a departure that begins after it, counted from the last sample on which the
        estimate's torque was held (see :meth:`update`): a fault moves the operating point (the spin, the
        rotor speeds), the air's torque moves with it, and until the estimate has taken that up it reads
        as the other rotors' effectiveness (on RotorPy's air, Fig. 4's second fault in a (-1.5, 2.5, 0) m/s
        wind: rotor 2 read 0.88 for a second while the torque was held, and was reported). Rotors that
        were departing already when the event came (faults at the same time) are confirmed as before."""
        self._quiet_after_first_s = float(quiet_s)
        self._settling = False  # since a fault event, until the quiet after the torque's last hold has passed
        self._settle_from_s = -math.inf  # the last fault event: departures begun after it wait ...
        self._settle_until_s = -math.inf  # ... until then
        self._prev = None  # (time, rate) of the previous IMU sample
        self._st[:] = 0.0  # the low-passes of the thrust estimate and the command start at their first sample
        self._st[_M] = 1.0
        self._since = [None] * 4  # time each rotor started departing from 1
        self._reported = [False] * 4
        self._back_since = [None] * 4  # time a reported rotor came back within tolerance
        self._calibrating_from = None  # the first sample after reset, or the last fault event: the calibration window
        self.events: list[FaultEvent] = []
        self.mass_kg = self.vehicle.mass_kg
        self.sample_interval_s = math.nan  # the last interval learnt from, s
        self.gaps = 0  # samples skipped after a gap
        self.saturated = 0  # samples skipped with a gyro axis at the end of its range (this or the last sample)
        self._gap_marked = False
        self.skipped = 0  # samples not learnt from because the command over their interval was sent late
        self._skip_marked = False
        self.lost: int | None = None  # the rotor (index 0..3) declared lost: no thrust until reset
        self.unexplained_yaw_torque_nm = 0.0  # with a rotor lost: the yaw torque (N m, body z) the other three do not explain
        self._quiet_until_s = -math.inf  # no other rotor's fault is confirmed before then (:meth:`quiet_until`)

    def declare_lost(self, rotor: int) -> None:
        """Rotor ``rotor`` (1..4) is lost (the controller flies its loss): from the next sample on its m_hat
        is 0 and the other three are fitted without it, until :meth:`reset` (see the module docstring)."""
        self.lost = rotor - 1
        self._st[_M.start + self.lost] = 0.0
        if not self._reported[self.lost]:  # declared before its own event was confirmed: the declaration reports it
            self._reported[self.lost] = True
            self.events.append(FaultEvent(self._prev[0] if self._prev is not None else math.nan, rotor, 0.0))

    def quiet_until(self, time_s: float) -> None:
        """Confirm no fault of a rotor other than the lost one before ``time_s`` (s): the planned manoeuvre
        after a rotor loss is flown. It turns the vehicle at up to 16 rad/s and swings the rotors between
        their limits, where the rotors' drag and the lag model's error read as effectiveness: on RotorPy's
        air, healthy rotors read 0.58-0.66 for 50-90 ms half a second in (rotors 3 and 4 after rotor 1's
        loss), and whether they were reported hung on the isolation's fit, which, beside a lost rotor
        commanded at u_min, divides by that small thrust. m_hat still follows, and the manoeuvre's own
        rule ends it when another rotor stays low (:mod:`companion.modes.manoeuvre`)."""
        self._quiet_until_s = max(self._quiet_until_s, float(time_s))

    def mark_gap(self) -> None:
        """The next sample follows a gap the caller knows of (the samples since the last measured one
        were predicted, not measured): it restarts the difference quotient like a gap in time would."""
        self._gap_marked = True

    def skip_next(self) -> None:
        """The next sample is not learnt from, and a departing rotor's confirmation time runs on: it
        closes an interval over which the commands were not the ones believed (one arrived too late), or
        it is the companion's prediction over a telemetry gap, which carries no evidence."""
        self._skip_marked = True

    @property
    def effectiveness(self) -> np.ndarray:
        """Current filtered m_hat (4)."""
        return self._st[_M].copy()

    @property
    def fault_effectiveness(self) -> list[float]:
        """The effectiveness (4) that faults explain: m_hat for a rotor a fault is reported on or the lost
        one, 1 for the others. What the rest of m_hat departs by is a torque the model lacks, for the
        disturbance observer to learn (see :mod:`companion.disturbance`)."""
        if self.lost is None and not any(self._reported):
            return [1.0, 1.0, 1.0, 1.0]  # no fault: the common case, without reading the state
        return [m if self._reported[i] or i == self.lost else 1.0 for i, m in enumerate(self._m_view.tolist())]

    @property
    def mass_scale(self) -> float:
        """Estimated mass over the vehicle's: the collective scale (1 = as configured)."""
        return self.mass_kg / self.vehicle.mass_kg

    def update(self, imu: ImuSample, expected_thrust_n, external_torque_nm=(0.0, 0.0, 0.0),
               external_torque_held: bool = False) -> np.ndarray:
        """Process one IMU sample; ``expected_thrust_n`` (4, N) is the thrust healthy rotors would
        have produced over the interval that ended at this sample (the previous command, or the
        lag model's mean over the interval); ``external_torque_nm`` (3, N m, body frame) the torque
        estimated beyond the rotors' (:mod:`companion.disturbance`), left out of what they are fitted
        to; ``external_torque_held``: that estimate is frozen (it takes up no change meanwhile; after a
        fault event, a departure begun after it is not confirmed until ``quiet_s`` of :meth:`reset` after
        the last such sample). Returns m_hat (4). Non-finite input raises MeasurementError and leaves the state untouched.
        """
        # plain floats on the way in: numpy's per-call overhead on 3- and 4-vectors costs more than the products
        force, rate = float_list(imu.specific_force_mps2), float_list(imu.rate_radps)
        command, external = float_list(expected_thrust_n), float_list(external_torque_nm)
        if not all_finite([*force, *rate, *command, *external]):  # one check; the field named only then
            require_finite(("IMU specific force", force), ("IMU body rate", rate), ("expected rotor thrust", command),
                           ("external torque", external))
        t = float(imu.time_s)
        if self._settling:
            if external_torque_held:
                self._settle_until_s = max(self._settle_until_s, t + self._quiet_after_first_s)
            elif t >= self._settle_until_s:
                self._settling = False
        if self._prev is None:
            self._prev = (t, rate)
            self._calibrating_from = t
            self._quiet_until_s = max(self._quiet_until_s, t + self._quiet_after_first_s)
            return self.effectiveness
        t_prev, rate_prev = self._prev
        dt = t - t_prev
        if not dt > 0.0:
            return self.effectiveness  # duplicate or out-of-order sample: nothing to learn
        self._prev = (t, rate)
        if self._gap_marked or dt > GAP_INTERVALS * self.sample_interval_s:
            self._gap_marked = False
            # a gap (lost samples): the gyro difference across it is no angular acceleration, and
            # the confirmation time of a departing rotor must not run on the time without evidence
            self.gaps += 1
            self._since = [None] * 4
            self.sample_interval_s = math.nan  # the next interval is measured afresh, not judged against this one
            return self.effectiveness
        self.sample_interval_s = dt
        if self._skip_marked:
            self._skip_marked = False
            self.skipped += 1
            return self.effectiveness
        if max(map(abs, rate + rate_prev)) >= self._saturated_radps:
            # a gyro at the end of its range reads the range, not the rate: its difference is no
            # angular acceleration (seen as m_hat 0.78 .. 1.36 on healthy rotors in a tumbling descent)
            self.saturated += 1
            self._since = [None] * 4
            return self.effectiveness
        # eq. (6) over the interval (the rate terms at its midpoint), the LPF of Fig. 2 on f_hat and on the
        # command (f_hat is linear in the measurements, so filtering it filters them), and m_hat's low-pass of
        # their ratio (diagnosis.c). The ratio's step is bounded symmetrically about m_hat (by a full loss or
        # recovery, 1): a rotor run near u_min divides the thrust-estimate noise by a small u, and the outliers
        # must not steer m_hat, but clipping them one-sidedly (at 0) biased a lost rotor's m_hat upwards
        # (measured 0 .. 0.48 on a rotor held at u_min = 0.14 N), moving the equilibrium references it selects.
        # The ratio's noise grows as 1 / u: a rotor run below the informative thrust learns slower, as
        # (u / informative)^2 (a least-squares weight), so that a rotor held at u_min keeps its m_hat instead of
        # reading noise (measured on a lost rotor's diagonal partner at u_min: 0.54 .. 1.52)
        lost = self.lost
        self._write_in(self._in, 0, dt, force[2], *rate, *rate_prev, *command, *external, self.mass_kg, -1.0 if lost is None else lost)
        self._step(*self._pointers)
        state = self._st.tolist()
        u_filtered, m_hat = state[_U], state[_M]
        m_hat_array = self._m_view.copy()  # m_hat as an array, before the mass step below scales the state
        if lost is not None:
            self.unexplained_yaw_torque_nm = state[_YAW]
        spread = self.settings.collective_spread
        common_mode = max(m_hat) - min(m_hat) <= spread
        # the collective scale is the common mode of the rotors no fault is reported on: a reported rotor's
        # m_hat is relative to it, and the air's share of the thrust moves with the operating point a fault sets
        no_fault = lost is None and not any(self._reported)  # the common case: every rotor healthy, none reported
        healthy = m_hat if no_fault else [m for i, m in enumerate(m_hat) if not self._reported[i] and i != lost]
        if len(healthy) >= 3 and max(healthy) - min(healthy) <= spread:
            self._calibrate(t, dt, healthy)
        if common_mode and no_fault:
            self._since = [None] * 4  # what _detect concludes then: no rotor departs, none was reported
        else:
            self._detect(t, m_hat, u_filtered, common_mode)
        return m_hat_array

    def _calibrate(self, t, dt, m_hat):
        """Move the mass estimate so that the common mode of ``m_hat`` (those of three or four rotors)
        returns to 1.

        The common mode is the median: at the onset of a single rotor's fault, before the
        spread exceeds the gate, it stays 1 and the fault does not leak into the mass."""
        s = self.settings
        ordered = sorted(m_hat)  # np.median imports numpy.ma on first use (13 ms)
        mean = 0.5 * (ordered[1] + ordered[2]) if len(ordered) == 4 else ordered[1]
        if not mean > 0.0:
            return
        tau = s.calibration_time_constant_s if t - self._calibrating_from < s.calibration_s else s.tracking_time_constant_s
        # a first-order step in log space: mass -> mass / mean, m_hat -> m_hat / mean
        k = 1.0 - math.exp(-dt / tau)
        lo, hi = s.mass_range
        nominal = self.vehicle.mass_kg
        new_mass = min(max(self.mass_kg / mean ** k, lo * nominal), hi * nominal)
        scale = self.mass_kg / new_mass
        self.mass_kg = new_mass
        # f_hat scales with the mass row only in its common part; dividing m_hat by the same
        # factor keeps the filtered ratio consistent with the new mass from the next sample on
        self._m_view /= scale
        self._f_view /= scale

    def isolated_fault(self, m_hat, thrust_n) -> np.ndarray:
        """Each rotor's fault depth (4; 1 - m, a loss positive; 0 for a rotor no fault explains): the
        thrust deficit (m_hat - 1) ``thrust_n`` (N, the thrust believed commanded) fitted by faults of
        the departed rotors with the yaw direction a free nuisance (see the module docstring)."""
        return np.array(self._isolated_fault(np.asarray(m_hat, dtype=float).tolist(), np.asarray(thrust_n, dtype=float).tolist()))

    def _isolated_fault(self, m_hat: list[float], thrust_n: list[float]) -> list[float]:
        """:meth:`isolated_fault` on plain floats (it runs every cycle a rotor is departed)."""
        threshold = self.settings.fault_threshold
        departure = [m - 1.0 for m in m_hat]
        # losses only: no fault makes a rotor give more than its healthy thrust; a rotor read above it (a
        # torque the model lacks: rotor drag and flapping in a spin, a wrong inertia) is flown, not reported
        candidates = [i for i in range(4) if departure[i] < -threshold]
        depth = [0.0] * 4
        if not candidates:
            return depth
        u = [max(x, 1e-6) for x in thrust_n]
        faulty: list[int] = []
        while candidates:
            best = None
            for j in candidates:
                rotors = faulty + [j]
                fit = self.fault_depths(rotors, departure, u)
                if fit[-1] > threshold and (best is None or fit[-1] > best[1][-1]):
                    best = (j, fit)
            if best is None:
                break
            faulty.append(best[0])
            candidates.remove(best[0])
            depth = [0.0] * 4
            for i, d in zip(faulty, best[1]):
                depth[i] = d
        return depth

    def fault_depths(self, rotors, departure, u) -> list[float]:
        """Fault depths (1 - m) of ``rotors`` (indices 0..3) fitting the thrust deficit r = departure u
        (``departure`` = m_hat - 1 and ``u`` N, sequences of 4) with the yaw direction v free: each of
        them explains its own component of r, so v's coefficient is the least squares over the
        others' components (none with four rotors faulty: then v lies in their span)."""
        v = self._yaw
        others = [k for k in range(4) if k not in rotors]
        # the sums over lists, not generators: the same terms in the same order, without a generator's resume per term
        vv = sum([v[k] * v[k] for k in others])
        beta = sum([v[k] * departure[k] * u[k] for k in others]) / vv if vv > 1e-12 else 0.0
        return [-(departure[i] * u[i] - beta * v[i]) / u[i] for i in rotors]

    def _detect(self, t, m_hat, thrust_n, common_mode):
        s = self.settings
        # a common mode raises no event: no isolation to compute on the loop's hot path then
        depth = (0.0,) * 4 if common_mode else self._isolated_fault(m_hat, thrust_n)
        for i in range(4):
            if i == self.lost:
                continue  # declared lost, announced once: nothing it reads now is news
            if t < self._quiet_until_s:
                self._since[i] = None
                continue
            # departed, and explained as this rotor's fault; a rotor commanded below the informative
            # thrust is no evidence either way (its m_hat is the thrust noise over a small u: measured
            # 0.80-1.12 on a lost rotor's diagonal partner held at u_min, 8 alarms in one relaxed hover)
            departed = depth[i] != 0.0 and thrust_n[i] >= self._informative_n
            if not departed:
                self._since[i] = None
                if self._reported[i]:
                    # re-armed once back within tolerance for REARM_S: a rotor read near the threshold
                    # (rotor drag biasing m_hat by 0.1-0.3 in a spin) is one alarm, not one per crossing
                    self._back_since[i] = t if self._back_since[i] is None else self._back_since[i]
                    if t - self._back_since[i] >= REARM_S:
                        self._reported[i], self._back_since[i] = False, None
                continue
            self._back_since[i] = None
            if self._since[i] is None:
                self._since[i] = t
            if t < self._settle_until_s and self._since[i] > self._settle_from_s:
                self._since[i] = None  # begun after the last event, while the air's torque settles (reset)
                continue
            if not self._reported[i] and t - self._since[i] >= s.fault_confirm_s:
                self._reported[i] = True
                self._calibrating_from = t  # a new operating point: the collective converges afresh
                self._settling, self._settle_from_s = True, t  # and the air's torque moves to it (reset's docstring)
                self.events.append(FaultEvent(t, i + 1, float(m_hat[i])))
