"""The fault-tolerant controller of Fig. 2: diagnosis -> equilibrium table -> NMPC.

Each control cycle (one IMU sample):

1. :class:`~companion.diagnosis.FaultDiagnosis` turns the IMU sample and the thrust the
   rotors should have produced into the effectiveness estimate m_hat (eq. 6) and the
   in-flight mass estimate;
2. m_hat and the mass enter the NMPC's prediction model (eq. 10) as runtime parameters;
3. the precomputed dynamic-equilibrium table gives the references omega_de, u_de and
   (q1^2 + q2^2)_de of the least-yaw-rate equilibrium for m_hat (Sec. III-C);
4. the compiled C/GMRES NMPC returns the four rotor thrusts (N), within [u_min, u_max].

Motors: when the vehicle's ``motor_time_constant_s`` is > 0, the controller runs the
first-order lag model on its own commands. Its rotor thrusts extend the NMPC's state (the
NMPC plans through the lag) and its interval mean is what diagnosis compares the
estimated thrust with.

One fixed set of weights serves all faults. In classes (c) and (d) the table's best effort
is flown and :meth:`status` flags it (``flagged``).

The other modes, each its own state machine in :mod:`companion.modes`, wired here:

* a rotor lost completely, with a hover in the gyro's range (:mod:`companion.modes.manoeuvre`): the
  planned manoeuvre into the relaxed hover is flown instead of the NMPC, and the diagnosis holds that
  rotor lost (:meth:`~companion.diagnosis.FaultDiagnosis.declare_lost`) until the next engagement;
  when it ends the NMPC restarts from the measured state. :attr:`manoeuvre` is the one flown (None:
  none); :meth:`status` shows it.
* emergency descent (classes c and d with a descending equilibrium, ``Reference.descent_mps2`` > 0;
  :mod:`companion.modes.descent`): the NMPC gets the descent's rates, thrusts and tilt and a vertical
  reference descending from the measured state, per stage over the horizon. When it ends the vehicle
  holds where it is. :attr:`descent` says whether one is flown (the companion announces it).
* no equilibrium at all, not even descending (the table's source 'none'; :mod:`companion.modes.motor_cut`):
  the motors are cut to u_min until ``engage``. :attr:`motors_cut_s` says when (None: not cut).
* degraded (:mod:`companion.modes.degraded`): when the NMPC has no accepted solution, the LQR about
  the current equilibrium (during a descent linearised at gravity g - a, where the descent is an
  equilibrium, and tracking the descent flown from its start).

m_hat beyond :data:`GRID_SLACK` times the table's largest effectiveness starts no descent and cuts
nothing.

Variants, for the paper's comparison (Sec. IV-B, Table IV): ``proposed`` (DES
references), ``no-des`` (fixed hover references, penalty on) and ``no-des-no-penalty``
(fixed hover references, penalty gain 0). All use the diagnosis in the model.
"""

from __future__ import annotations

import logging
import math
import time
from typing import NamedTuple

import numpy as np

from firmware_bridge.samples import (
    AttitudeSample,
    ImuSample,
    PositionSample,
    all_finite,
    check_finite,
    float_list,
    require_finite,
)

from . import model
from .config import ControllerSettings, DisturbanceSettings, SolverSettings, Vehicle, load_controller, load_solver, load_vehicle
from .controller import (
    NO_INPUTS,
    CycleInputs,
    CycleReport,
    DescentStarted,
    Event,
    FaultDiagnosed,
    ManoeuvreEnded,
    ManoeuvreStarted,
    Mode,
    MotorsCut,
    SolverHealth,
)
from .diagnosis import FaultDiagnosis
from .disturbance import DisturbanceEstimate, DisturbanceObserver, disturbed_reference, settling_time_s, thrust_per_torque
from .equilibrium import Reference, ReferenceTable, load_table
from .modes.degraded import DegradedMode
from .modes.descent import Descent, EmergencyDescent
from .modes.manoeuvre import RotorLossManoeuvre
from .modes.motor_cut import MotorCut
from .nmpc import NmpcController, NmpcParameters
from .records import CONTROLLER_RECORDS
from .rotor_loss.cache import load_transitions
from .rotor_loss.tracker import TransitionTracker

