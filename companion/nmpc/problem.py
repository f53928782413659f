"""The fault-aware optimal control problem of Sec. III-A/III-D as casadi SX expressions.

Prediction model: eq. (10), i.e. :func:`companion.model.state_derivative` with the
estimated rotor effectiveness m_hat and mass as runtime parameters. For a vehicle with a
motor time constant tau > 0 the state carries the four rotor thrusts too
(:func:`companion.model.actuated_state_derivative`, 17 states, with the rotor-speed lag's linearisation
(u - f) / tau): the command u reaches the rotors through the lag, as it does on a real vehicle; tau = 0 is the paper's 13-state model. Costs: terminal eq. (12) and
stage eq. (13) with the Table II weights (compile-time constants), the angular-rate
penalty eq. (11) and the dummy-input form of the thrust bounds.

Per stage the unknowns are ``v = (u(4), u'(4), mu(4))``: rotor thrusts (N), dummy inputs
(N) and the multipliers of the equalities

    C_i = (u_i - u_bar)^2 + u'_i^2 - (du / 2)^2 = 0,   u_bar = (u_max + u_min) / 2,
                                                      du = u_max - u_min,

which hold exactly when u_min <= u_i <= u_max. The term -r'_i u'_i of eq. (13) selects
u'_i >= 0.

The Hamiltonian is H = L + lambda^T f + mu^T C. With forward-Euler discretisation over
the horizon (step dtau = T / N) the KKT conditions of the discretised problem are

    x_{i+1} = x_i + f(x_i, u_i) dtau,                 x_0 = measured state,
    lambda_N = phi_x(x_N),  lambda_i = lambda_{i+1} + H_x(x_i, v_i, lambda_{i+1}) dtau,
    H_v(x_i, v_i, lambda_{i+1}) = 0,                  i = 0 .. N-1,

which the C/GMRES solver drives to zero; :func:`discretised_nlp` states the same problem
as an NLP for an independent direct solve.

Runtime parameters ``p`` (:data:`PARAMETER_LAYOUT`): m_hat(4), x_ref(6) = position (m)
and velocity (m/s) in the inertial z-up frame, omega_de(3) rad/s, u_de(4) N,
(q1^2 + q2^2)_de, the penalty gain gamma (so the "no penalty" variant is gamma = 0
at runtime), the mass (kg) the diagnosis estimates, and the external disturbance the observer
estimates (:mod:`companion.disturbance`), constant over the horizon: a force F_ext(3) (N,
inertial z up; F_ext / mass joins the translational acceleration) and a torque tau_ext(3)
(N m, body; J^-1 tau_ext joins the angular acceleration). Zero disturbance is eq. (10).
Changing any of them never rebuilds anything.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from companion import model
from companion.config import ControllerSettings, Vehicle

from .split import split_at

__all__ = [
    "THRUST_SIZE",
    "STAGE_SIZE",
    "PARAMETER_SIZE",
    "PARAMETER_LAYOUT",
    "Problem",
    "build_problem",
    "discretised_nlp",
]

THRUST_SIZE = model.INPUT_SIZE
STAGE_SIZE = 3 * THRUST_SIZE  # u, u', mu

#: name -> slice of the runtime parameter vector
PARAMETER_LAYOUT = {
    "effectiveness": slice(0, 4),
    "position_ref_m": slice(4, 7),
    "velocity_ref_mps": slice(7, 10),
    "rate_ref_radps": slice(10, 13),
    "thrust_ref_n": slice(13, 17),
    "tilt_ref": slice(17, 18),
    "rate_penalty_gain": slice(18, 19),
    "mass_kg": slice(19, 20),
    "force_ext_n": slice(20, 23),
    "torque_ext_nm": slice(23, 26),
}
PARAMETER_SIZE = 26


@dataclass(frozen=True)
class Problem:
    """casadi Functions of one optimal control problem (all SX, no free symbols).

    Attributes:
        state_size: 13 (eq. 10), or 17 with the rotor thrusts when the motors lag.
        f: (x, v, p) -> dx/dt (state_size), the prediction model; only u = v[0:4] enters.
        hxu: (x, v, lmd, p) -> (H_x (state_size), H_v (12)).
        phix: (x, p) -> phi_x (state_size), gradient of the terminal cost eq. (12).
        hv0: (x, v, p) -> H_v with lambda = phi_x(x): the zero-horizon optimality
            condition of the initial Newton solve (Ohtsuka 2004).
        hv0_jac: (x, v, p) -> d hv0 / dv (12 x 12, dense).
        lin: (x, v, p) -> (f_x (state_size x state_size), f_u (state_size x 4), L_xx (state_size x
            state_size)), dense, column-major: the stage's linearisation and its cost's curvature in x,
            the pieces of the Gauss-Newton (Riccati) preconditioner of GMRES.
        phixx: (x, p) -> phi_xx (state_size x state_size, dense), the terminal cost's curvature.
        stage_forward: (x, v, p) -> (f, aux): the rollout's forward recursion with (u', mu) eliminated,
            ``f`` and the values of ``(H_x, H_u)`` that do not depend on lambda (:mod:`.split`).
        stage_backward: (aux, x, v, lmd, p) -> (H_x, H_u (4)): the same values as ``hxu``'s H_x and
            H_v[0:4], from ``stage_forward``'s ``aux`` at the same (x, v, p).
        aux_size: the length of ``aux``.
        stage_cost: (x, v, p) -> L of eq. (13).
        terminal_cost: (x, p) -> phi of eq. (12).
        constraint: (v) -> C (4), the dummy-input equalities.
    """

    state_size: int
    f: ca.Function
    hxu: ca.Function
    phix: ca.Function
    hv0: ca.Function
    hv0_jac: ca.Function
    lin: ca.Function
    phixx: ca.Function
    stage_forward: ca.Function
    stage_backward: ca.Function
    aux_size: int
    stage_cost: ca.Function
    terminal_cost: ca.Function
    constraint: ca.Function
    thrust_min_n: float
    thrust_max_n: float
    #: the structural nonzeros (row, column) of lin's f_x and f_u: the Riccati preconditioner's loops
    fx_nonzeros: tuple[tuple[int, int], ...] = ()
    fu_nonzeros: tuple[tuple[int, int], ...] = ()

    def generated(self) -> list[ca.Function]:
        """The functions the C solver calls, in a fixed order."""
        return [self.f, self.hxu, self.phix, self.hv0, self.hv0_jac, self.lin, self.phixx, self.stage_forward,
                self.stage_backward]


def _rate_penalty(omega, gamma, slope, limit):
    """Eq. (11): ~0 inside |omega_i| < limit, rising to gamma per axis beyond it."""
    total = 0
    for i in range(3):
        total += (1 + ca.tanh(slope * (omega[i] - limit))) / 2 + (1 + ca.tanh(slope * (-limit - omega[i]))) / 2
    return gamma * total


def _tracking_cost(x, p, controller: ControllerSettings, vehicle: Vehicle):
    """The terms eqs. (12) and (13) share: state tracking, tilt and the rate penalty."""
    w = controller.weights
    pos_ref = p[PARAMETER_LAYOUT["position_ref_m"]]
    vel_ref = p[PARAMETER_LAYOUT["velocity_ref_mps"]]
    rate_ref = p[PARAMETER_LAYOUT["rate_ref_radps"]]
    tilt_ref = p[PARAMETER_LAYOUT["tilt_ref"]][0]
    gamma = p[PARAMETER_LAYOUT["rate_penalty_gain"]][0]
    cost = 0
    for i in range(3):
        cost += w.position[i] * (x[i] - pos_ref[i]) ** 2
        cost += w.velocity[i] * (x[3 + i] - vel_ref[i]) ** 2
        cost += w.angular_rate[i] * (x[6 + i] - rate_ref[i]) ** 2
    cost += w.tilt * (model.tilt_measure(x[model.QUATERNION]) - tilt_ref) ** 2
    penalty = controller.rate_penalty
    cost += _rate_penalty(x[model.RATE], gamma, penalty.slope_s_per_rad, vehicle.gyro_limit_radps)
    return cost


def _constraint(v, vehicle: Vehicle):
    u_bar = 0.5 * (vehicle.thrust_max_n + vehicle.thrust_min_n)
    half_range = 0.5 * (vehicle.thrust_max_n - vehicle.thrust_min_n)
    u, ud = v[0:4], v[4:8]
    return ca.vertcat(*[(u[i] - u_bar) ** 2 + ud[i] ** 2 - half_range**2 for i in range(4)])


def build_problem(vehicle: Vehicle, controller: ControllerSettings) -> Problem:
    """The optimal control problem for ``vehicle`` with the weights of ``controller``."""
    nx = model.ACTUATED_STATE_SIZE if vehicle.motor_time_constant_s > 0.0 else model.STATE_SIZE
    x = ca.SX.sym("x", nx)
    v = ca.SX.sym("v", STAGE_SIZE)
    lmd = ca.SX.sym("lmd", nx)
    p = ca.SX.sym("p", PARAMETER_SIZE)
    u, ud, mu = v[0:4], v[4:8], v[8:12]
    m_hat = p[PARAMETER_LAYOUT["effectiveness"]]
    u_ref = p[PARAMETER_LAYOUT["thrust_ref_n"]]
    w = controller.weights

    mass = p[PARAMETER_LAYOUT["mass_kg"]][0]
    force = p[PARAMETER_LAYOUT["force_ext_n"]]
    torque = p[PARAMETER_LAYOUT["torque_ext_nm"]]
    if nx == model.STATE_SIZE:
        xdot = model.state_derivative(x, u, m_hat, vehicle, mass, force, torque)
    else:
        # the lag's linearisation (u - f) / tau: through sqrt(f u) the continuation lost Fig. 4's second fault under
        # a 50 ms lag (0.98 m off, 53 mm with the linearisation), its derivative growing as a rotor nears u_min
        xdot = model.actuated_state_derivative(x, u, m_hat, vehicle, mass, force, torque, linearised_lag=True)
    phi = _tracking_cost(x, p, controller, vehicle)
    stage = _tracking_cost(x, p, controller, vehicle)
    for i in range(4):
        stage += w.thrust[i] * (u[i] - u_ref[i]) ** 2 - w.dummy[i] * ud[i]
    c = _constraint(v, vehicle)
    ham = stage + ca.dot(lmd, xdot) + ca.dot(mu, c)

    h_x = ca.gradient(ham, x)
    h_v = ca.gradient(ham, v)
    phi_x = ca.gradient(phi, x)
    h_v0 = ca.substitute(h_v, lmd, phi_x)

    cse = {"cse": True}  # common subexpressions of the reverse-mode gradients: ~4 % fewer operations
    # the rollout's stage with (u', mu) eliminated: f, then H_x and H_u, split at lambda (Clover: 332
    # operations a stage instead of f's 95 and hxu's 289)
    hxu_u = ca.Function("ftc_nmpc_stage", [x, v, lmd, p], [h_x, h_v[0:4]], cse)
    stage_forward, stage_backward, aux_size = split_at(hxu_u, 2, [xdot], [x, v, lmd, p], "ftc_nmpc_stage")
    return Problem(
        state_size=nx,
        f=ca.Function("ftc_nmpc_f", [x, v, p], [xdot], ["x", "v", "p"], ["xdot"], cse),
        hxu=ca.Function("ftc_nmpc_hxu", [x, v, lmd, p], [h_x, h_v], ["x", "v", "lmd", "p"], ["hx", "hv"], cse),
        phix=ca.Function("ftc_nmpc_phix", [x, p], [phi_x], ["x", "p"], ["phix"], cse),
        hv0=ca.Function("ftc_nmpc_hv0", [x, v, p], [h_v0], ["x", "v", "p"], ["hv"], cse),
        hv0_jac=ca.Function(
            "ftc_nmpc_hv0_jac", [x, v, p], [ca.densify(ca.jacobian(h_v0, v))], ["x", "v", "p"], ["jac"], cse
        ),
        lin=ca.Function(
            "ftc_nmpc_lin", [x, v, p],
            [ca.densify(ca.jacobian(xdot, x)), ca.densify(ca.jacobian(xdot, u)), ca.densify(ca.hessian(stage, x)[0])],
            ["x", "v", "p"], ["fx", "fu", "lxx"], cse,
        ),
        phixx=ca.Function("ftc_nmpc_phixx", [x, p], [ca.densify(ca.hessian(phi, x)[0])], ["x", "p"], ["phixx"], cse),
        stage_forward=stage_forward,
        stage_backward=stage_backward,
        aux_size=aux_size,
        stage_cost=ca.Function("stage_cost", [x, v, p], [stage]),
        terminal_cost=ca.Function("terminal_cost", [x, p], [phi]),
        constraint=ca.Function("constraint", [v], [c]),
        thrust_min_n=vehicle.thrust_min_n,
        thrust_max_n=vehicle.thrust_max_n,
        fx_nonzeros=_nonzeros(ca.jacobian(xdot, x)),
        fu_nonzeros=_nonzeros(ca.jacobian(xdot, u)),
    )


def _nonzeros(matrix: ca.SX) -> tuple[tuple[int, int], ...]:
    rows, cols = matrix.sparsity().get_triplet()
    return tuple(zip(rows, cols))


def discretised_nlp(problem: Problem, x0, params, horizon_s: float, grid_points: int):
    """The forward-Euler discretised problem the C/GMRES solver solves, as a casadi NLP.

    Decision variables ``w = (v_0 .. v_{N-1}, x_1 .. x_N)`` with v = (u, u') per stage
    (the multipliers mu are the NLP's own). Returns ``(nlp, unpack)`` where ``nlp`` is a
    dict for ``casadi.nlpsol`` (equality constraints g = 0: dynamics, then C) and
    ``unpack(w) -> (U (N x 8), X (N x state_size))``. ``params`` is a (N+1) x PARAMETER_SIZE
    array (row i for stage i, row N for the terminal cost) or one row for all stages.
    """
    n = grid_points
    dtau = horizon_s / n
    params = np.atleast_2d(np.asarray(params, dtype=float))
    if params.shape[0] == 1:
        params = np.repeat(params, n + 1, axis=0)
    uvars = [ca.SX.sym(f"v{i}", 8) for i in range(n)]
    nx = problem.state_size
    xvars = [ca.SX.sym(f"x{i + 1}", nx) for i in range(n)]
    zeros_mu = ca.DM.zeros(4)
    cost = 0
    g_dyn, g_con = [], []
    xi = ca.DM(np.asarray(x0, dtype=float))
    for i in range(n):
        vi = ca.vertcat(uvars[i], zeros_mu)
        cost += problem.stage_cost(xi, vi, params[i]) * dtau
        g_dyn.append(xi + problem.f(xi, vi, params[i]) * dtau - xvars[i])
        g_con.append(problem.constraint(vi))
        xi = xvars[i]
    cost += problem.terminal_cost(xi, params[n])
    w = ca.vertcat(*uvars, *xvars)
    nlp = {"x": w, "f": cost, "g": ca.vertcat(*g_dyn, *g_con)}

    def unpack(sol):
        sol = np.asarray(sol, dtype=float).ravel()
        u = sol[: 8 * n].reshape(n, 8)
        xs = sol[8 * n :].reshape(n, nx)
        return u, xs

    return nlp, unpack
