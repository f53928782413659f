"""Compiled C/GMRES NMPC of the fault-aware quadcopter model (Sec. III-A, III-D).

Usage::

    ctrl = NmpcController.build()                 # generate + compile once (cached)
    params = NmpcParameters.hover(ctrl.vehicle, ctrl.controller)
    ctrl.reset(0.0, x0, params=params)
    u = ctrl.update(t, x, params)                 # every control period; u in [u_min, u_max]
    ctrl.last.residual                            # ||F|| after the update

Modules: :mod:`.problem` (the optimal control problem, casadi SX), :mod:`.codegen`
(C generation and cached compilation), :mod:`.solver` (the loaded C solver, ctypes),
:mod:`.reference` (smooth entry of references), ``cgmres.c`` (the method, hand-written C).

The method (Ohtsuka 2004, condensed multiple shooting as in AutoGenU's
MultipleShootingCGMRES): continuation dF/dt = -zeta F of the forward-Euler KKT system,
forward-difference matrix-free GMRES (at most k_max iterations), T(t) growing towards T_f.
Predicted states and costates are continuation variables too, so a measured state that
departs from the prediction decays at rate zeta instead of being pushed through the whole
horizon at once. One ``update`` is one C call.

Choices beyond the paper, each measured (``python benchmarks/nmpc.py --offsets`` and
``--scenario``; the figures are in the README):

* Continuation steps: an update advances the solution from the previous update time to
  ``t`` in ``steps_per_period`` steps. The state is interpolated linearly between the
  previous and the current measurement (its rate is the measured one) and the parameters
  are ramped linearly from the previous update's, so a jump of m_hat or of a reference
  enters dF/dt over one period instead of as a step. With the forms below one step per
  5 ms period (the default, as the reference solver runs) flies every case measured; 5 x
  1 ms steps give smaller transients of ||F|| for 2.7x the time.
* Dummy inputs: on the branch the -r' u' term selects (u' > 0), C = 0 and dH/du' = 0 give
  u' = sqrt((du/2)^2 - (u - u_bar)^2) and mu = r' / (2 u') in closed form. With
  ``dummy_inputs: eliminated`` (default) each stage's (u', mu) follow u exactly and GMRES
  runs over the 4 N thrusts, right-preconditioned by the diagonal 2 r + r' (du/2)^2 / u'^3
  (the curvature the eliminated term adds, unbounded as a thrust nears a bound); explicit
  continuation steps close at most 90 % of the distance to a thrust bound (fraction to the
  boundary). This is the same optimal control problem and KKT point; it stops the
  continuation from crossing u' = 0 onto the maximising branch (mu < 0), which is how the
  12-per-stage form (``continued``, kept for comparison, with a reflection safeguard) loses
  the solution when thrusts saturate.
* Start: the thrust reference held over the horizon, then Newton-GMRES on the whole
  horizon at T(t0) = ``horizon_initial_s`` (0.03 s). At T -> 0+ the solution moves on a
  horizon scale of r m^2 / s_6 ~ 0.15 ms (terminal weights 1e4 against input weights 2.3),
  i.e. far faster than the horizon grows, so starting at T = 0 exactly costs a transient of
  ||F|| ~ 10. Very short horizons are myopic with the Table II weights: the zero-horizon
  solution (Ohtsuka's start, still used when T(t0) = 0) is on the thrust bounds for a body
  rate of 5 mrad/s (one gyro-noise sample; |u - u_ref| ~ 2e3 N per rad/s), and
  Newton-GMRES does not leave a saturated start, so neither it nor a homotopy through
  shorter horizons is used (see ``ftc_nmpc_reset``).
  T(t) = T0 + (T_f - T0)(1 - exp(-alpha (t - t0))), alpha = ``horizon_growth_per_s`` (Table III)
  at an engagement and ``horizon_regrowth_per_s`` after a restart in flight (a rejected update
  re-initialised, a gap, the end of a manoeuvre or a descent): a severe fault's onset must not be
  flown on the short horizon for the second or so alpha takes. A restart in flight whose Newton ends
  above ``residual_bound`` on T0 begins once more on ``horizon_restart_factor`` x T0: the body rates
  of such an onset make the optimum on 0.03 s bang-bang.
* Preconditioner: GMRES is right-preconditioned by the Gauss-Newton Hessian of the discretised
  cost, factorised by a Riccati recursion over the stages (``preconditioner: riccati``, the
  default; ``cgmres.c``): 1-2 iterations where the diagonal of each stage's own curvature
  (``preconditioner: diagonal``) needs 5-19 at the same tolerance, about half the solve time
  (``benchmarks/nmpc_equal_work.py``). Newton solves (reset, corrector, correction) use the
  diagonal. Each difference probe moves U by ``finite_difference_step`` whatever the direction's
  length.
* Reference entry: the position reference starts at the measured position and velocity
  and follows the commanded one through a critically damped filter of
  ``reference_bandwidth_radps`` (1.5 rad/s), its future given per stage over the horizon.
  The 8e4 position weights otherwise turn a start 20 cm away into saturated commands.

Safeguard: an update whose result is not finite or whose ||F|| at (t, x) exceeds
``residual_bound`` (100; accepted updates measured up to 36) is discarded in C; Newton-GMRES
(``corrector_iterations``) from the previous solution replaces it, and if that misses the
bound too the solver is re-initialised at (t, x). ``last.recovery`` says which. Before that, an
update of the emergency descent (:meth:`NmpcController.refine`) whose ||F|| exceeds
``correction_residual`` (25) is flown again from the previous solution in
``descent_refinement_steps`` (4) times the steps (``last.recovery`` "refined"): one linearised step
per period loses the solution there (no equilibrium, thrusts on their bounds), and shorter steps
keep it. An update still above it gets ``correction_iterations`` (3)
Newton-GMRES iterations from its own result: the continuation drifts from the solution when the
parameters move faster than one linearised step follows (a severe fault's onset), and is
brought back while it is still close (``last.recovery`` "corrected").

Bounded cycle: one reset or update takes at most ``cycle_budget_fraction`` of the sampling
period (0.6) of wall-clock time, checked in C before every continuation step and Newton
iteration (each estimated from the slowest recent one). A corrector or re-initialisation cut
short keeps its work as the next update's warm start, so a hard recovery is spread over
several cycles instead of overrunning one; ``last.budget_spent`` says so.

Failure handling: a non-finite solution (or state), one above ``residual_bound`` even after
re-initialisation, or one the budget left unfinished never reaches the motors. The update then
returns the thrusts the last accepted solution planned for this time (its stage at t; the
thrust reference if there was none), sets ``last.unsolved``, and logs once per episode. Every
fourth such update in a row re-initialises at the measured state instead of continuing from
the stale warm start.
``unsolved_count`` and ``budget_count`` count those updates.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import struct
from dataclasses import dataclass
from itertools import chain
from typing import NamedTuple

import numpy as np

from companion.config import ControllerSettings, SolverSettings, Vehicle, load_controller, load_solver, load_vehicle
from firmware_bridge.samples import all_finite

from .codegen import Build, BuildError, CompilerNotFoundError, build_solver_library
from .reference import ReferenceShaper
from .solver import INFO_FIELDS, RECOVERY_TEXT, STATUS_GAP, STATUS_TEXT, CgmresSolver, solver_settings

__all__ = [
    "NmpcController",
    "NmpcParameters",
    "UpdateInfo",
    "CompilerNotFoundError",
    "BuildError",
]

log = logging.getLogger(__name__)

_HORIZON = INFO_FIELDS.index("horizon_s")  # the update's horizon T(t) in the C solver's figures
_RESTART_AFTER_UNSOLVED = 4  # consecutive updates without an accepted solution before a fresh start


def _vec(name, value, size):
    # plain Python on 3-4 numbers: several times cheaper than numpy, and this runs every cycle
    try:
        vals = tuple(map(float, value))
    except (TypeError, ValueError):
        raise ValueError(f"NmpcParameters.{name}: expected {size} numbers, got {value!r}") from None
    if len(vals) != size:
        raise ValueError(f"NmpcParameters.{name}: expected {size} numbers, got {len(vals)}")
    return vals


#: NmpcParameters' vector fields: name, size, whether it must be >= 0
_VECTORS = (
    ("effectiveness", 4, True),
    ("position_ref_m", 3, False),
    ("velocity_ref_mps", 3, False),
    ("rate_ref_radps", 3, False),
    ("thrust_ref_n", 4, True),
    ("force_ext_n", 3, False),
    ("torque_ext_nm", 3, False),
)


_SIZES = tuple(size for _, size, _ in _VECTORS)


def _refuse(fields: dict) -> None:
    """Raise the ValueError naming the first of NmpcParameters' ``fields`` (converted) that is out of range."""
    for name, _, nonneg in _VECTORS:
        vals = fields[name]
        if not all(map(math.isfinite, vals)) or (nonneg and min(vals) < 0.0):
            raise ValueError(f"NmpcParameters.{name}: must be finite{' and >= 0' if nonneg else ''}, got {list(vals)}")
    for name in ("tilt_ref", "rate_penalty_gain", "mass_kg"):
        if not math.isfinite(fields[name]) or fields[name] < 0:
            raise ValueError(f"NmpcParameters.{name}: must be finite and >= 0, got {fields[name]}")
    if not fields["mass_kg"] > 0.0:
        raise ValueError(f"NmpcParameters.mass_kg: must be > 0, got {fields['mass_kg']}")
    raise ValueError(f"NmpcParameters.tilt_ref: q1^2 + q2^2 is at most 1, got {fields['tilt_ref']}")