__all__ = ["VARIANTS", "CycleRecord", "FaultTolerantController", "equilibrium_parameters", "rate_penalty_gain"]

VARIANTS = ("proposed", "no-des", "no-des-no-penalty")

log = logging.getLogger(__name__)

#: m_hat beyond this multiple of the table's largest effectiveness (1.2) starts no descent and cuts nothing
GRID_SLACK = 1.25


class CycleRecord(NamedTuple):
    """What one control cycle saw and decided (for logs, plots and metrics); a NamedTuple, built every cycle
    (:mod:`companion.controller` says why)."""

    time_s: float
    state: np.ndarray  # the 13-state measured (the NMPC also gets the lag model's thrusts)
    effectiveness: np.ndarray  # m_hat
    thrust_n: np.ndarray  # command sent
    parameters: NmpcParameters
    class_letter: str  # class of the equilibrium reference, 'a'..'d' ('-' for fixed-reference variants)
    residual: float  # NMPC ||F||
    solve_time_s: float


def rate_penalty_gain(settings: ControllerSettings, variant: str = "proposed") -> float:
    """gamma of eq. (11) for ``variant``: the configured gain, 0 when disabled or for ``no-des-no-penalty``."""
    penalty = settings.rate_penalty
    return penalty.gain if penalty.enabled and variant != "no-des-no-penalty" else 0.0


def diagnose(diagnosis: FaultDiagnosis, observer: DisturbanceObserver, imu: ImuSample, x, thrust_n, previous: DisturbanceEstimate,
             hold: bool = False) -> tuple[np.ndarray, DisturbanceEstimate]:
    """One IMU sample through the diagnosis (eq. 6) and the disturbance observer, wired as the controller
    flies them: with ``separate_torque_from_faults`` the rotors are fitted without the ``previous``
    estimate's torque and the observer predicts with the effectiveness the faults explain
    (:mod:`companion.disturbance`). ``x``: the measured state (13; inertial position m, velocity m/s,
    body rate rad/s, quaternion); ``thrust_n`` (4, N): the thrust believed to have acted over the sample's
    interval; ``hold``: freeze the estimate. Returns (m_hat, the estimate)."""
    separate = observer.settings.separate_torque_from_faults
    # the estimate held by its own diagnosis transient or a saturated gyro, not by the caller (a manoeuvre or a
    # descent, which set their own terms for the diagnosis): the torque it has not taken up delays a second fault
    m_hat = diagnosis.update(imu, thrust_n, previous.torque_nm if separate else (0.0, 0.0, 0.0),
                             separate and previous.held and not hold)
    estimate = observer.update(float(imu.time_s), x, thrust_n, m_hat, diagnosis.mass_kg, hold,
                               diagnosis.fault_effectiveness if separate else None)
    return m_hat, estimate


def diagnosis_quiet_s(settings: DisturbanceSettings) -> float:
    """How long (s) after engagement the diagnosis confirms no fault: the torque channel's settling time
    when the torque is told from the faults (a torque there before engagement is the observer's to take
    up, not a fault to report), else 0."""
    return settling_time_s(settings.torque_bandwidth_radps) if settings.enabled and settings.separate_torque_from_faults else 0.0


