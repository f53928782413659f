"""The loaded C/GMRES solver: a thin ctypes wrapper around ``cgmres.c``.

All buffers are allocated once; a control update is one C call
(:meth:`CgmresSolver.update`) that takes the measured state and the parameter rows and
writes the thrusts and the figures of :data:`INFO_FIELDS`.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from companion.config import SolverSettings, Vehicle

from .problem import PARAMETER_SIZE, STAGE_SIZE

__all__ = ["INFO_FIELDS", "RECOVERY_TEXT", "STATUS_GAP", "STATUS_TEXT", "CgmresSolver", "solver_settings"]

#: names of the figures the C solver reports after every update (cgmres.h FTC_INFO_*)
INFO_FIELDS = (
    "residual",
    "residual_u",
    "residual_x",
    "residual_lambda",
    "constraint",
    "gmres_iterations",
    "gmres_relative_residual",
    "horizon_s",
    "steps",
    "recovery",
    "budget_spent",
)
#: FTC_INFO_RECOVERY codes (cgmres.h FTC_RECOVERY_*): what replaced a rejected continuation update
RECOVERY_TEXT = {0: "", 1: "corrector", 2: "re-initialised", 3: "corrected", 4: "refined"}
#: the status of an update after a long gap (cgmres.h FTC_GAP): re-initialised at (t, x), a solution
STATUS_GAP = -4
STATUS_TEXT = {
    0: "ok",
    -1: "solution not finite",
    -2: "time went backwards",
    -3: "out of memory",
    -4: "update after a long gap: solver re-initialised",
    -5: "no solution: ||F|| above residual_bound after (re-)initialisation",
    -6: "cycle budget spent before a solution within residual_bound",
}


class _Settings(ctypes.Structure):
    """Mirror of ftc_nmpc_settings in cgmres.h (same order)."""

    _fields_ = [
        ("horizon_final_s", ctypes.c_double),
        ("horizon_initial_s", ctypes.c_double),
        ("horizon_growth_per_s", ctypes.c_double),
        ("stabilization_per_s", ctypes.c_double),
        ("fd_step", ctypes.c_double),
        ("gmres_tolerance", ctypes.c_double),
        ("newton_tolerance", ctypes.c_double),
        ("nominal_step_s", ctypes.c_double),
        ("max_gap_s", ctypes.c_double),
        ("thrust_min_n", ctypes.c_double),
        ("thrust_max_n", ctypes.c_double),
        ("grid_points", ctypes.c_int),
        ("gmres_max_iterations", ctypes.c_int),
        ("steps_per_period", ctypes.c_int),
        ("newton_iterations", ctypes.c_int),
        ("multiple_shooting", ctypes.c_int),
        ("gmres_absolute_tolerance", ctypes.c_double),
        ("eliminate_dummy", ctypes.c_int),
        ("residual_bound", ctypes.c_double),
        ("corrector_iterations", ctypes.c_int),
        ("cycle_budget_s", ctypes.c_double),
        ("hold_above_s", ctypes.c_double),
        ("preconditioner", ctypes.c_int),
        ("correction_residual", ctypes.c_double),
        ("correction_iterations", ctypes.c_int),
        ("horizon_regrowth_per_s", ctypes.c_double),
        ("horizon_restart_factor", ctypes.c_double),
        ("refinement_steps", ctypes.c_int),
    ]


def solver_settings(solver: SolverSettings, vehicle: Vehicle, sampling_period_s: float) -> _Settings:
    """The C settings for ``solver`` at the control period ``sampling_period_s``."""
    return _Settings(
        horizon_final_s=solver.horizon_final_s,
        horizon_initial_s=solver.horizon_initial_s,
        horizon_growth_per_s=solver.horizon_growth_per_s,
        stabilization_per_s=solver.stabilization_per_s,
        fd_step=solver.finite_difference_step,
        gmres_tolerance=solver.gmres_tolerance,
        newton_tolerance=solver.initial_newton_tolerance,
        nominal_step_s=sampling_period_s / solver.steps_per_period,
        max_gap_s=solver.max_update_gap_s,
        thrust_min_n=vehicle.thrust_min_n,
        thrust_max_n=vehicle.thrust_max_n,
        grid_points=solver.grid_points,
        gmres_max_iterations=solver.gmres_max_iterations,
        steps_per_period=solver.steps_per_period,
        newton_iterations=solver.initial_newton_iterations,
        multiple_shooting=1 if solver.shooting == "multiple" else 0,
        gmres_absolute_tolerance=solver.gmres_absolute_tolerance,
        eliminate_dummy=1 if solver.dummy_inputs == "eliminated" else 0,
        residual_bound=solver.residual_bound,
        corrector_iterations=solver.corrector_iterations,
        cycle_budget_s=solver.cycle_budget_fraction * sampling_period_s,
        hold_above_s=solver.hold_first_stage_above_periods * sampling_period_s,
        preconditioner=1 if solver.preconditioner == "riccati" else 0,
        correction_residual=solver.correction_residual,
        correction_iterations=solver.correction_iterations,
        horizon_regrowth_per_s=solver.regrowth_per_s,
        horizon_restart_factor=solver.horizon_restart_factor,
        refinement_steps=1,  # turned on per mode (NmpcController.refine)
    )


_P = ctypes.c_void_p
_D = ctypes.c_double
_I = ctypes.c_int

_SIGNATURES = {
    "ftc_nmpc_sizes": (_I, [_P, _P, _P]),
    "ftc_nmpc_create": (_P, [ctypes.POINTER(_Settings)]),
    "ftc_nmpc_destroy": (None, [_P]),
    "ftc_nmpc_reset": (_I, [_P, _D, _P, _P, _I, _P, _P]),
    "ftc_nmpc_update": (_I, [_P, _D, _P, _P, _P, _P]),
    "ftc_nmpc_newton": (_I, [_P, _D, _P, _I, _D, _P]),
    "ftc_nmpc_plan": (_I, [_P, _D, _P]),
    "ftc_nmpc_set_budget": (None, [_P, _D]),
    "ftc_nmpc_set_refinement": (None, [_P, _I]),
    "ftc_nmpc_get_solution": (None, [_P, _P, _P, _P]),
    "ftc_nmpc_get_rate": (None, [_P, _P]),
    "ftc_nmpc_set_solution": (None, [_P, _P, _P, _P]),
    "ftc_nmpc_residual": (None, [_P, _D, _P, _P, _P, _P, _P]),
    "ftc_nmpc_shape": (None, [_I, _D, _D, _D, _D, _I, _P, _P, _P, _P]),
}


def _load(path: Path) -> tuple[ctypes.CDLL, int]:
    lib = ctypes.CDLL(str(path))
    for name, (res, args) in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.restype = res
        fn.argtypes = args
    sizes = [ctypes.c_int() for _ in range(3)]
    lib.ftc_nmpc_sizes(*[ctypes.addressof(s) for s in sizes])
    nx, nv, np_ = (s.value for s in sizes)
    if nx not in (13, 17) or (nv, np_) != (STAGE_SIZE, PARAMETER_SIZE):
        raise RuntimeError(
            f"{path}: solver dimensions {(nx, nv, np_)} do not match the problem (13 or 17, {STAGE_SIZE}, {PARAMETER_SIZE})"
        )
    return lib, nx


class CgmresSolver:
    """One C/GMRES solver instance in a compiled library (not thread-safe: one caller).

    Args:
        library: path of the shared library built by :func:`codegen.build_solver_library`.
        settings: from :func:`solver_settings`.
    """

    def __init__(self, library: Path, settings: _Settings):
        self._lib, self.state_size = _load(library)
        self.grid_points = settings.grid_points
        self._settings = settings
        handle = self._lib.ftc_nmpc_create(ctypes.byref(settings))
        if not handle:
            raise MemoryError("ftc_nmpc_create failed (invalid settings or out of memory)")
        self._handle = handle
        n = self.grid_points
        self._x = np.zeros(self.state_size)
        self._params = np.zeros((n + 1, PARAMETER_SIZE))
        self._u = np.zeros(4)
        self._info = np.zeros(len(INFO_FIELDS))
        self._plan = np.zeros(4)
        self._ptr = {k: getattr(self, k).ctypes.data for k in ("_x", "_params", "_u", "_info", "_plan")}
        p = self._ptr
        self._update_fn = self._lib.ftc_nmpc_update
        self._update_args = (p["_x"], p["_params"], p["_u"], p["_info"])

    def __del__(self):
        handle = getattr(self, "_handle", None)
        if handle:
            self._lib.ftc_nmpc_destroy(handle)
            self._handle = None

    # -- per-cycle calls: arguments are copied into preallocated buffers ----------
    def reset(self, t0: float, x0: np.ndarray, params: np.ndarray, resumed: bool = False) -> int:
        """Initial solution at (t0, x0); params (N+1, PARAMETER_SIZE). The horizon then grows at
        ``horizon_regrowth_per_s`` if ``resumed`` (a restart in flight), else at ``horizon_growth_per_s``.
        Returns the C status."""
        if x0 is not self._x:
            self._x[:] = x0
        if params is not self._params:
            self._params[:] = params
        p = self._ptr
        return self._lib.ftc_nmpc_reset(self._handle, t0, p["_x"], p["_params"], int(resumed), p["_u"], p["_info"])

    def update(self, t: float, x: np.ndarray, params: np.ndarray) -> int:
        """One control update at (t, x); params (N+1, PARAMETER_SIZE) or (PARAMETER_SIZE,) for all rows.

        ``x`` and ``params`` may be :attr:`state_buffer` and :attr:`params_buffer`
        themselves (filled by the caller): then nothing is copied."""
        if x is not self._x:
            self._x[:] = x
        if params is not self._params:
            self._params[:] = params
        return self._update_fn(self._handle, t, *self._update_args)

    def newton(self, t: float, x: np.ndarray, iterations: int, tolerance: float) -> int:
        """Newton-GMRES on the whole horizon at (t, x) with the last parameters."""
        if x is not self._x:
            self._x[:] = x
        p = self._ptr
        return self._lib.ftc_nmpc_newton(self._handle, t, p["_x"], int(iterations), float(tolerance), p["_info"])

    def plan(self, t: float) -> int:
        """Into :attr:`plan_n`: the thrusts (N) the last accepted solution planned for time ``t``.

        Returns 0, 1 if ``t`` is past that solution's horizon (its last stage is held), -1 if
        no solution was accepted yet."""
        return self._lib.ftc_nmpc_plan(self._handle, t, self._ptr["_plan"])

    def set_budget(self, budget_s: float) -> None:
        """Wall-clock time (s) each following reset/update may take; 0: unbounded."""
        self._lib.ftc_nmpc_set_budget(self._handle, budget_s)

    def set_refinement(self, steps: int) -> None:
        """Refinement steps factor of the following updates (cgmres.h refinement_steps; 1: none)."""
        self._lib.ftc_nmpc_set_refinement(self._handle, steps)

    @property
    def plan_n(self) -> np.ndarray:
        """The thrusts of the last :meth:`plan` call, within [u_min, u_max] (a view)."""
        return self._plan

    @property
    def state_buffer(self) -> np.ndarray:
        """The (state_size,) state array the C calls read (write into it to avoid a copy)."""
        return self._x

    @property
    def params_buffer(self) -> np.ndarray:
        """The (N+1, PARAMETER_SIZE) parameter rows the C calls read (write into it to avoid a copy)."""
        return self._params

    @property
    def shape_function(self):
        """``ftc_nmpc_shape`` of this library, for :class:`reference.ReferenceShaper`."""
        return self._lib.ftc_nmpc_shape

    @property
    def thrust_n(self) -> np.ndarray:
        """First-stage thrusts of the last call, clipped to [u_min, u_max] (a view)."""
        return self._u

    @property
    def info(self) -> np.ndarray:
        """Figures of the last call, in the order of :data:`INFO_FIELDS` (a view)."""
        return self._info

    # -- inspection ---------------------------------------------------------------
    def solution(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of (U (N, 12), X (N, nx) = x_1..x_N, L (N, nx) = lambda_1..lambda_N)."""
        n = self.grid_points
        u = np.zeros((n, STAGE_SIZE))
        x = np.zeros((n, self.state_size))
        lmd = np.zeros((n, self.state_size))
        self._lib.ftc_nmpc_get_solution(self._handle, u.ctypes.data, x.ctypes.data, lmd.ctypes.data)
        return u, x, lmd

    def solution_rate(self) -> np.ndarray:
        """Copy of the last solution rate dU/dt (GMRES space: N x 4 thrusts when (u', mu) are
        eliminated, else N x 12)."""
        width = 4 if self._settings.eliminate_dummy else STAGE_SIZE
        out = np.zeros((self.grid_points, width))
        self._lib.ftc_nmpc_get_rate(self._handle, out.ctypes.data)
        return out

    def set_solution(self, u: np.ndarray, x: np.ndarray, lmd: np.ndarray) -> None:
        """Overwrite the solution (e.g. a warm start from elsewhere)."""
        n = self.grid_points
        bufs = [np.ascontiguousarray(a, dtype=float).reshape(n, k) for a, k in ((u, STAGE_SIZE), (x, self.state_size), (lmd, self.state_size))]
        self._lib.ftc_nmpc_set_solution(self._handle, *[b.ctypes.data for b in bufs])

    def residual(self, t: float, x: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """KKT residual (F_u (N, 12), F_x (N, nx), F_lambda (N, nx)) of the current solution."""
        n = self.grid_points
        xb = np.ascontiguousarray(x, dtype=float)
        pb = np.ascontiguousarray(np.broadcast_to(params, (n + 1, PARAMETER_SIZE)), dtype=float)
        fu = np.zeros((n, STAGE_SIZE))
        fx = np.zeros((n, self.state_size))
        fl = np.zeros((n, self.state_size))
        self._lib.ftc_nmpc_residual(self._handle, t, xb.ctypes.data, pb.ctypes.data, fu.ctypes.data, fx.ctypes.data, fl.ctypes.data)
        return fu, fx, fl
