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

One fixed set of weights serves all faults; nothing switches. In classes (c) and (d)
the table's best effort is flown and :meth:`status` flags it (``flagged``).

Variants, for the paper's comparison (Sec. IV-B, Table IV): ``proposed`` (DES
references), ``no-des`` (fixed hover references, penalty on) and ``no-des-no-penalty``
(fixed hover references, penalty gain 0). All use the diagnosis in the model.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample, check_finite

from . import model
from .config import ControllerSettings, SolverSettings, Vehicle, load_controller, load_solver, load_vehicle
from .diagnosis import FaultDiagnosis
from .equilibrium import Reference, ReferenceTable, load_table
from .fallback import EquilibriumLqr
from .nmpc import NmpcController, NmpcParameters
from .records import CONTROLLER_RECORDS

__all__ = ["VARIANTS", "CycleRecord", "FaultTolerantController", "equilibrium_parameters", "rate_penalty_gain"]

VARIANTS = ("proposed", "no-des", "no-des-no-penalty")

log = logging.getLogger(__name__)

# the degraded mode's gain is designed again at most this often while a fault develops
_LQR_FOLLOW_S = 0.05


@dataclass(frozen=True)
class CycleRecord:
    """What one control cycle saw and decided (for logs, plots and metrics)."""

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