def equilibrium_parameters(
    m_hat, reference: Reference, position_ref_m, velocity_ref_mps, gain: float, mass_kg: float,
    disturbance: DisturbanceEstimate | None = None, gravity_mps2: float = 9.81, thrust_per_torque=None,
) -> NmpcParameters:
    """The proposed controller's NMPC parameters (Fig. 2): m_hat in the model, the equilibrium's references.

    Args:
        m_hat: diagnosed rotor effectiveness (4).
        reference: the equilibrium table's answer for ``m_hat`` (omega_de rad/s body, u_de N, tilt).
        position_ref_m, velocity_ref_mps: the position and velocity to hold (3 each; inertial z up, m, m/s).
        gain: the rate-penalty gain gamma of eq. (11) (:func:`rate_penalty_gain`).
        mass_kg: the mass of the prediction model (the diagnosis' estimate). The table is
            for the configured mass, so query it at m_hat * configured / estimated mass: the
            same effective thrusts hold both.
        disturbance: the observer's external force (N, inertial) and torque (N m, body), None: none.
            It enters the NMPC's model, and the thrust and tilt references are corrected for the
            force and, given the rotors' ``thrust_per_torque`` (4 x 3), the torque
            (:func:`companion.disturbance.disturbed_reference`, with ``gravity_mps2``).
    """
    m = float_list(m_hat)
    thrust, tilt = reference.thrust_n, reference.tilt
    force, torque = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    if disturbance is not None:
        force, torque = disturbance.force_n, disturbance.torque_nm
        thrust, tilt = disturbed_reference(thrust, tilt, reference.rate_radps, force, mass_kg, gravity_mps2, torque, m, thrust_per_torque)
    return NmpcParameters(effectiveness=m, position_ref_m=position_ref_m, velocity_ref_mps=velocity_ref_mps,
                          rate_ref_radps=reference.rate_radps, thrust_ref_n=thrust, tilt_ref=tilt, rate_penalty_gain=gain,
                          mass_kg=mass_kg, force_ext_n=force, torque_ext_nm=torque)