@dataclass(frozen=True, init=False)
class NmpcParameters:
    """Runtime parameters of the NMPC: fault estimate and references (no recompilation).

    Attributes:
        effectiveness: estimated rotor effectiveness m_hat (4), 1 = healthy.
        position_ref_m: position reference, inertial z-up (3).
        velocity_ref_mps: velocity reference, inertial z-up (3).
        rate_ref_radps: body-rate reference omega_de (3).
        thrust_ref_n: thrust reference u_de (4), PX4 motor order.
        tilt_ref: (q1^2 + q2^2)_de = (1 - cos phi cos theta) / 2.
        rate_penalty_gain: gamma of eq. (11); 0 disables the penalty at runtime.
        mass_kg: vehicle mass of the prediction model (the diagnosis' in-flight estimate).
        force_ext_n: external force of the prediction model (3, N, inertial z up; the
            disturbance observer's estimate, constant over the horizon), default none.
        torque_ext_nm: external torque of the prediction model (3, N m, body), default none.
        values: every number above as one tuple of floats, in the order of
            :data:`problem.PARAMETER_LAYOUT` (what the solver reads; :attr:`vector` as an array).
    """

    effectiveness: tuple[float, float, float, float]
    position_ref_m: tuple[float, float, float]
    velocity_ref_mps: tuple[float, float, float]
    rate_ref_radps: tuple[float, float, float]
    thrust_ref_n: tuple[float, float, float, float]
    tilt_ref: float
    rate_penalty_gain: float
    mass_kg: float
    force_ext_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_ext_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __init__(self, effectiveness, position_ref_m, velocity_ref_mps, rate_ref_radps, thrust_ref_n, tilt_ref,
                 rate_penalty_gain, mass_kg, force_ext_n=(0.0, 0.0, 0.0), torque_ext_nm=(0.0, 0.0, 0.0)):
        # one is built every control cycle: every number converted in one pass in the order of
        # problem.PARAMETER_LAYOUT and checked in one more, the fields sliced from it and written to the instance
        # dict directly (what object.__setattr__ does for a frozen dataclass, at a fraction of the cost of its
        # generated __init__); which field failed, and how, is looked up only then
        vectors = (effectiveness, position_ref_m, velocity_ref_mps, rate_ref_radps, thrust_ref_n, force_ext_n, torque_ext_nm)
        try:
            sized = tuple(map(len, vectors)) == _SIZES
            values = tuple(map(float, chain(effectiveness, position_ref_m, velocity_ref_mps, rate_ref_radps, thrust_ref_n,
                                            (tilt_ref, rate_penalty_gain, mass_kg), force_ext_n, torque_ext_nm))) if sized else ()
        except (TypeError, ValueError):
            sized = False
        if not sized:
            e, p, v, w, u, f, tq = [_vec(name, value, size) for (name, size, _), value in zip(_VECTORS, vectors)]
            values = e + p + v + w + u + (float(tilt_ref), float(rate_penalty_gain), float(mass_kg)) + f + tq
        e, p, v, w, u, (tilt, gain, mass), f, tq = (values[0:4], values[4:7], values[7:10], values[10:13], values[13:17],
                                                     values[17:20], values[20:23], values[23:26])
        if (not all_finite(values) or min(e) < 0.0 or min(u) < 0.0 or tilt < 0.0 or gain < 0.0
                or not mass > 0.0 or tilt > 1.0):
            _refuse(dict(effectiveness=e, position_ref_m=p, velocity_ref_mps=v, rate_ref_radps=w, thrust_ref_n=u,
                         force_ext_n=f, torque_ext_nm=tq, tilt_ref=tilt, rate_penalty_gain=gain, mass_kg=mass))
        self.__dict__.update(effectiveness=e, position_ref_m=p, velocity_ref_mps=v, rate_ref_radps=w, thrust_ref_n=u,
                             tilt_ref=tilt, rate_penalty_gain=gain, mass_kg=mass, force_ext_n=f, torque_ext_nm=tq,
                             values=values)

    @classmethod
    def hover(cls, vehicle: Vehicle, controller: ControllerSettings, position_m=(0.0, 0.0, 0.0)) -> NmpcParameters:
        """Healthy rotors, level hover at ``position_m``: the paper's "W/O DES" references."""
        return cls(
            effectiveness=(1.0, 1.0, 1.0, 1.0),
            position_ref_m=tuple(position_m),
            velocity_ref_mps=(0.0, 0.0, 0.0),
            rate_ref_radps=(0.0, 0.0, 0.0),
            thrust_ref_n=(vehicle.hover_thrust_n,) * 4,
            tilt_ref=0.0,
            rate_penalty_gain=controller.rate_penalty.gain if controller.rate_penalty.enabled else 0.0,
            mass_kg=vehicle.mass_kg,
        )

    def replace(self, **changes) -> NmpcParameters:
        """A copy with some fields changed (validated again): ``dataclasses.replace``'s result, at a third of its
        cost (it runs every cycle of an emergency descent)."""
        if not changes.keys() <= _FIELD_SET:
            return dataclasses.replace(self, **changes)  # an unknown field: dataclasses' error
        d = self.__dict__
        fields = {name: d[name] for name in _FIELDS}
        fields.update(changes)
        return NmpcParameters(**fields)

    @functools.cached_property
    def vector(self) -> np.ndarray:
        """The vector of :data:`problem.PARAMETER_LAYOUT` (read-only; built on first use: the solver reads :attr:`values`)."""
        p = np.array(self.values)
        p.setflags(write=False)
        return p


