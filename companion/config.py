"""Validated, immutable configuration: vehicle, controller and NMPC solver.

Each configuration is a versioned YAML file (``schema`` and ``version`` header) loaded
with ``yaml.safe_load`` into frozen dataclasses. Every problem is reported as one
:class:`ConfigError` naming the file and the dotted key, e.g.::

    ConfigError: clover42.yaml: key 'inertia_kgm2.zz': must be > 0, got -0.0069

The packaged defaults describe the paper's vehicle (Coex Clover 4.2, Table I), the
controller weights (Table II) and the C/GMRES settings (Table III). A user flies another
vehicle by passing the path of their own YAML file to :func:`load_vehicle`.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import yaml

from .cache import content_hash

__all__ = [
    "ConfigError",
    "Rotor",
    "Aerodynamics",
    "Vehicle",
    "EquilibriumObjective",
    "CostWeights",
    "RatePenalty",
    "DiagnosisSettings",
    "DisturbanceSettings",
    "ControllerSettings",
    "SolverSettings",
    "load_vehicle",
    "load_controller",
    "load_solver",
    "default_path",
    "config_hash",
    "read_versioned_yaml",
    "build",
    "override_vehicle",
    "vehicle_yaml",
]


class ConfigError(ValueError):
    """A configuration file is missing a key, has an unknown key or an invalid value."""


# --------------------------------------------------------------------------- schemas


@dataclass(frozen=True)
class Rotor:
    """One rotor: hub position in the body frame (x forward, y left), metres, and spin."""

    position_m: tuple[float, float]
    spin: str  # "ccw" or "cw", seen from above

    def _check(self, err):
        if self.spin not in ("ccw", "cw"):
            raise err("spin", f"must be 'ccw' or 'cw', got {self.spin!r}")

    @property
    def yaw_sign(self) -> float:
        """Sign of the reaction torque about body z (up): a CCW rotor twists the body CW."""
        return -1.0 if self.spin == "ccw" else 1.0


@dataclass(frozen=True)
class Inertia:
    """Principal moments of inertia about body x, y, z, kg m^2."""

    xx: float
    yy: float
    zz: float

    def _check(self, err):
        for key in ("xx", "yy", "zz"):
            _positive(err, key, getattr(self, key))
        if not (self.xx + self.yy >= self.zz and self.yy + self.zz >= self.xx and self.xx + self.zz >= self.yy):
            raise err("zz", "principal moments violate the triangle inequality of a rigid body")


@dataclass(frozen=True)
class RotationalDrag:
    """Rotational drag coefficients d1, d2, d3 of D = diag(d): torque = -D omega, N m s."""

    x: float
    y: float
    z: float

    def _check(self, err):
        for key in ("x", "y", "z"):
            if getattr(self, key) < 0:
                raise err(key, f"must be >= 0, got {getattr(self, key)}")


@dataclass(frozen=True)
class EquilibriumObjective:
    """Which dynamic equilibrium the vehicle is to fly under a fault (the objective of eq. (9) and more).

    At a tilted equilibrium (tilt alpha of the spin axis from the vertical, yaw rate psidot) the
    centre of mass circles with radius r = g tan(alpha) / psidot^2, so the position the NMPC is told
    to hold and the equilibrium it is told to track disagree by r. The objective is

        J = omega_3^2 + beta sum((m_i u_i)^2) + circle_radius_weight r^2,

    omega_3 in rad/s, r in m. ``circle_radius_weight`` ((rad/s)^2 per m^2): 0 is the paper's
    least-|omega_3| objective; larger values prefer a (nearly) level spin that holds its position
    at a slightly faster spin. Not a physical property: it lives with the vehicle because the
    equilibrium table is built per vehicle (it is part of the table's content hash).
    """

    circle_radius_weight: float = 0.0

    def _check(self, err):
        if not self.circle_radius_weight >= 0.0:
            raise err("circle_radius_weight", f"must be >= 0, got {self.circle_radius_weight}")


@dataclass(frozen=True)
class Aerodynamics:
    """The vehicle's air: the aerodynamic terms of RotorPy's multirotor (``sim.rotorpy_plant``).

    Optional (the ``aerodynamics:`` section of a vehicle file). The paper's model (eq. 10), which the
    NMPC, the diagnosis and the equilibrium analysis share, has no translational drag and never reads
    it. The rotor-loss manoeuvre does: its plan, tracker and relaxed hovers fly the vehicle's still air
    (:func:`companion.model.aerodynamic_wrench`), which the spin-up after a lost rotor excites (hub
    speeds of ~1 m/s, body rates of ~10 rad/s). The simulated plants fly it too: the ``rotorpy`` backend
    with ``plant.aerodynamics: vehicle``, and the frame drag of a scenario's wind on the ``paper``
    backend. It is not part of :func:`config_hash` (the NMPC code and the equilibrium tables do not
    depend on it); the rotor-loss plans' keys add it.

    Body frame (x forward, y left, z up). v is the airspeed, the vehicle's velocity relative to the
    air (m/s): at the centre of mass for the frame drag, at each rotor hub for the rotor terms.
    Omega is the rotor's speed (rad/s), which the rotor coefficients multiply; hence their s^2:

    - ``rotor_speed_max_radps``: the rotor speed at ``thrust_max_n``. It fixes the thrust coefficient
      k_eta = thrust_max_n / Omega_max^2, so the Omega of the hover, Omega_h = sqrt(hover thrust / k_eta),
      that the coefficients below multiply.
    - ``parasitic_drag_ns2pm2`` (c_Dx, c_Dy, c_Dz; N s^2/m^2): frame drag -|v| diag(c_D) v at the centre of mass;
    - ``rotor_drag_ns2pm`` (k_d; N s^2/m): each rotor's in-plane drag (H force) -Omega k_d (v_x, v_y);
    - ``induced_inflow_ns2pm`` (k_z; N s^2/m): each rotor's axial force -Omega k_z v_z;
    - ``translational_lift_ns2pm2`` (k_h; N s^2/m^2): each rotor's extra thrust k_h (v_x^2 + v_y^2);
    - ``flapping_nms2pm`` (k_flap; N m s^2/m): each rotor's blade-flapping moment -Omega k_flap (v x e_z).

    A coefficient left out is 0: that term is off. All >= 0.
    """

    rotor_speed_max_radps: float
    parasitic_drag_ns2pm2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotor_drag_ns2pm: float = 0.0
    induced_inflow_ns2pm: float = 0.0
    translational_lift_ns2pm2: float = 0.0
    flapping_nms2pm: float = 0.0

    def scaled(self, factor: float) -> Aerodynamics:
        """Every coefficient times ``factor`` (the same rotor speed): thicker or thinner air of the same kind."""
        return Aerodynamics(
            self.rotor_speed_max_radps, tuple(factor * c for c in self.parasitic_drag_ns2pm2), factor * self.rotor_drag_ns2pm,
            factor * self.induced_inflow_ns2pm, factor * self.translational_lift_ns2pm2, factor * self.flapping_nms2pm)

    def _check(self, err):
        _positive(err, "rotor_speed_max_radps", self.rotor_speed_max_radps)
        for i, c in enumerate(self.parasitic_drag_ns2pm2):
            if c < 0:
                raise err(f"parasitic_drag_ns2pm2[{i}]", f"must be >= 0, got {c}")
        for key in ("rotor_drag_ns2pm", "induced_inflow_ns2pm", "translational_lift_ns2pm2", "flapping_nms2pm"):
            if getattr(self, key) < 0:
                raise err(key, f"must be >= 0, got {getattr(self, key)}")


@dataclass(frozen=True)
class Vehicle:
    """Physical parameters of a quadcopter (SI units, paper frames).

    ``aerodynamics`` (:class:`Aerodynamics`, optional): the vehicle's air, for the simulated plants and
    the rotor-loss manoeuvre (not eq. 10); None: not given.
    """

    name: str
    source: str
    mass_kg: float
    gravity_mps2: float
    inertia_kgm2: Inertia
    rotational_drag_nms: RotationalDrag
    torque_coefficient_m: float
    thrust_min_n: float
    thrust_max_n: float
    thrust_model_factor: float
    gyro_limit_radps: float
    rotors: tuple[Rotor, ...]
    motor_time_constant_s: float = 0.0  # first-order lag of rotor speed behind its command (thrust k Omega^2); 0: none
    equilibrium: EquilibriumObjective = EquilibriumObjective()  # the equilibrium chosen under a fault
    aerodynamics: Aerodynamics | None = None  # the vehicle's air (the plants', and the rotor-loss manoeuvre's); None: not given

    def _check(self, err):
        if not 0.0 <= self.motor_time_constant_s <= 0.5:
            raise err("motor_time_constant_s", f"must be in [0, 0.5] s, got {self.motor_time_constant_s}")
        _positive(err, "mass_kg", self.mass_kg)
        _positive(err, "gravity_mps2", self.gravity_mps2)
        _positive(err, "torque_coefficient_m", self.torque_coefficient_m)
        _positive(err, "gyro_limit_radps", self.gyro_limit_radps)
        if self.thrust_min_n < 0:
            raise err("thrust_min_n", f"must be >= 0 (rotors cannot reverse), got {self.thrust_min_n}")
        if self.thrust_min_n >= self.thrust_max_n:
            raise err("thrust_max_n", f"must exceed thrust_min_n ({self.thrust_min_n}), got {self.thrust_max_n}")
        if not 0.0 <= self.thrust_model_factor <= 1.0:
            raise err("thrust_model_factor", f"must be in [0, 1] (PX4 THR_MDL_FAC), got {self.thrust_model_factor}")
        if len(self.rotors) != 4:
            raise err("rotors", f"must list exactly 4 rotors (PX4 quad-X motors 1..4), got {len(self.rotors)}")
        if 4 * self.thrust_max_n <= self.mass_kg * self.gravity_mps2:
            raise err("thrust_max_n", "four rotors at full thrust cannot lift the vehicle")
        if abs(float(_det4(self.allocation_matrix()))) < 1e-12:
            raise err("rotors", "rotor layout gives a singular thrust/torque allocation")

    @property
    def inertia_diag(self) -> tuple[float, float, float]:
        """(Jxx, Jyy, Jzz), kg m^2."""
        return (self.inertia_kgm2.xx, self.inertia_kgm2.yy, self.inertia_kgm2.zz)

    @property
    def drag_diag(self) -> tuple[float, float, float]:
        """(d1, d2, d3), N m s."""
        return (self.rotational_drag_nms.x, self.rotational_drag_nms.y, self.rotational_drag_nms.z)

    @property
    def hover_thrust_n(self) -> float:
        """Per-rotor thrust of a healthy level hover, m g / 4, N."""
        return self.mass_kg * self.gravity_mps2 / 4.0

    def torque_map(self) -> tuple[tuple[float, ...], ...]:
        """The paper's T of eq. (3): rows roll, pitch, yaw torque (N m) per newton of rotor thrust."""
        # computed once (the model evaluates it every control cycle); the instance is frozen, so the
        # cache is written past __setattr__, as functools.cached_property does
        cached = self.__dict__.get("_torque_map")
        if cached is None:
            cached = self.__dict__["_torque_map"] = (
                tuple(r.position_m[1] for r in self.rotors),
                tuple(-r.position_m[0] for r in self.rotors),
                tuple(r.yaw_sign * self.torque_coefficient_m for r in self.rotors),
            )
        return cached

    def allocation_matrix(self) -> tuple[tuple[float, ...], ...]:
        """Rows (total thrust, roll, pitch, yaw torque) per rotor thrust: [1 ... 1; T]."""
        return ((1.0, 1.0, 1.0, 1.0),) + self.torque_map()


@dataclass(frozen=True)
class CostWeights:
    """Weights of the NMPC cost, eqs. (12)-(13), Table II."""

    position: tuple[float, float, float]  # s1, s2, s3, 1/m^2
    velocity: tuple[float, float, float]  # s4, s5, s6, s^2/m^2
    angular_rate: tuple[float, float, float]  # s7, s8, s9, s^2/rad^2
    tilt: float  # s10, on (q1^2 + q2^2) - (q1^2 + q2^2)_de
    thrust: tuple[float, float, float, float]  # r1..r4, 1/N^2
    dummy: tuple[float, float, float, float]  # r'1..r'4, 1/N

    def _check(self, err):
        for key in ("position", "velocity", "angular_rate", "thrust"):
            for i, v in enumerate(getattr(self, key)):
                if v < 0:
                    raise err(f"{key}[{i}]", f"must be >= 0, got {v}")
        if self.tilt < 0:
            raise err("tilt", f"must be >= 0, got {self.tilt}")
        for i, v in enumerate(self.dummy):
            _positive(err, f"dummy[{i}]", v)


@dataclass(frozen=True)
class RatePenalty:
    """Angular-rate penalty of eq. (11): gain gamma and slope k_p (1/(rad/s))."""

    enabled: bool
    gain: float
    slope_s_per_rad: float

    def _check(self, err):
        _positive(err, "gain", self.gain)
        _positive(err, "slope_s_per_rad", self.slope_s_per_rad)


@dataclass(frozen=True)
class DiagnosisSettings:
    """Thrust estimation and fault-event settings (Sec. III-B)."""

    filter_cutoff_hz: float  # low-pass on specific force and angular acceleration (Fig. 2 LPF)
    effectiveness_cutoff_hz: float  # low-pass on m_hat
    fault_threshold: float  # |m_hat - 1| above which a rotor is suspected
    fault_confirm_s: float  # time the departure must persist before a fault event
    # collective scale (mass, thrust constant, battery sag): see companion.diagnosis
    collective_spread: float = 0.1  # all four m_hat within this of each other: a common mode, not a fault
    calibration_s: float = 2.0  # after engagement the mass estimate converges with the fast time constant
    calibration_time_constant_s: float = 0.5
    tracking_time_constant_s: float = 10.0  # afterwards it follows slow changes (battery sag)
    mass_range: tuple[float, float] = (0.7, 1.5)  # bounds of the mass estimate, times the vehicle's
    # a rotor's m_hat learns at the full rate at or above this fraction of the hover thrust, slower
    # as (u / (fraction x hover))^2 below it: the thrust ratio's noise grows as 1 / u
    informative_thrust_fraction: float = 0.5

    def _check(self, err):
        _positive(err, "filter_cutoff_hz", self.filter_cutoff_hz)
        _positive(err, "effectiveness_cutoff_hz", self.effectiveness_cutoff_hz)
        _positive(err, "fault_threshold", self.fault_threshold)
        if self.fault_confirm_s < 0:
            raise err("fault_confirm_s", f"must be >= 0, got {self.fault_confirm_s}")
        _positive(err, "collective_spread", self.collective_spread)
        if self.calibration_s < 0:
            raise err("calibration_s", f"must be >= 0, got {self.calibration_s}")
        _positive(err, "calibration_time_constant_s", self.calibration_time_constant_s)
        _positive(err, "tracking_time_constant_s", self.tracking_time_constant_s)
        _positive(err, "informative_thrust_fraction", self.informative_thrust_fraction)
        lo, hi = self.mass_range
        if not 0.0 < lo <= 1.0 <= hi:
            raise err("mass_range", f"must be [lo, hi] with 0 < lo <= 1 <= hi, got {list(self.mass_range)}")


@dataclass(frozen=True)
class DisturbanceSettings:
    """The disturbance observer (:mod:`companion.disturbance`): the external force and torque beyond eq. (10).

    Each channel is a second-order Luenberger observer on the measured velocity (force) or body
    rate (torque), both poles at -bandwidth: a constant disturbance is estimated as
    d (1 - (1 + w t) e^(-w t)), 95 % after 4.74 / w.
    """

    enabled: bool = True
    force_bandwidth_radps: float = 20.0  # w of the force channel (velocity, inertial)
    torque_bandwidth_radps: float = 5.0  # w of the torque channel (body rate)
    # clamps, per axis: a force up to this fraction of the weight (mass x g), a torque up to this
    # fraction of what the rotors can produce about that axis (|T row| x (u_max - u_min))
    force_limit_weight_fraction: float = 0.3
    torque_limit_authority_fraction: float = 0.1
    # the diagnosis is transient (so the estimate is held) while any m_hat is this far from its
    # low-pass of time constant transient_time_constant_s, in thrust (times u over the hover thrust), and for hold_s after
    transient_effectiveness_step: float = 0.1
    transient_time_constant_s: float = 0.2
    hold_s: float = 0.5
    # the diagnosis fits the rotors to the torque beyond this estimate, and the estimate is learnt with
    # the rotors no fault is reported on at full effectiveness: a steady torque is a disturbance, not a fault
    separate_torque_from_faults: bool = True

    def _check(self, err):
        for key in ("force_bandwidth_radps", "torque_bandwidth_radps", "force_limit_weight_fraction",
                    "torque_limit_authority_fraction", "transient_effectiveness_step", "transient_time_constant_s"):
            _positive(err, key, getattr(self, key))
        if self.force_limit_weight_fraction > 1.0:
            raise err("force_limit_weight_fraction", f"must be <= 1 (a force beyond the weight is no disturbance to hover in), got {self.force_limit_weight_fraction}")
        if self.torque_limit_authority_fraction > 1.0:
            raise err("torque_limit_authority_fraction", f"must be <= 1, got {self.torque_limit_authority_fraction}")
        if self.hold_s < 0:
            raise err("hold_s", f"must be >= 0, got {self.hold_s}")


@dataclass(frozen=True)
class ControllerSettings:
    """The fault-tolerant controller: sampling period, cost weights, penalty, diagnosis, disturbance observer."""

    sampling_period_s: float
    weights: CostWeights
    rate_penalty: RatePenalty
    diagnosis: DiagnosisSettings
    disturbance: DisturbanceSettings = dataclasses.field(default_factory=DisturbanceSettings)

    def _check(self, err):
        _positive(err, "sampling_period_s", self.sampling_period_s)


@dataclass(frozen=True)
class SolverSettings:
    """C/GMRES settings (Table III) and the numerical safeguards of this implementation."""

    horizon_final_s: float  # T_f
    horizon_growth_per_s: float  # alpha: T(t) = T_f (1 - exp(-alpha t))
    gmres_max_iterations: int  # k_max
    grid_points: int  # N
    stabilization_per_s: float  # zeta
    finite_difference_step: float  # h of the forward-difference GMRES products
    steps_per_period: int  # continuation steps per control period
    initial_newton_iterations: int  # Newton iterations on the initial horizon at reset
    initial_newton_tolerance: float  # stop Newton when ||F|| is below this
    shooting: str  # "multiple" (condensed) or "single"
    horizon_initial_s: float = 0.0  # T at reset: T(t) = T0 + (T_f - T0)(1 - exp(-alpha (t - t0)))
    gmres_tolerance: float = 0.0  # relative residual that stops GMRES before k_max (0: never)
    gmres_absolute_tolerance: float = 0.0  # absolute residual (units of dF/dt) that stops GMRES too
    max_update_gap_s: float = 0.1  # an update later than this after the previous one re-initialises
    reference_bandwidth_radps: float = 0.0  # position reference filter from the state at reset (0: off)
    parameter_time_constant_s: float = 0.0  # low-pass on m_hat and equilibrium references (0: off)
    parameter_motor_lag_fraction: float = 0.0  # ... and at least this fraction of the model's motor time constant
    dummy_inputs: str = "continued"  # "continued": (u, u', mu) all in GMRES; "eliminated": (u', mu) closed form
    residual_bound: float = 100.0  # an update with ||F|| above this (or not finite) is rejected
    corrector_iterations: int = 10  # Newton-GMRES iterations that replace a rejected update (0: re-initialise)
    cycle_budget_fraction: float = 0.6  # of the sampling period: the wall-clock time one update may take (0: unbounded)
    hold_first_stage_above_periods: float = 1.5  # a mean update interval above this many periods is the first stage (0: never)
    preconditioner: str = "diagonal"  # of GMRES: "diagonal" (the stage's own curvature) or "riccati" (Gauss-Newton, eliminated dummies)
    correction_residual: float = 0.0  # a continuation update with ||F|| above this gets correction_iterations Newton iterations (0: never)
    correction_iterations: int = 3
    descent_refinement_steps: int = 1  # in an emergency descent, an update whose continuation ends above correction_residual is flown again from the previous solution in this x the steps (1: not)
    horizon_regrowth_per_s: float = 0.0  # alpha after a re-initialisation in flight (0: horizon_growth_per_s)
    horizon_restart_factor: float = 1.0  # a restart in flight unsolved on horizon_initial_s tries this x it (1: not)

    @property
    def regrowth_per_s(self) -> float:
        """The horizon's growth rate (1/s) after a re-initialisation in flight."""
        return self.horizon_regrowth_per_s or self.horizon_growth_per_s

    def parameter_time_constant_for(self, motor_time_constant_s: float) -> float:
        """The low-pass time constant (s) of m_hat and the equilibrium references for a model whose
        motors lag by ``motor_time_constant_s``."""
        return max(self.parameter_time_constant_s, self.parameter_motor_lag_fraction * motor_time_constant_s)

    def _check(self, err):
        _positive(err, "horizon_final_s", self.horizon_final_s)
        if not 0.0 <= self.horizon_initial_s < self.horizon_final_s:
            raise err("horizon_initial_s", f"must be in [0, horizon_final_s), got {self.horizon_initial_s}")
        if self.gmres_absolute_tolerance < 0:
            raise err("gmres_absolute_tolerance", f"must be >= 0, got {self.gmres_absolute_tolerance}")
        if not 0.0 <= self.gmres_tolerance < 1.0:
            raise err("gmres_tolerance", f"must be in [0, 1), got {self.gmres_tolerance}")
        _positive(err, "max_update_gap_s", self.max_update_gap_s)
        for key in ("reference_bandwidth_radps", "parameter_time_constant_s", "parameter_motor_lag_fraction"):
            if getattr(self, key) < 0:
                raise err(key, f"must be >= 0, got {getattr(self, key)}")
        _positive(err, "horizon_growth_per_s", self.horizon_growth_per_s)
        if not (1.0 <= self.horizon_restart_factor and self.horizon_restart_factor * self.horizon_initial_s < self.horizon_final_s):
            raise err("horizon_restart_factor", f"must be >= 1 (1: no second try) with factor x horizon_initial_s < horizon_final_s, "
                      f"got {self.horizon_restart_factor}")
        if self.horizon_regrowth_per_s < 0:
            raise err("horizon_regrowth_per_s", f"must be >= 0 (0: horizon_growth_per_s), got {self.horizon_regrowth_per_s}")
        _positive(err, "stabilization_per_s", self.stabilization_per_s)
        _positive(err, "finite_difference_step", self.finite_difference_step)
        _positive(err, "initial_newton_tolerance", self.initial_newton_tolerance)
        for key in ("gmres_max_iterations", "grid_points", "steps_per_period"):
            if getattr(self, key) < 1:
                raise err(key, f"must be >= 1, got {getattr(self, key)}")
        if self.initial_newton_iterations < 0:
            raise err("initial_newton_iterations", "must be >= 0")
        _positive(err, "residual_bound", self.residual_bound)
        if self.corrector_iterations < 0:
            raise err("corrector_iterations", f"must be >= 0, got {self.corrector_iterations}")
        if not 0.0 <= self.correction_residual < self.residual_bound:
            raise err("correction_residual", f"must be in [0, residual_bound) (0: never), got {self.correction_residual}")
        if self.correction_iterations < 1:
            raise err("correction_iterations", f"must be >= 1, got {self.correction_iterations}")
        if self.descent_refinement_steps < 1:
            raise err("descent_refinement_steps", f"must be >= 1 (1: not), got {self.descent_refinement_steps}")
        if self.hold_first_stage_above_periods != 0.0 and not self.hold_first_stage_above_periods >= 1.0:
            raise err("hold_first_stage_above_periods", f"must be 0 (never) or >= 1, got {self.hold_first_stage_above_periods}")
        if not 0.0 <= self.cycle_budget_fraction <= 1.0:
            raise err("cycle_budget_fraction", f"must be in [0, 1] (0: unbounded), got {self.cycle_budget_fraction}")
        if self.dummy_inputs not in ("continued", "eliminated"):
            raise err("dummy_inputs", f"must be 'continued' or 'eliminated', got {self.dummy_inputs!r}")
        if self.shooting not in ("multiple", "single"):
            raise err("shooting", f"must be 'multiple' or 'single', got {self.shooting!r}")
        if self.preconditioner not in ("diagonal", "riccati"):
            raise err("preconditioner", f"must be 'diagonal' or 'riccati', got {self.preconditioner!r}")
        if self.preconditioner == "riccati" and self.dummy_inputs != "eliminated":
            raise err("preconditioner", "'riccati' needs dummy_inputs: eliminated (it preconditions the thrusts alone)")


# --------------------------------------------------------------------------- loading

_SCHEMAS = {"vehicle": (Vehicle, 1), "controller": (ControllerSettings, 1), "nmpc_solver": (SolverSettings, 1)}
_DEFAULT_FILES = {"vehicle": "clover42.yaml", "controller": "controller.yaml", "nmpc_solver": "solver.yaml"}


def default_path(schema: str) -> Path:
    """Path of the packaged default file for ``schema`` ('vehicle', 'controller', 'nmpc_solver')."""
    return Path(str(resources.files("companion") / "defaults" / _DEFAULT_FILES[schema]))


def load_vehicle(path: str | Path | None = None) -> Vehicle:
    """Load and validate a vehicle file; the packaged Clover 4.2 when ``path`` is None."""
    return _load(path, "vehicle")


def load_controller(path: str | Path | None = None) -> ControllerSettings:
    """Load and validate a controller file; the paper's Table II weights when ``path`` is None."""
    return _load(path, "controller")


def load_solver(path: str | Path | None = None) -> SolverSettings:
    """Load and validate an NMPC solver file; the paper's Table III when ``path`` is None."""
    return _load(path, "nmpc_solver")


def config_hash(*configs) -> str:
    """Stable SHA-256 (hex) of one or more loaded configurations, for cache keys.

    A vehicle's ``aerodynamics`` are left out: only the simulated plants read them, and the
    controller's artefacts (NMPC code, equilibrium tables, rotor-loss plans) keyed by this hash do
    not depend on them. A key of a simulated flight must add them itself.
    """
    return content_hash([[type(c).__name__, _hashed(c)] for c in configs])


def _hashed(config) -> dict:
    data = dataclasses.asdict(config)
    if isinstance(config, Vehicle):
        del data["aerodynamics"]
    return data


def override_vehicle(vehicle: Vehicle, overrides: dict, where: str) -> Vehicle:
    """``vehicle`` with some top-level keys replaced, validated again. A nested key (for
    example ``inertia_kgm2``) is given whole. Errors name ``where`` and the key."""
    if not overrides:
        return vehicle
    if not isinstance(overrides, dict):
        raise ConfigError(f"{where}: must be a mapping of vehicle keys, got {overrides!r}")
    data = dataclasses.asdict(vehicle)
    for key, value in overrides.items():
        if key not in data:
            raise ConfigError(f"{where}: key {key!r}: not a vehicle key (expected one of {', '.join(sorted(data))})")
        data[key] = value
    return build(Vehicle, data, where)


def vehicle_yaml(vehicle: Vehicle) -> str:
    """The vehicle as a loadable YAML file (e.g. to hand a scenario's vehicle to the companion), one key a line."""
    data = {"schema": "vehicle", "version": _SCHEMAS["vehicle"][1], **dataclasses.asdict(vehicle)}

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return yaml.safe_dump(plain(data), sort_keys=False, width=math.inf)


def _load(path, schema):
    path = Path(path) if path is not None else default_path(schema)
    cls, version = _SCHEMAS[schema]
    return build(cls, read_versioned_yaml(path, schema, version), path.name)


def read_versioned_yaml(path: Path, schema: str, version: int) -> dict:
    """The mapping of a versioned YAML file, without its ``schema`` and ``version`` header.

    Raises ConfigError naming the file (and the header key) when it cannot be read, is not
    YAML, is not a mapping or carries another schema or version. Public so that other
    packages (e.g. ``sim`` scenarios) read their files the same way; validate the mapping
    with :func:`build`.
    """
    path = Path(path)
    name = path.name
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{name}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: top level must be a mapping, got {type(data).__name__}")
    got_schema = data.pop("schema", None)
    got_version = data.pop("version", None)
    if got_schema != schema:
        raise ConfigError(f"{name}: key 'schema': expected {schema!r}, got {got_schema!r}")
    if got_version != version:
        raise ConfigError(f"{name}: key 'version': expected {version}, got {got_version!r}")
    return data


def build(cls, data, file: str, prefix: str = ""):
    """Build the frozen dataclass ``cls`` from a mapping, validating types and values.

    Raises ConfigError naming ``file`` and the dotted key path of the first problem.
    Public so that other packages (e.g. ``sim`` scenarios) validate their YAML the same way.
    A field whose type has a classmethod ``_from_config(value, err, file, key)`` is built by it
    (``err(msg)`` is the ConfigError naming the key), for a value that may be a word or a mapping.
    """

    def err_for(p):
        return lambda key, msg: ConfigError(f"{file}: key '{_join(p, key)}': {msg}")

    if not isinstance(data, dict):
        raise ConfigError(f"{file}: key '{prefix or '<top>'}': must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{file}: key '{_join(prefix, unknown[0])}': unknown key (expected one of: {', '.join(names)})")
    values = {}
    for f in dataclasses.fields(cls):
        key = _join(prefix, f.name)
        if f.name not in data:
            if f.default is not dataclasses.MISSING:
                values[f.name] = f.default
                continue
            if f.default_factory is not dataclasses.MISSING:
                values[f.name] = f.default_factory()
                continue
            raise ConfigError(f"{file}: key '{key}': missing")
        values[f.name] = _coerce(hints[f.name], data[f.name], file, key)
    obj = cls(**values)
    check = getattr(obj, "_check", None)
    if check is not None:
        check(err_for(prefix))
    return obj


def _coerce(tp, value, file, key):
    origin = typing.get_origin(tp)
    from_config = getattr(tp, "_from_config", None)
    if from_config is not None:  # a type that reads its own YAML form (e.g. a word or a mapping)
        return from_config(value, lambda msg: ConfigError(f"{file}: key '{key}': {msg}"), file, key)
    if dataclasses.is_dataclass(tp):
        return build(tp, value, file, key)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _coerce(inner, value, file, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{file}: key '{key}': must be a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, file, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{file}: key '{key}': must have {len(args)} elements, got {len(value)}")
        return tuple(_coerce(a, v, file, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{file}: key '{key}': must be a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{file}: key '{key}': must be finite, got {value}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{file}: key '{key}': must be an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{file}: key '{key}': must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{file}: key '{key}': must be a string, got {type(value).__name__} {value!r}")
        return value
    if tp is dict:  # a mapping validated by its user (e.g. vehicle overrides)
        if not isinstance(value, dict):
            raise ConfigError(f"{file}: key '{key}': must be a mapping, got {type(value).__name__} {value!r}")
        return dict(value)
    raise TypeError(f"unsupported config field type {tp!r} at {key}")


def _join(prefix, key):
    return f"{prefix}.{key}" if prefix else key


def _positive(err, key, value):
    if not value > 0:
        raise err(key, f"must be > 0, got {value}")


def _det4(m):
    import numpy as np

    return np.linalg.det(np.array(m, dtype=float))