class FaultTolerantController:
    """Fig. 2 in one object. Build with :meth:`build`, then ``engage`` and ``update`` each cycle.

    Args:
        nmpc: a built :class:`NmpcController`.
        table: the equilibrium reference table (unused by the fixed-reference variants).
        variant: one of :data:`VARIANTS`.
    """

    def __init__(
        self,
        nmpc: NmpcController,
        table: ReferenceTable | None,
        variant: str = "proposed",
        trackers: dict[int, TransitionTracker] | None = None,
    ):
        if variant not in VARIANTS:
            raise ValueError(f"unknown controller variant {variant!r}; expected one of {', '.join(VARIANTS)}")
        if variant == "proposed" and table is None:
            raise ValueError("the proposed controller needs the equilibrium reference table")
        self.nmpc = nmpc
        self.table = table
        self.variant = variant
        self.vehicle: Vehicle = nmpc.vehicle
        self.settings: ControllerSettings = nmpc.controller
        self.diagnosis = FaultDiagnosis(self.vehicle, self.settings.diagnosis)
        self.disturbance = DisturbanceObserver(self.vehicle, self.settings.disturbance)
        self._gain = rate_penalty_gain(self.settings, variant)
        self._budget_s = nmpc.cycle_budget_s
        self._hover = NmpcParameters.hover(self.vehicle, self.settings).replace(rate_penalty_gain=self._gain)
        self._target = None
        self._ref: Reference | None = None  # the table's last answer (proposed variant)
        self.degraded_mode = DegradedMode(self.vehicle)
        self._degraded_due: tuple | None = None  # (t, params) of the degraded mode's preparation still to do
        self.emergency_descent = EmergencyDescent(np.arange(nmpc.grid_points + 1) / nmpc.grid_points)
        self.motor_cut = MotorCut(self.vehicle.thrust_min_n)
        self.rotor_loss = RotorLossManoeuvre(trackers or {}, self.vehicle.hover_thrust_n)
        # m_hat within [0, GRID_SLACK x the table's largest m]: a diagnosis to act on (the healthy rotors of a
        # spinning vehicle read up to 1.3 while the fault is diagnosed; a link that loses the commands, 12)
        self._grid_top = GRID_SLACK * float(table.axis[-1]) if table is not None else math.inf
        self._in_grid = True  # the last query's m_hat near the table's grid
        self._needs_reset, self._reset_resumes = True, False  # reset at the next update; resumed: in flight, not an engagement
        self._command = np.full(4, self.vehicle.hover_thrust_n)
        self._command_before = self._command.copy()  # the command before it, N: acting until the last one arrived
        self._rotor_thrust = self._command.copy()  # the lag model's thrusts, N
        self._t_prev = None
        #: the time (s) the caller measured from the last sample to its command leaving for the motors:
        #: over the next interval the diagnosis (and the lag model) take the command before it to act
        #: until then (0: at once, as in lockstep and in-process flights, whose clocks wait for it)
        self.command_delay_s = 0.0
        self._disturbance = DisturbanceEstimate.zero()  # the observer's last estimate
        self._thrust_per_torque = thrust_per_torque(self.vehicle)  # 4 x 3, N per N m: the torque's reference correction
        # u_min, u_max and the hover thrust (N; the last a property computed on each read): _safe_command's, every cycle
        self._thrust_bounds_n = (self.vehicle.thrust_min_n, self.vehicle.thrust_max_n, self.vehicle.hover_thrust_n)
        self.last: CycleRecord | None = None
        self.recording = False  # keep every CycleRecord (for save_records)
        self.records: list[CycleRecord] = []

    @classmethod
    def build(
        cls,
        variant: str = "proposed",
        vehicle: Vehicle | None = None,
        controller: ControllerSettings | None = None,
        solver: SolverSettings | None = None,
        progress: bool = True,
    ) -> FaultTolerantController:
        """Compile (or load) the NMPC and load (or build) the equilibrium table for the vehicle."""
        vehicle = vehicle or load_vehicle()
        controller = controller or load_controller()
        nmpc = NmpcController.build(vehicle, controller, solver or load_solver())
        table = load_table(vehicle, progress=progress) if variant == "proposed" else None
        period = controller.sampling_period_s
        trackers = ({r: TransitionTracker(p, vehicle, control_period_s=period) for r, p in load_transitions(vehicle).items()}
                    if variant == "proposed" else {})
        return cls(nmpc, table, variant, trackers)

    # ------------------------------------------------------------------ the modes' state
    @property
    def degraded(self) -> bool:
        """Flying the degraded mode's LQR (the NMPC has no accepted solution)."""
        return self.degraded_mode.active

    @property
    def degraded_cycles(self) -> int:
        """Cycles flown degraded since the controller was built."""
        return self.degraded_mode.cycles

    @property
    def degraded_episodes(self) -> int:
        """Degraded episodes started since the controller was built."""
        return self.degraded_mode.episodes

    @property
    def lqr_designs(self) -> int:
        """The degraded mode's LQR gains designed since the controller was built."""
        return self.degraded_mode.designs

    @property
    def descent(self) -> Descent | None:
        """The emergency descent being flown (None: none)."""
        return self.emergency_descent.descent

    @property
    def descents(self) -> list[Descent]:
        """Every emergency descent started since engage (the first for metrics)."""
        return self.emergency_descent.descents

    @property
    def motors_cut_s(self) -> float | None:
        """When the motors were cut (s; None: not cut)."""
        return self.motor_cut.cut_s

    @property
    def manoeuvre(self) -> TransitionTracker | None:
        """The rotor-loss manoeuvre being flown (None: none)."""
        return self.rotor_loss.flown

    @property
    def manoeuvres(self) -> int:
        """Rotor-loss manoeuvres started since engage."""
        return self.rotor_loss.count

    @property
    def cycle_budget_s(self) -> float:
        """Wall-clock time (s) one :meth:`update` may take at the configured period, NMPC included;
        0: unbounded. When samples come further apart it scales with the measured interval.

        Defaults to the solver's ``cycle_budget_fraction`` of the sampling period. A simulation
        that must be reproducible whatever the machine's load sets 0 (see ``sim.runner``)."""
        return self._budget_s

    @cycle_budget_s.setter
    def cycle_budget_s(self, seconds: float) -> None:
        if not (math.isfinite(seconds) and seconds >= 0.0):
            raise ValueError(f"cycle_budget_s must be finite and >= 0, got {seconds}")
        self._budget_s = float(seconds)
        self.nmpc.set_cycle_budget(self._budget_s)

    # ------------------------------------------------------------------ life cycle
    def engage(self, position_m, velocity_mps=(0.0, 0.0, 0.0), keep_diagnosis: bool = False) -> None:
        """Hold ``position_m`` (inertial, z up) from the next update on; restarts the solver and
        the diagnosis (``keep_diagnosis``: not the diagnosis: m_hat, mass and fault events stay,
        as after a telemetry loss, when the rotors are what they were)."""
        self._target = (tuple(check_finite("engage position", position_m)), tuple(check_finite("engage velocity", velocity_mps)))
        self._needs_reset, self._reset_resumes = True, False
        if not keep_diagnosis:
            self.diagnosis.reset(diagnosis_quiet_s(self.disturbance.settings))
            self.disturbance.reset()
        else:
            self.disturbance.restart()
        self._command = np.full(4, self.vehicle.hover_thrust_n)
        self._command_before = self._command.copy()
        self._rotor_thrust = self._command.copy()
        self._t_prev = None
        self.command_delay_s = 0.0
        self.degraded_mode.reset()
        self._degraded_due = None
        self.emergency_descent.reset()
        self.motor_cut.reset()
        self.rotor_loss.reset()

    def cycle(self, imu: ImuSample, attitude: AttitudeSample, position: PositionSample,
              inputs: CycleInputs | None = None) -> tuple[np.ndarray, CycleReport]:
        """One control cycle for the companion's loop (:class:`companion.controller.Controller`): the loop's
        ``inputs`` applied (command delay, the diagnosis skipping the sample or restarting after a gap),
        :meth:`update`, and the cycle's :class:`~companion.controller.CycleReport`."""
        inputs = NO_INPUTS if inputs is None else inputs
        self.command_delay_s = inputs.command_delay_s
        if inputs.after_gap or not inputs.learn:
            if inputs.after_gap:
                self.diagnosis.mark_gap()
            if not inputs.learn:
                self.diagnosis.skip_next()
            # nor does the disturbance observer learn from it: over the interval the thrust was not the one
            # believed (a late command) or the state was predicted, and the difference is no disturbance
            self.disturbance.restart()
        # the modes' state machines read directly, before and after (the properties cost a call each)
        rotor_loss, emergency, motor_cut, diagnosis = self.rotor_loss, self.emergency_descent, self.motor_cut, self.diagnosis
        faults_before = len(diagnosis.events)
        manoeuvre_before, descent_before, cut_before = rotor_loss.flown, emergency.descent, motor_cut.cut_s
        u = self.update(imu, attitude, position)
        r = self.last
        manoeuvre, descent, cut = rotor_loss.flown, emergency.descent, motor_cut.cut_s
        events = ()
        if (len(diagnosis.events) > faults_before or manoeuvre is not manoeuvre_before
                or (descent is not descent_before and descent is not None) or (cut_before is None and cut is not None)):
            events = self._events(r.time_s, faults_before, manoeuvre_before, descent_before, cut_before)
        info = self.nmpc.last
        active = manoeuvre is None and info is not None
        if manoeuvre is not None:
            mode = Mode.MANOEUVRE
        elif cut is not None:
            mode = Mode.MOTORS_CUT
        elif self.degraded_mode.active:
            mode = Mode.DEGRADED
        elif descent is not None:
            mode = Mode.DESCENT
        else:
            mode = Mode.NMPC
        report = CycleReport(
            time_s=r.time_s,
            mode=mode,
            m_hat=tuple(r.effectiveness.tolist()),
            mass_kg=diagnosis.mass_kg,
            equilibrium=r.class_letter,
            solver=SolverHealth(active, not (active and info.unsolved), self.nmpc.budget_count, r.solve_time_s, r.residual),
            rotor_thrust_n=tuple(self._rotor_thrust.tolist()) if self.vehicle.motor_time_constant_s > 0.0 else None,
            descent_acceleration_mps2=descent.acceleration_mps2 if descent is not None else None,
            motors_cut_s=cut,
            manoeuvre_rotor=manoeuvre.transition.rotor if manoeuvre is not None else None,
            events=events,
        )
        return u, report

    def _events(self, time_s: float, faults_before: int, manoeuvre_before, descent_before, cut_before) -> tuple[Event, ...]:
        """What happened in the cycle at ``time_s``, from the modes' state before it: the faults diagnosed
        after the first ``faults_before``, a manoeuvre ended or started, a descent started, the motors cut."""
        events: list[Event] = [FaultDiagnosed(e.time_s, e.rotor, e.effectiveness) for e in self.diagnosis.events[faults_before:]]
        manoeuvre = self.manoeuvre
        if manoeuvre is not manoeuvre_before:
            if manoeuvre_before is not None:
                events.append(ManoeuvreEnded(time_s, manoeuvre_before.transition.rotor))
            if manoeuvre is not None:
                events.append(ManoeuvreStarted(time_s, manoeuvre.transition.rotor))
        if self.descent is not descent_before and self.descent is not None:
            events.append(DescentStarted(self.descent.start_time_s, self.descent.start_acceleration_mps2))
        if cut_before is None and self.motors_cut_s is not None:
            events.append(MotorsCut(self.motors_cut_s))
        return tuple(events)

    def update(self, imu: ImuSample, attitude: AttitudeSample, position: PositionSample) -> np.ndarray:
        """One control cycle; returns the rotor thrusts (4, N, PX4 motor order) to command.

        Raises MeasurementError on non-finite telemetry (the caller keeps the previous command).
        """
        cycle_start = time.perf_counter()
        if self._target is None:
            raise RuntimeError("FaultTolerantController.update before engage()")
        # plain floats, then one array: numpy checks, a concatenate and a normalisation in place cost more than the numbers
        values = float_list(position.position_m) + float_list(position.velocity_mps) + float_list(imu.rate_radps)
        q0, q1, q2, q3 = quaternion = float_list(attitude.quaternion)
        if not (all_finite(values) and all_finite(quaternion)):
            require_finite(("position", position.position_m), ("velocity", position.velocity_mps),
                           ("IMU body rate", imu.rate_radps), ("attitude quaternion", attitude.quaternion))
        norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)  # summed in order, as numpy's dot of four: the same bits
        values += [q0 / norm, q1 / norm, q2 / norm, q3 / norm] if norm > 0.0 else [math.nan] * 4  # 0 / 0 as numpy divides it
        x = np.array(values)
        t = float(imu.time_s)
        tau = self.vehicle.motor_time_constant_s
        t_prev = self._t_prev
        dt = t - t_prev if t_prev is not None and t > t_prev else 0.0
        if tau > 0.0 or not self.command_delay_s <= 0.0:
            expected, thrust_now = model.mean_delayed_thrust(self._rotor_thrust, self._command_before, self._command, dt,
                                                             self.command_delay_s, tau)
        else:  # no lag and no delay: the command acted over the whole interval (not copied: nothing writes to it)
            expected = self._command
        rotor_loss, emergency, motor_cut = self.rotor_loss, self.emergency_descent, self.motor_cut
        # the external force and torque beyond the fault-aware model, held while a fault's diagnosis
        # is transient and while the manoeuvre of a lost rotor, a descent or the cut motors are flown
        hold = rotor_loss.flown is not None or emergency.descent is not None or motor_cut.cut_s is not None
        m_hat, self._disturbance = diagnose(self.diagnosis, self.disturbance, imu, x, expected, self._disturbance, hold)
        if tau > 0.0:
            self._rotor_thrust = thrust_now
            x = np.concatenate([x, self._rotor_thrust])
        self._t_prev = t
        params, class_letter = self._parameters(m_hat)
        trajectory = None
        # once the motors are cut no descent starts: with every rotor at u_min the diagnosis reads noise
        if self._ref is not None and motor_cut.cut_s is None and (
                emergency.descent is not None or emergency.confirmed(t, x, self._ref, self._in_grid)):
            params, trajectory = self._descent_reference(t, x, params)
        if self._manoeuvre_flown(t, x, m_hat, expected):
            u = self._safe_command(rotor_loss.command(t, x))
            self._command_before, self._command = self._command, u
            # the record keeps the command itself (nothing writes to it), the caller gets a copy
            self.last = CycleRecord(t, x[: model.STATE_SIZE], m_hat, u, params, class_letter, math.nan, 0.0)
            if self.recording:
                self.records.append(self.last)
            return u.copy()
        self._prepare_degraded_mode()  # a preparation left by a caller that does not call after_command
        start = time.perf_counter()
        if self._budget_s > 0.0:
            # the budget is a fraction of the period, and the period is the measured interval when
            # telemetry comes slower than configured; the NMPC gets what is left (0.1 ms at least)
            budget = self._budget_s * max(1.0, dt / self.settings.sampling_period_s)
            self.nmpc.set_cycle_budget(max(budget - (start - cycle_start), 1e-4))
        nmpc = self.nmpc
        nmpc.refine(emergency.descent is not None)
        if self._needs_reset:
            u = nmpc.reset(t, x, params, reference_trajectory=trajectory, resumed=self._reset_resumes)
            self._needs_reset = False
        else:
            u = nmpc.update(t, x, params, reference_trajectory=trajectory)
        info = nmpc.last
        if info.unsolved:
            self.degraded_mode.prepare(t, params)
            u = self.degraded_mode.command(t, x[: model.STATE_SIZE], params, u)
        else:
            self.degraded_mode.end(t)
            self._degraded_due = (t, params)
        elapsed = time.perf_counter() - start
        if self._ref is not None and (motor_cut.cut_s is not None or motor_cut.confirmed(t, x, self._ref, self._in_grid)):
            u = motor_cut.command(t, self.diagnosis.effectiveness)
        u = self._safe_command(u)
        self._command_before, self._command = self._command, u
        # the record keeps the command itself (nothing writes to it), the caller gets a copy
        self.last = CycleRecord(t, x[: model.STATE_SIZE], m_hat, u, params, class_letter, info.residual, elapsed)
        if self.recording:
            self.records.append(self.last)
        return u.copy()

    def after_command(self) -> None:
        """What can wait until the cycle's command has left (:class:`companion.controller.Controller`):
        the degraded mode's LQR kept designed for the current equilibrium. Its design (a Riccati
        equation: 0.5-1.6 ms here, up to 4 ms with scipy's solver when this was measured) falls on a
        fault's first samples, the cycles whose NMPC update needs its whole budget: designed before
        the update, it spent that budget at the second fault of the
        real-time 100 Hz Fig. 4 (3.5-3.9 ms before the NMPC instead of 0.5), the update was cut, and the
        LQR about the healthy equilibrium flew the fault's onset (17-60 mm off instead of 5 mm)."""
        self._prepare_degraded_mode()

    def _prepare_degraded_mode(self) -> None:
        if self._degraded_due is not None:
            t, params = self._degraded_due
            self._degraded_due = None
            self.degraded_mode.prepare(t, params)

    # ------------------------------------------------------------------ the modes' wiring
    def _manoeuvre_flown(self, t: float, x, m_hat, thrust_n) -> bool:
        """Start, continue or end the planned manoeuvre of a lost rotor (``m_hat`` diagnosed with the
        thrusts ``thrust_n`` acting, N); True while it is flown."""
        if self.rotor_loss.flown is not None:
            if self.rotor_loss.continues(t, m_hat, thrust_n):
                return True
            self._needs_reset = self._reset_resumes = True  # the NMPC restarts from the measured state, in flight
            return False
        if self.emergency_descent.descent is not None or self.motor_cut.cut_s is not None:
            return False
        rotor = self.rotor_loss.start(t, x, m_hat, self._target[0])
        if rotor is None:
            return False
        self.diagnosis.declare_lost(rotor)
        tracker = self.rotor_loss.flown
        self.diagnosis.quiet_until(t + tracker.transition.duration_s - tracker.plan_time_s(t))
        self.degraded_mode.active = False  # the NMPC is idle while the manoeuvre is flown
        return True

    def _descent_reference(self, t: float, x: np.ndarray, params: NmpcParameters):
        """The emergency descent's cycle: its parameters and per-stage (N+1, 6) position/velocity
        reference (None once it has ended: the vehicle then holds where it is)."""
        step = self.emergency_descent.step(t, x, params, self._ref, self._in_grid, self._target[0], self.nmpc.horizon_s(t))
        if step.ended:
            self.degraded_mode.use_hover()
            self._target = (tuple(float(v) for v in x[model.POSITION]), (0.0, 0.0, 0.0))
            self._needs_reset = self._reset_resumes = True  # the NMPC restarts from the measured state, without the trajectory
            return params.replace(position_ref_m=self._target[0], velocity_ref_mps=self._target[1]), None
        self.degraded_mode.follow_descent(self.descent.acceleration_mps2)
        return step.params, step.trajectory

    def _safe_command(self, u) -> np.ndarray:
        """u with NaN -> hover thrust, clipped to [u_min, u_max] (plain Python on four numbers:
        np.nan_to_num + np.clip cost ~25 us per cycle here)."""
        lo, hi, hover = self._thrust_bounds_n
        out = [hover if c != c else (lo if c < lo else hi if c > hi else c) for c in np.asarray(u, dtype=float).tolist()]
        return np.array(out)

    def save_records(self, path) -> None:
        """Write the recorded cycles as :data:`companion.records.CONTROLLER_RECORDS` (npz, no pickle)."""
        r = self.records
        CONTROLLER_RECORDS.write(
            path,
            time_s=[c.time_s for c in r],
            state=[c.state for c in r],
            effectiveness_hat=[c.effectiveness for c in r],
            thrust_n=[c.thrust_n for c in r],
            rate_ref_radps=[c.parameters.rate_ref_radps for c in r],
            thrust_ref_n=[c.parameters.thrust_ref_n for c in r],
            tilt_ref=[c.parameters.tilt_ref for c in r],
            position_ref_m=[c.parameters.position_ref_m for c in r],
            class_letter=[c.class_letter for c in r],
            residual=[c.residual for c in r],
            solve_time_s=[c.solve_time_s for c in r],
            fault_events=[(e.time_s, e.rotor, e.effectiveness) for e in self.diagnosis.events],
        )

    def _parameters(self, m_hat) -> tuple[NmpcParameters, str]:
        position, velocity = self._target
        mass = self.diagnosis.mass_kg
        d = self._disturbance
        if self.variant != "proposed":
            m = float_list(m_hat)
            h = self._hover
            thrust, tilt = disturbed_reference(h.thrust_ref_n, h.tilt_ref, h.rate_ref_radps, d.force_n, mass, self.vehicle.gravity_mps2,
                                               d.torque_nm, m, self._thrust_per_torque)
            return h.replace(effectiveness=m, position_ref_m=position, velocity_ref_mps=velocity, mass_kg=mass, thrust_ref_n=thrust,
                             tilt_ref=tilt, force_ext_n=d.force_n, torque_ext_nm=d.torque_nm), "-"
        scale = self.diagnosis.mass_scale
        m0, m1, m2, m3 = float_list(m_hat)  # plain floats: no numpy on four numbers
        q0, q1, q2, q3 = query = [m0 / scale, m1 / scale, m2 / scale, m3 / scale]
        ref = self._ref = self.table.query(query)
        top = self._grid_top
        self._in_grid = 0.0 <= q0 <= top and 0.0 <= q1 <= top and 0.0 <= q2 <= top and 0.0 <= q3 <= top
        return (equilibrium_parameters(m_hat, ref, position, velocity, self._gain, mass, d, self.vehicle.gravity_mps2,
                                      self._thrust_per_torque),
                ref.class_letter)

    def status(self) -> dict:
        """Figures for the once-a-second status line and for metrics."""
        if self.last is None:
            return {"engaged": self._target is not None}
        r = self.last
        return {
            "variant": self.variant,
            "solver_time_us": r.solve_time_s * 1e6,
            "residual_norm": r.residual,
            "effectiveness": r.effectiveness.round(3).tolist(),
            "equilibrium": r.class_letter,
            "mass_kg": round(self.diagnosis.mass_kg, 4),
            "disturbance_force_n": [round(v, 4) for v in self._disturbance.force_n],
            "disturbance_torque_nm": [round(v, 5) for v in self._disturbance.torque_nm],
            **({"rotor_thrust_n": self._rotor_thrust.tolist()} if self.vehicle.motor_time_constant_s > 0.0 else {}),
            "degraded": self.degraded,
            "degraded_cycles": self.degraded_cycles,
            "flagged": r.class_letter in ("c", "d"),
            "faults": [(e.time_s, e.rotor, round(e.effectiveness, 3)) for e in self.diagnosis.events],
            **({"emergency_descent": self.descent.acceleration_mps2} if self.descent is not None else {}),
            **({"motors_cut": self.motors_cut_s} if self.motors_cut_s is not None else {}),
            **({"rotor_loss_manoeuvre": self.manoeuvre.transition.rotor} if self.manoeuvre is not None else {}),
        }