def equilibrium_parameters(
    m_hat, reference: Reference, position_ref_m, velocity_ref_mps, gain: float, mass_kg: float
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
    """
    return NmpcParameters(
        effectiveness=tuple(float(v) for v in m_hat),
        position_ref_m=position_ref_m,
        velocity_ref_mps=velocity_ref_mps,
        rate_ref_radps=reference.rate_radps,
        thrust_ref_n=reference.thrust_n,
        tilt_ref=reference.tilt,
        rate_penalty_gain=gain,
        mass_kg=mass_kg,
    )


class FaultTolerantController:
    """Fig. 2 in one object. Build with :meth:`build`, then ``engage`` and ``update`` each cycle.

    Args:
        nmpc: a built :class:`NmpcController`.
        table: the equilibrium reference table (unused by the fixed-reference variants).
        variant: one of :data:`VARIANTS`.
    """

    def __init__(self, nmpc: NmpcController, table: ReferenceTable | None, variant: str = "proposed"):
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
        self._gain = rate_penalty_gain(self.settings, variant)
        self._budget_s = nmpc.cycle_budget_s
        self._lqr = EquilibriumLqr(self.vehicle)
        self.degraded = False  # flying the LQR fallback (the NMPC has no accepted solution)
        self.degraded_cycles = 0
        self.degraded_episodes = 0
        self.lqr_designs = 0
        self._lqr_designed_at_s = -math.inf
        self._hover = NmpcParameters.hover(self.vehicle, self.settings).replace(rate_penalty_gain=self._gain)
        self._target = None
        self._needs_reset = True
        self._command = np.full(4, self.vehicle.hover_thrust_n)
        self._rotor_thrust = self._command.copy()  # the lag model's thrusts, N
        self._t_prev = None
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
        nmpc = NmpcController.build(vehicle, controller or load_controller(), solver or load_solver())
        table = load_table(vehicle, progress=progress) if variant == "proposed" else None
        return cls(nmpc, table, variant)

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
        self._needs_reset = True
        if not keep_diagnosis:
            self.diagnosis.reset()
        self._command = np.full(4, self.vehicle.hover_thrust_n)
        self._rotor_thrust = self._command.copy()
        self._t_prev = None
        self._lqr.forget()  # designed afresh: a flight does not depend on the previous one
        self._lqr_designed_at_s = -math.inf
        self.degraded = False

    def update(self, imu: ImuSample, attitude: AttitudeSample, position: PositionSample) -> np.ndarray:
        """One control cycle; returns the rotor thrusts (4, N, PX4 motor order) to command.

        Raises MeasurementError on non-finite telemetry (the caller keeps the previous command).
        """
        cycle_start = time.perf_counter()
        if self._target is None:
            raise RuntimeError("FaultTolerantController.update before engage()")
        x = np.concatenate(
            [
                check_finite("position", position.position_m),
                check_finite("velocity", position.velocity_mps),
                check_finite("IMU body rate", imu.rate_radps),
                check_finite("attitude quaternion", attitude.quaternion),
            ]
        )
        x[model.QUATERNION] /= np.linalg.norm(x[model.QUATERNION])
        t = float(imu.time_s)
        tau = self.vehicle.motor_time_constant_s
        dt = t - self._t_prev if self._t_prev is not None and t > self._t_prev else 0.0
        expected = model.mean_lagged_thrust(self._rotor_thrust, self._command, dt, tau)
        m_hat = self.diagnosis.update(imu, expected)
        if tau > 0.0:
            self._rotor_thrust = model.lagged_thrust(self._rotor_thrust, self._command, dt, tau)
            x = np.concatenate([x, self._rotor_thrust])
        self._t_prev = t
        params, class_letter = self._parameters(m_hat)
        self._prepare_fallback(params)
        start = time.perf_counter()
        if self._budget_s > 0.0:
            # the budget is a fraction of the period, and the period is the measured interval when
            # telemetry comes slower than configured; the NMPC gets what is left (0.1 ms at least)
            budget = self._budget_s * max(1.0, dt / self.settings.sampling_period_s)
            self.nmpc.set_cycle_budget(max(budget - (start - cycle_start), 1e-4))
        if self._needs_reset:
            u = self.nmpc.reset(t, x, params)
            self._needs_reset = False
        else:
            u = self.nmpc.update(t, x, params)
        if self.nmpc.last.fallback:
            u = self._degraded_command(x[: model.STATE_SIZE], params, u)
        elif self.degraded:
            self.degraded = False
            log.warning("t=%.3f s: NMPC solution accepted again: degraded mode ended (%d degraded cycles in all)", t, self.degraded_cycles)
        elapsed = time.perf_counter() - start
        u = self._safe_command(u)
        self._command = u
        info = self.nmpc.last
        self.last = CycleRecord(t, x[: model.STATE_SIZE], m_hat, u.copy(), params, class_letter, info.residual if info else float("nan"), elapsed)
        if self.recording:
            self.records.append(self.last)
        return u.copy()

    def _prepare_fallback(self, params: NmpcParameters) -> None:
        """Keep the degraded mode's LQR designed for the current equilibrium, before it is needed:
        a design (~1 ms) when m_hat has moved by 0.2 or omega_de by 0.5 rad/s from its point (a fault,
        not m_hat's noise: the gain tolerates that), at most every 0.05 s, inside the cycle's budget
        (the NMPC gets what is left)."""
        point = self._lqr.design_point
        if point is None:
            due = True
        else:
            dm = float(np.max(np.abs(point[0] - params.effectiveness)))
            dw = float(np.max(np.abs(point[1] - params.rate_ref_radps)))
            due = (dm > 0.2 or dw > 0.5) and self._t_prev - self._lqr_designed_at_s >= _LQR_FOLLOW_S
        if due:
            self._lqr.design(params.effectiveness, params.rate_ref_radps, params.thrust_ref_n, params.mass_kg)
            self._lqr_designed_at_s = self._t_prev
            self.lqr_designs += 1

    def _degraded_command(self, x, params: NmpcParameters, plan) -> np.ndarray:
        """The LQR about the current equilibrium; the NMPC's plan if there is no stabilising gain there."""
        if not self.degraded:
            self.degraded = True
            self.degraded_episodes += 1
            log.warning("t=%.3f s: no NMPC solution: degraded mode, LQR about the equilibrium", self._t_prev)
        self.degraded_cycles += 1
        if self._lqr.gain is None:
            return plan
        return self._lqr.command(x, params.position_ref_m, params.velocity_ref_mps)

    def _safe_command(self, u) -> np.ndarray:
        """u with NaN -> hover thrust, clipped to [u_min, u_max] (plain Python on four numbers:
        np.nan_to_num + np.clip cost ~25 us per cycle here)."""
        v = self.vehicle
        lo, hi, hover = v.thrust_min_n, v.thrust_max_n, v.hover_thrust_n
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
        if self.variant != "proposed":
            m = tuple(float(v) for v in m_hat)
            return self._hover.replace(effectiveness=m, position_ref_m=position, velocity_ref_mps=velocity, mass_kg=mass), "-"
        ref = self.table.query(m_hat / self.diagnosis.mass_scale)
        return equilibrium_parameters(m_hat, ref, position, velocity, self._gain, mass), ref.class_letter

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
            "degraded": self.degraded,
            "degraded_cycles": self.degraded_cycles,
            "flagged": r.class_letter in ("c", "d"),
            "faults": [(e.time_s, e.rotor, round(e.effectiveness, 3)) for e in self.diagnosis.events],
        }