_FIELDS = tuple(f.name for f in dataclasses.fields(NmpcParameters))
_FIELD_SET = frozenset(_FIELDS)


class UpdateInfo(NamedTuple):
    """What the last reset/update did. Residual norms are of the KKT system at (t, x).

    Immutable; a NamedTuple rather than a frozen dataclass because one is built every
    control update (0.6 us instead of 4 us here)."""

    time_s: float
    residual: float  # ||F||: H_v, state continuity and costate recursion together
    residual_u: float  # ||H_v||
    residual_x: float
    residual_lambda: float
    constraint: float  # ||C|| of the dummy-input equalities
    gmres_iterations: int  # total over the update's continuation steps
    gmres_relative_residual: float
    horizon_s: float
    steps: int
    status: str
    unsolved: bool  # True: no solution accepted; the last accepted plan (else the thrust reference) was sent
    recovery: str = ""  # "corrector" / "re-initialised": the continuation result was rejected (safeguard);
    # "refined": accepted after the update was flown again in shorter steps (descent_refinement_steps);
    # "corrected": accepted after Newton iterations from it (correction_residual)
    budget_spent: bool = False  # the cycle budget ended the solver's work early


class NmpcController:
    """C/GMRES NMPC with the estimated effectiveness and references as runtime inputs.

    Construct with :meth:`build` (generates and compiles the solver, cached), then call
    :meth:`reset` once and :meth:`update` every control period.

    Args:
        build: the compiled library (:func:`codegen.build_solver_library`).
        vehicle, controller, solver: the configurations it was built for.
    """

    def __init__(self, build: Build, vehicle: Vehicle, controller: ControllerSettings, solver: SolverSettings):
        self.vehicle = vehicle
        self.controller = controller
        self.solver = solver
        self.build_info = build
        self._settings = solver_settings(solver, vehicle, controller.sampling_period_s)
        self._c = CgmresSolver(build.library, self._settings)
        self._n = solver.grid_points
        # the shaper writes the stage rows straight into the solver's parameter buffer
        self._shaper = ReferenceShaper(
            self._c.shape_function,
            self._n,
            solver.reference_bandwidth_radps,
            solver.parameter_time_constant_for(vehicle.motor_time_constant_s),
            rows=self._c.params_buffer,
        )
        # the horizon's origin: T(_t0) = _start_s, growing at _growth_per_s (1/s), as the C solver's
        self._t0, self._start_s, self._growth_per_s = 0.0, solver.horizon_initial_s, solver.horizon_growth_per_s
        self._lo, self._hi = vehicle.thrust_min_n, vehicle.thrust_max_n
        self._params: NmpcParameters | None = None
        self._traj: np.ndarray | None = None
        self._x = self._c.state_buffer  # the measured state, normalised, as the C solver reads it
        self._state_shape = (self._c.state_size,)
        self._write_state = struct.Struct(f"{self._c.state_size}d").pack_into  # floats into _x: half numpy's sequence assignment
        self._info, self._thrust = self._c.info, self._c.thrust_n  # the C solver's figures and first thrusts (views)
        self._needs_reset = False
        self._unsolved_run = 0  # consecutive updates without an accepted solution
        self.unsolved_count = 0  # updates that sent the plan instead of a solution
        self.budget_count = 0  # updates the cycle budget cut short
        self.recovery_count = 0  # updates whose continuation result was replaced (corrector, re-initialisation)
        self.correction_count = 0  # updates whose continuation result was Newton-corrected (correction_residual)
        self.refinement_count = 0  # updates flown again in descent_refinement_steps x the steps, and accepted
        self._refining = False
        self._recovering = False
        self.last: UpdateInfo | None = None

    @classmethod
    def build(
        cls, vehicle: Vehicle | None = None, controller: ControllerSettings | None = None, solver: SolverSettings | None = None
    ) -> NmpcController:
        """Generate and compile (or load from the cache) the solver for these configurations.

        Defaults are the packaged configurations (Tables I-III). Raises
        :class:`CompilerNotFoundError` when there is no C compiler.
        """
        vehicle = vehicle or load_vehicle()
        controller = controller or load_controller()
        solver = solver or load_solver()
        return cls(build_solver_library(vehicle, controller), vehicle, controller, solver)

    # ------------------------------------------------------------------ helpers
    @property
    def grid_points(self) -> int:
        return self._n

    @property
    def parameters(self) -> NmpcParameters | None:
        """The parameters of the last reset/update."""
        return self._params

    def horizon_s(self, t: float) -> float:
        """The prediction horizon T(t) (s) an update at ``t`` uses; its stages are at t + i T / N."""
        return self._horizon(t)

    def _horizon(self, t: float) -> float:
        s = self.solver
        el = max(0.0, t - self._t0)
        return self._start_s + (s.horizon_final_s - self._start_s) * (1.0 - math.exp(-self._growth_per_s * el))

    def _restarted(self, t, resumed: bool, start_s: float | None = None) -> None:
        """The horizon's new origin at ``t``: an engagement (``resumed`` False) or a restart in flight, at
        ``start_s`` (what the C solver reports; default the initial horizon)."""
        self._t0 = float(t)
        self._start_s = self.solver.horizon_initial_s if start_s is None else float(start_s)
        self._growth_per_s = self.solver.regrowth_per_s if resumed else self.solver.horizon_growth_per_s

    def _check(self, params, trajectory):
        if not isinstance(params, NmpcParameters):
            raise TypeError(f"params must be NmpcParameters, got {type(params).__name__}")
        if trajectory is not None:
            traj = np.asarray(trajectory, dtype=float)
            if traj.shape != (self._n + 1, 6) or not np.isfinite(traj).all():
                raise ValueError(
                    f"reference_trajectory: expected ({self._n + 1}, 6) finite position/velocity rows "
                    f"for the stages t + i T/N, got shape {traj.shape}"
                )
            return traj
        return None

    def _rows(self, rows, trajectory):
        if trajectory is not None:
            rows[:, 4:10] = trajectory
        return rows

    @property
    def cycle_budget_s(self) -> float:
        """The configured wall-clock time (s) one update may take: ``cycle_budget_fraction`` of the period (0: unbounded)."""
        return self._settings.cycle_budget_s

    def set_cycle_budget(self, seconds: float) -> None:
        """Bound each following reset and update to ``seconds`` of wall-clock time (0: unbounded),
        e.g. what the caller's cycle has left of :attr:`cycle_budget_s` after its own work."""
        self._c.set_budget(seconds)

    def refine(self, on: bool) -> None:
        """Whether the following updates are flown again in ``descent_refinement_steps`` times the steps when
        their continuation ends above ``correction_residual`` (the emergency descent: see the module docstring)."""
        if on != self._refining:
            self._refining = on
            self._c.set_refinement(self.solver.descent_refinement_steps if on else 1)

    @property
    def state_size(self) -> int:
        """13 (eq. 10), or 17 when the model carries the lagging rotor thrusts (N) at x[13:17]."""
        return self._c.state_size

    def _state(self, x):
        # plain Python on the 13 or 17 numbers: several numpy calls here cost ~15 us per cycle
        x = np.asarray(x, dtype=float)
        if x.shape != self._state_shape:
            raise ValueError(f"state must have {self._c.state_size} elements, got shape {x.shape}")
        vals = x.tolist()
        if not all_finite(vals):
            return False
        q0, q1, q2, q3 = vals[9:13]
        qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        if qn > 0.0:
            vals[9:13] = (q0 / qn, q1 / qn, q2 / qn, q3 / qn)
        self._write_state(self._x, 0, *vals)
        return qn > 0.0

    def _finish(self, t, rc, finite_state) -> np.ndarray:
        v = self._info.tolist()
        recovery = RECOVERY_TEXT.get(int(v[9]), "") if finite_state else ""
        if recovery == "re-initialised" or rc == STATUS_GAP:  # the C side restarted the horizon at (t, x)
            self._restarted(t, True, v[_HORIZON])
        status = (STATUS_TEXT.get(rc) or f"status {rc}") if finite_state else "state not finite"  # the f-string only when used
        u = self._thrust
        unsolved = rc not in (0, STATUS_GAP) or not finite_state or not all_finite(u.tolist())
        if unsolved:
            u = self._c.plan_n if self._c.plan(float(t)) >= 0 else np.clip(np.asarray(self._params.thrust_ref_n), self._lo, self._hi)
            self.unsolved_count += 1
            self._unsolved_run += 1
            # no finite solution left in C, or the warm start has not converged in a few updates
            # (the state has moved on from it): start again from the measured state next update
            if finite_state and (rc == -1 or self._unsolved_run % _RESTART_AFTER_UNSOLVED == 0):
                self._needs_reset = True
            if self._unsolved_run == 1:  # once per episode: nothing that logs on every cycle
                log.warning("NMPC at t=%.4f s: %s; sending the last accepted plan until a solution is accepted", t, status)
        else:
            if self._unsolved_run:
                log.warning("NMPC at t=%.4f s: solution accepted again after %d cycles on the plan", t, self._unsolved_run)
                self._unsolved_run = 0
            elif recovery == "corrected":  # accepted, its own result Newton-corrected: not a rejection
                self.correction_count += 1
            elif recovery == "refined":  # accepted, flown again in shorter steps: not a rejection
                self.refinement_count += 1
            elif recovery:
                self.recovery_count += 1
                if not self._recovering:  # once per run of recovered updates: nothing that logs every cycle
                    log.warning(
                        "NMPC at t=%.4f s: continuation update rejected (||F|| not finite or above %g); %s",
                        t, self.solver.residual_bound,
                        "Newton corrector used" if recovery == "corrector" else "solver re-initialised at the measured state",
                    )
            self._recovering = recovery in ("corrector", "re-initialised")
        budget_spent = bool(v[10]) if finite_state else False
        self.budget_count += budget_spent
        self.last = UpdateInfo(
            float(t), v[0], v[1], v[2], v[3], v[4], int(v[5]), v[6], v[7], int(v[8]), status, unsolved, recovery, budget_spent,
        )
        return u.copy()

    # ------------------------------------------------------------------ API
    def reset(self, t0: float, x0, params: NmpcParameters | None = None, reference_trajectory=None,
              resumed: bool = False) -> np.ndarray:
        """Initialise at time ``t0`` (s) and the measured state ``x0`` (:attr:`state_size`).

        The horizon starts at T(t0) = ``solver.horizon_initial_s`` (0 by default) and grows
        as T(t) = T0 + (T_f - T0)(1 - exp(-alpha (t - t0))), alpha = ``solver.horizon_growth_per_s``
        at an engagement, ``solver.horizon_regrowth_per_s`` if ``resumed`` (a restart in flight: the
        vehicle is not at rest, and the short horizon must not last). If T0 > 0 the initial solution
        is Newton-GMRES on the whole initial horizon from the thrust reference; if T0 = 0 it
        solves the zero-horizon optimality condition by Newton's method (Ohtsuka 2004).
        Returns the first thrusts (N).
        """
        params = params or self._params or NmpcParameters.hover(self.vehicle, self.controller)
        traj = self._check(params, reference_trajectory)
        self._needs_reset, self._unsolved_run = False, 0
        finite = self._state(x0)
        if not finite:
            raise ValueError(f"reset: initial state must be finite with a non-zero quaternion, got {x0}")
        self._params, self._traj = params, traj
        return self._reset(t0, resumed)

    def _reset(self, t0, resumed: bool) -> np.ndarray:
        self._restarted(t0, resumed)
        rows = self._shaper.reset(t0, self._x[0:3], self._x[3:6], self._params.values, self._horizon(t0))
        rc = self._c.reset(float(t0), self._x, self._rows(rows, self._traj), resumed)
        self._start_s = float(self._c.info[_HORIZON])  # a restart in flight may have begun on a longer horizon
        return self._finish(t0, rc, True)

    def update(self, t: float, x, params: NmpcParameters | None = None, reference_trajectory=None) -> np.ndarray:
        """One control update at time ``t`` (s) with the measured state ``x`` (:attr:`state_size`).

        ``params`` (default: unchanged) may change every call; ``reference_trajectory`` is an
        optional (N+1, 6) array of position (m) and velocity (m/s) references at the stages
        t + i T/N, overriding the constant references of ``params``. Returns four rotor
        thrusts (N) within [u_min, u_max], always finite; see :attr:`last` for ||F||.
        """
        if self._params is None:
            raise RuntimeError("NmpcController.update called before reset")
        if params is not None:
            if not isinstance(params, NmpcParameters):  # _check's, without its call: the trajectory is checked below
                raise TypeError(f"params must be NmpcParameters, got {type(params).__name__}")
            self._params = params
        if reference_trajectory is not None:
            self._traj = self._check(self._params, reference_trajectory)
        params = self._params
        finite = self._state(x)
        if not finite:
            return self._finish(t, -1, False)
        if self._needs_reset:
            self._needs_reset = False
            return self._reset(t, True)
        rows = self._shaper.advance(t, params.values, self._horizon(t))
        if self._traj is not None:  # _rows
            rows[:, 4:10] = self._traj
        rc = self._c.update(float(t), self._x, rows)
        return self._finish(t, rc, finite)

    def converge(self, t: float, x, iterations: int = 20, tolerance: float = 1e-8) -> UpdateInfo:
        """Newton-GMRES on the whole horizon at (t, x) with the last parameters (no continuation).

        For tests and for re-solving at a state after a long pause; not a per-cycle call.
        """
        if self._params is None:
            raise RuntimeError("NmpcController.converge called before reset")
        self._state(x)
        rc = self._c.newton(float(t), self._x, iterations, tolerance)
        self._finish(t, rc, True)
        return self.last

    def solution(self):
        """Copies of the horizon: (U (N, 12) = (u, u', mu) per stage, X (N, nx), Lambda (N, nx))."""
        return self._c.solution()

    def residual(self, t: float, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """KKT residual (F_u, F_x, F_lambda) of the current solution at (t, x) and the last parameters."""
        self._state(x)
        return self._c.residual(float(t), self._x, self._shaper.rows)
