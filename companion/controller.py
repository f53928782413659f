"""What the companion's loop needs from a controller, and what a controller reports each cycle.

:class:`Controller` is the loop's whole view of a controller (:class:`companion.app.CompanionApp`):
``engage`` and ``cycle``. Each cycle takes the samples (paper frames, SI units) and the loop's
:class:`CycleInputs` (the measured command delay, whether the diagnosis may learn from the sample,
whether it follows a gap) and returns the rotor thrusts with a :class:`CycleReport`: the mode flown,
m_hat, the mass estimate, the equilibrium's class, the solver's health, the lagged rotor thrusts and
the :data:`Event` s of the cycle (fault diagnosed, manoeuvre started / ended, descent started,
motors cut). The three built every cycle (:class:`CycleInputs`, :class:`SolverHealth`, :class:`CycleReport`)
are NamedTuples rather than frozen dataclasses: as immutable, at a fifth of the construction cost (a frozen
dataclass's ``__init__`` sets each field through ``object.__setattr__``). The loop announces, logs and
shows what the reports say, and nothing else of the controller: :class:`companion.ftc.FaultTolerantController` implements it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample

__all__ = [
    "Mode",
    "FaultDiagnosed",
    "ManoeuvreStarted",
    "ManoeuvreEnded",
    "DescentStarted",
    "MotorsCut",
    "Event",
    "SolverHealth",
    "CycleInputs",
    "CycleReport",
    "NO_INPUTS",
    "Controller",
    "ThrustOnly",
]


class Mode(StrEnum):
    """What flies the vehicle this cycle."""

    NMPC = "nmpc"  # the NMPC's accepted solution
    DEGRADED = "degraded"  # no accepted NMPC solution: the degraded mode (LQR about the equilibrium, or the last plan)
    MANOEUVRE = "manoeuvre"  # a rotor lost completely: the planned manoeuvre into the relaxed hover
    DESCENT = "descent"  # an emergency descent (no hover for the diagnosed faults)
    MOTORS_CUT = "motors_cut"  # no equilibrium at all: every rotor at u_min
    OTHER = "other"  # a controller without these modes


@dataclass(frozen=True)
class FaultDiagnosed:
    """The diagnosis confirmed a fault of ``rotor`` (1..4) at ``time_s`` (s, autopilot clock), m_hat ``effectiveness``."""

    time_s: float
    rotor: int
    effectiveness: float


@dataclass(frozen=True)
class ManoeuvreStarted:
    """The planned manoeuvre of lost ``rotor`` (1..4) started at ``time_s`` (s)."""

    time_s: float
    rotor: int


@dataclass(frozen=True)
class ManoeuvreEnded:
    """The manoeuvre of ``rotor`` ended at ``time_s`` (s): the NMPC flies again."""

    time_s: float
    rotor: int


@dataclass(frozen=True)
class DescentStarted:
    """An emergency descent started at ``time_s`` (s), descending at ``acceleration_mps2`` (m/s^2, down)."""

    time_s: float
    acceleration_mps2: float


@dataclass(frozen=True)
class MotorsCut:
    """No equilibrium at all: the motors were cut to u_min at ``time_s`` (s), until the next engage."""

    time_s: float


Event = FaultDiagnosed | ManoeuvreStarted | ManoeuvreEnded | DescentStarted | MotorsCut


class SolverHealth(NamedTuple):
    """The NMPC's part in the cycle.

    ``active``: the NMPC ran (False while a manoeuvre is flown, or for a controller without one);
    ``accepted``: its solution was accepted (False: the degraded mode flew); ``budget_cuts``: NMPC updates the
    cycle budget cut short since the controller was built (cumulative); ``solve_time_s``: the NMPC's
    wall time, s; ``residual``: its optimality residual ||F|| (NaN when it did not run)."""

    active: bool = False
    accepted: bool = True
    budget_cuts: int = 0
    solve_time_s: float = 0.0
    residual: float = float("nan")


class CycleInputs(NamedTuple):
    """What the loop tells the controller with a sample.

    ``command_delay_s``: how long after the previous sample its command left for the motors (s; the
    companion's latency plus the autopilot's lateness in sending the sample; 0 in lockstep): the command
    before it acted until then; ``learn``: the diagnosis may learn from this sample (False: a predicted
    sample, or one closing an interval whose command came late); ``after_gap``: the sample follows a gap
    in the evidence (the samples before it were predicted)."""

    command_delay_s: float = 0.0
    learn: bool = True
    after_gap: bool = False


class CycleReport(NamedTuple):
    """What one control cycle decided, for the loop to announce, log and show.

    ``time_s``: the sample's time (s, autopilot clock); ``mode``: :class:`Mode`; ``m_hat``: the rotor
    effectiveness estimate (4, PX4 motor order); ``mass_kg``: the mass estimate (None: the vehicle's);
    ``equilibrium``: the class of the equilibrium flown ('a'..'d'; '-' without one); ``solver``:
    :class:`SolverHealth`; ``rotor_thrust_n``: the lagged rotor thrusts of the controller's motor model
    (4, N; None without a motor lag); ``descent_acceleration_mps2``: the emergency descent's (None: none
    flown); ``motors_cut_s``: when the motors were cut (None: not cut); ``manoeuvre_rotor``: the rotor
    whose loss manoeuvre is flown (None: none); ``events``: what happened in this cycle."""

    time_s: float
    mode: Mode = Mode.OTHER
    m_hat: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    mass_kg: float | None = None
    equilibrium: str = "-"
    solver: SolverHealth = SolverHealth()
    rotor_thrust_n: tuple[float, ...] | None = None
    descent_acceleration_mps2: float | None = None
    motors_cut_s: float | None = None
    manoeuvre_rotor: int | None = None
    events: tuple[Event, ...] = ()


#: the inputs of a cycle the loop says nothing about
NO_INPUTS = CycleInputs()


@runtime_checkable
class Controller(Protocol):
    """What the companion needs from a controller (paper frames, SI units)."""

    def engage(self, position_m: np.ndarray, keep_diagnosis: bool = False) -> None:
        """Start controlling; hover at ``position_m`` (inertial, z up, m). ``keep_diagnosis``: re-engaged
        after a telemetry loss, what it has learnt about the rotors stays."""

    def cycle(self, imu: ImuSample, attitude: AttitudeSample, position: PositionSample,
              inputs: CycleInputs) -> tuple[np.ndarray, CycleReport]:
        """One control cycle: the four rotor thrusts (N, PX4 motor order) and the cycle's report."""

    def after_command(self) -> None:
        """Work that can wait until the cycle's command has left for the motors (the loop calls it after
        each command it sends; what the next cycle needs is done by that cycle if it was not called)."""


class ThrustOnly:
    """A base for controllers that compute thrusts alone (no diagnosis, NMPC or modes: bench and test
    controllers): a subclass defines ``engage`` and ``update(imu, attitude, position) -> thrusts (4, N)``;
    :meth:`cycle` flies ``update`` and reports the sample's time and nothing else."""

    def update(self, imu: ImuSample, attitude: AttitudeSample, position: PositionSample) -> np.ndarray:
        raise NotImplementedError(f"{type(self).__name__} must define update()")

    def cycle(self, imu: ImuSample, attitude: AttitudeSample, position: PositionSample,
              inputs: CycleInputs) -> tuple[np.ndarray, CycleReport]:
        return self.update(imu, attitude, position), CycleReport(imu.time_s)

    def after_command(self) -> None:
        """Nothing waits."""
