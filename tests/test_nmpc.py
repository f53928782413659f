"""Compiled C/GMRES NMPC: derivatives, compiled residual, closed loop, direct solve, cache."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
from fakes import recorded_updates

from companion import model
from companion.nmpc import CompilerNotFoundError, NmpcController, NmpcParameters
from companion.nmpc.codegen import build_solver_library
from companion.nmpc.problem import PARAMETER_LAYOUT, PARAMETER_SIZE, build_problem, discretised_nlp
from firmware_bridge.rotations import quaternion_from_euler

RNG = np.random.default_rng(20261213)


_DISTURBANCE_RNG = np.random.default_rng(11)


def _random_point(vehicle):
    x = model.hover_state(RNG.normal(0, 0.1, 3))
    x[3:9] = RNG.normal(0, 0.5, 6)
    x[6:9] += (4.2, -4.3, 0.1)  # rates near the gyro limit: the penalty's steep part contributes
    x[9:13] = quaternion_from_euler(*RNG.normal(0, 0.3, 3))
    v = np.concatenate([RNG.uniform(1, 9, 4), RNG.uniform(0.5, 4, 4), RNG.uniform(0.01, 1, 4)])
    lmd = RNG.normal(0, 50, 13)
    p = np.concatenate([RNG.uniform(0.3, 1, 4), RNG.normal(0, 0.1, 6), RNG.normal(0, 1, 3), RNG.uniform(1, 4, 4), [0.02], [1000.0], RNG.uniform(0.7, 1.0, 1)])
    # the external force (N) and torque (N m) of the disturbance observer, from their own generator
    # (the draws above stay what they were)
    p = np.concatenate([p, _DISTURBANCE_RNG.normal(0, 0.3, 3), _DISTURBANCE_RNG.normal(0, 0.01, 3)])
    return x, v, lmd, p


def _central_gradient(fun, z, step=1e-6):
    g = np.zeros_like(z)
    for i in range(z.size):
        e = np.zeros_like(z)
        e[i] = step * max(1.0, abs(z[i]))
        g[i] = (fun(z + e) - fun(z - e)) / (2 * e[i])
    return g


def test_generated_hamiltonian_derivatives_match_finite_differences(vehicle, controller_config):
    prob = build_problem(vehicle, controller_config)
    for _ in range(3):
        x, v, lmd, p = _random_point(vehicle)

        def ham(xx, vv):
            return float(prob.stage_cost(xx, vv, p)) + lmd @ np.asarray(prob.f(xx, vv, p)).ravel() + v[8:] @ np.asarray(prob.constraint(vv)).ravel()

        hx, hv = (np.asarray(a).ravel() for a in prob.hxu(x, v, lmd, p))
        # mu enters H linearly through C; hold it at v's value while differencing u, u'
        hx_fd = _central_gradient(lambda xx: ham(xx, v), x)
        hv_fd = _central_gradient(lambda vv: float(prob.stage_cost(x, vv, p)) + lmd @ np.asarray(prob.f(x, vv, p)).ravel() + vv[8:] @ np.asarray(prob.constraint(vv)).ravel(), v)
        np.testing.assert_allclose(hx, hx_fd, rtol=1e-6, atol=1e-6 * np.abs(hx).max())
        np.testing.assert_allclose(hv, hv_fd, rtol=1e-6, atol=1e-6 * np.abs(hv).max())
        phix = np.asarray(prob.phix(x, p)).ravel()
        phix_fd = _central_gradient(lambda xx: float(prob.terminal_cost(xx, p)), x)
        np.testing.assert_allclose(phix, phix_fd, rtol=1e-6, atol=1e-6 * np.abs(phix).max())
        jac = np.asarray(prob.hv0_jac(x, v, p))
        jac_fd = np.column_stack([_central_gradient(lambda vv: float(np.asarray(prob.hv0(x, vv, p))[i, 0]), v) for i in range(12)]).T
        np.testing.assert_allclose(jac, jac_fd, rtol=1e-5, atol=1e-5 * np.abs(jac).max())


def test_constraint_holds_exactly_on_the_thrust_bounds(vehicle, controller_config):
    prob = build_problem(vehicle, controller_config)
    for u in (vehicle.thrust_min_n, vehicle.thrust_max_n):
        v = np.concatenate([[u] * 4, [0.0] * 4, [0.0] * 4])
        np.testing.assert_allclose(np.asarray(prob.constraint(v)).ravel(), 0.0, atol=1e-12)


def test_tanh_is_one_to_the_last_bit_where_the_compiled_solver_skips_the_call():
    """The solver's translation unit returns copysign(1, x) for |x| >= 22 instead of calling tanh
    (codegen.TANH_FAST_PATH): that is tanh's own value there, and not below it."""
    x = np.concatenate([np.linspace(22.0, 60.0, 2001), np.logspace(np.log10(60.0), 300.0, 200), [np.inf]])
    assert all(math.tanh(v) == 1.0 and math.tanh(-v) == -1.0 for v in x)
    assert math.tanh(18.0) < 1.0


def test_compiled_residual_agrees_with_symbolic(nmpc, vehicle, controller_config):
    prob = build_problem(vehicle, controller_config)
    n = nmpc.grid_points
    x0, _, _, p = _random_point(vehicle)
    params = np.tile(p, (n + 1, 1))
    params[n, 4] += 0.05  # a distinct terminal row: the compiled code must use it for phi_x
    nmpc.reset(0.0, model.hover_state(), NmpcParameters.hover(vehicle, controller_config))
    U = np.column_stack([RNG.uniform(1, 9, (n, 4)), RNG.uniform(0.5, 4, (n, 4)), RNG.uniform(0, 1, (n, 4))])
    X = x0 + RNG.normal(0, 0.01, (n, 13))
    L = RNG.normal(0, 10, (n, 13))
    nmpc._c.set_solution(U, X, L)
    t = 0.3
    fu, fx, fl = nmpc._c.residual(t, x0, params)

    horizon = nmpc._horizon(t)
    dtau = horizon / n
    xs = np.vstack([x0, X])
    fu_ref = np.zeros_like(fu)
    fx_ref = np.zeros_like(fx)
    fl_ref = np.zeros_like(fl)
    for i in range(n):
        xdot = np.asarray(prob.f(xs[i], U[i], params[i])).ravel()
        fx_ref[i] = xs[i] + dtau * xdot - X[i]
        hx, hv = (np.asarray(a).ravel() for a in prob.hxu(xs[i], U[i], L[i], params[i]))
        fu_ref[i] = hv
        if i > 0:
            fl_ref[i - 1] = L[i] + dtau * hx - L[i - 1]
    fl_ref[n - 1] = np.asarray(prob.phix(X[n - 1], params[n])).ravel() - L[n - 1]
    for got, want in ((fu, fu_ref), (fx, fx_ref), (fl, fl_ref)):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())


def _fly(ctrl, vehicle, x0, duration_s, params, period_s=0.005):
    """Closed loop with the foundation's plant (thrust clipped to [u_min, u_max])."""
    from sim.plant import Plant

    plant = Plant(vehicle, rate_hz=1000.0)
    plant.reset(0.0, x0)
    u = ctrl.reset(0.0, plant.state, params)
    log = []
    for _ in range(int(round(duration_s / period_s))):
        assert np.all(np.isfinite(u)) and np.all(u >= vehicle.thrust_min_n) and np.all(u <= vehicle.thrust_max_n)
        plant.step(u, period_s)
        u = ctrl.update(plant.time_s, plant.state, params)
        log.append((plant.state, ctrl.last))
    return log


@pytest.mark.slow
def test_closed_loop_returns_to_hover_from_a_perturbed_start(nmpc, vehicle, controller_config):
    params = NmpcParameters.hover(vehicle, controller_config)
    x0 = model.hover_state((0.05, 0.05, 0.05))
    x0[9:13] = quaternion_from_euler(0.1, 0.1, 0.1)
    log = _fly(nmpc, vehicle, x0, 2.5, params)
    final, info = log[-1]
    assert np.linalg.norm(final[0:3]) < 0.01  # within 1 cm of the reference
    assert np.linalg.norm(final[3:6]) < 0.02
    assert np.abs(final[6:9]).max() < 0.05
    assert info.residual < 1e-2
    assert not any(i.unsolved for _, i in log)


def test_continuation_agrees_with_a_direct_solve_by_ipopt(nmpc, vehicle, controller_config):
    """At a fixed faulty state the C/GMRES solution converges to the NLP's KKT point."""
    params = NmpcParameters.hover(vehicle, controller_config).replace(effectiveness=(0.8, 1.0, 1.0, 1.0))
    x = model.hover_state((0.01, -0.01, 0.005))
    x[9:13] = quaternion_from_euler(0.02, -0.01, 0.0)
    nmpc.reset(0.0, x, params)
    t = 0.0
    for _ in range(400):  # 2 s of continuation at a frozen state: T -> 0.98 T_f, F -> 0
        t += 0.005
        nmpc.update(t, x, params)
    # floor of ||F|| under continuation: forward differences of h = 1e-8 on terms ~1e4
    # (weights 8e4) cancel to ~1e-16 * 1e4 / 1e-8 = 1e-4
    assert nmpc.last.residual < 1e-3
    horizon = nmpc.last.horizon_s
    rows = nmpc._shaper.rows.copy()
    u_cgmres = nmpc.solution()[0]

    prob = build_problem(vehicle, controller_config)
    nlp, unpack = discretised_nlp(prob, x, rows, horizon, nmpc.grid_points)
    solver = ca.nlpsol("direct", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-12})
    n = nmpc.grid_points
    w0 = np.concatenate([np.tile([vehicle.hover_thrust_n] * 4 + [4.0] * 4, n), np.tile(x, n)])
    sol = solver(x0=w0, lbg=0, ubg=0)
    assert solver.stats()["success"]
    u_direct, _ = unpack(sol["x"])
    np.testing.assert_allclose(u_cgmres[:, 0:4], u_direct[:, 0:4], atol=1e-3)  # N
    # Newton-GMRES on the same horizon removes the continuation's lag; it is itself limited
    # by the same forward differences (measured: ||F|| 2e-5, thrusts within 3e-5 N)
    info = nmpc.converge(t, x, iterations=10, tolerance=1e-10)
    u_newton = nmpc.solution()[0]
    assert info.residual < 1e-4
    np.testing.assert_allclose(u_newton[:, 0:8], u_direct, atol=2e-4)
    assert np.all(u_newton[:, 0:4] > vehicle.thrust_min_n) and np.all(u_newton[:, 0:4] < vehicle.thrust_max_n)


def test_commands_are_finite_and_within_bounds_far_from_hover(nmpc, vehicle, controller_config, caplog):
    params = NmpcParameters.hover(vehicle, controller_config)
    x = model.hover_state((1.0, -1.0, 2.0))
    x[6:9] = (6.0, -6.0, 3.0)
    x[9:13] = quaternion_from_euler(0.8, -0.6, 1.0)
    u = nmpc.reset(0.0, x, params)
    t = 0.0
    for _ in range(40):
        assert np.all(np.isfinite(u)) and np.all(u >= vehicle.thrust_min_n) and np.all(u <= vehicle.thrust_max_n)
        t += 0.005
        u = nmpc.update(t, x, params)
    bad = x.copy()
    bad[2] = np.nan
    u = nmpc.update(t + 0.005, bad, params)
    assert nmpc.last.unsolved and nmpc.last.status == "state not finite"
    assert "NMPC at t=" in caplog.text  # the fallback episode is logged (once)
    np.testing.assert_allclose(u, vehicle.hover_thrust_n)  # no plan was ever accepted: the thrust reference


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", ["U first", "U last", "X middle", "L last"])
def test_a_solution_not_finite_anywhere_is_refused_by_the_solver(nmpc_build, vehicle, controller_config, solver_config, bad,
                                                                  where):
    # an odd number of stages: X and L have an odd length (49 x 13), so the last element is the check's odd one
    nmpc = NmpcController(nmpc_build, vehicle, controller_config, dataclasses.replace(solver_config, grid_points=49))
    nmpc.set_cycle_budget(0.0)
    params = NmpcParameters.hover(vehicle, controller_config)
    nmpc.reset(0.0, model.hover_state(), params)
    nmpc.update(0.005, model.hover_state(), params)
    u, x, lmd = (np.array(a) for a in nmpc._c.solution())
    array, index = {"U first": (u, 0), "U last": (u, -1), "X middle": (x, x.size // 2), "L last": (lmd, -1)}[where]
    array.flat[index] = bad
    nmpc._c.set_solution(u, x, lmd)
    assert nmpc._c.update(0.01, model.hover_state(), params.vector) == -1  # FTC_NONFINITE: C checked every element
    array.flat[index] = 1.0  # the same solution with that element finite is taken
    nmpc._c.set_solution(u, x, lmd)
    assert nmpc._c.update(0.01, model.hover_state(), params.vector) != -1


def test_parameter_changes_do_not_rebuild_and_are_validated(nmpc, vehicle, controller_config):
    params = NmpcParameters.hover(vehicle, controller_config)
    x = model.hover_state()
    nmpc.reset(0.0, x, params)
    library = nmpc.build_info.library
    u = nmpc.update(0.005, x, params.replace(effectiveness=(0.6, 1, 1, 1), rate_penalty_gain=0.0))
    assert np.all(np.isfinite(u)) and nmpc.build_info.library == library
    with pytest.raises(ValueError, match="effectiveness"):
        params.replace(effectiveness=(1, 1, 1))
    with pytest.raises(ValueError, match="thrust_ref_n"):
        params.replace(thrust_ref_n=(1, 1, np.nan, 1))
    with pytest.raises(ValueError, match="effectiveness"):
        params.replace(effectiveness=(1, -0.1, 1, 1))
    params = params.replace(effectiveness=(0.6, 1, 0.1, 1), rate_ref_radps=(0.1, 0.2, -3.5), tilt_ref=0.01, thrust_ref_n=(5, 3, 10, 1))
    assert params.vector.shape == (PARAMETER_SIZE,)
    for name, sl in PARAMETER_LAYOUT.items():
        np.testing.assert_array_equal(params.vector[sl], np.atleast_1d(getattr(params, name)))


def test_cache_hit_does_not_rebuild_and_a_changed_weight_does(tmp_path, vehicle, controller_config):
    first = build_solver_library(vehicle, controller_config, cache_root=tmp_path)
    again = build_solver_library(vehicle, controller_config, cache_root=tmp_path)
    assert first.compiled and not again.compiled
    assert again.library == first.library and again.manifest["hash"] == first.manifest["hash"]
    mtime = first.library.stat().st_mtime_ns
    weights = dataclasses.replace(controller_config.weights, tilt=controller_config.weights.tilt * 2)
    changed = build_solver_library(vehicle, dataclasses.replace(controller_config, weights=weights), cache_root=tmp_path)
    assert changed.compiled and changed.library != first.library
    assert first.library.stat().st_mtime_ns == mtime  # the old entry is untouched
    for key in ("casadi_version", "generator_version", "compiler", "flags", "sources_sha256"):
        assert key in first.manifest


def test_missing_compiler_gives_one_clear_error(tmp_path, monkeypatch, vehicle, controller_config):
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(CompilerNotFoundError, match="C compiler"):
        build_solver_library(vehicle, controller_config, cache_root=tmp_path)


def test_position_reference_enters_as_a_critically_damped_filter(nmpc, vehicle, controller_config, solver_config):
    """r(t) = p + (r0 - p)(1 + w t) e^{-w t} from a start at rest 0.2 m from the command."""
    params = NmpcParameters.hover(vehicle, controller_config)
    x = model.hover_state((0.2, -0.1, 0.3))
    nmpc.reset(0.0, x, params)
    w = solver_config.reference_bandwidth_radps
    rows = nmpc._shaper.rows
    np.testing.assert_allclose(rows[0, 4:7], x[0:3], atol=1e-15)  # stage 0 at the measured position
    for t in np.arange(1, 201) * 0.005:
        nmpc._shaper.advance(t, params.vector, 0.1)
    expected = x[0:3] * (1 + w * 1.0) * np.exp(-w * 1.0)
    np.testing.assert_allclose(nmpc._shaper.position_ref_m, expected, rtol=1e-12)
    np.testing.assert_allclose(nmpc._shaper.velocity_ref_mps, -x[0:3] * w**2 * 1.0 * np.exp(-w * 1.0), rtol=1e-12)
    # the stage rows are the filter's future over the horizon, consistent with each other
    tau = 0.1 * np.arange(nmpc.grid_points + 1) / nmpc.grid_points
    pos = x[0:3] * ((1 + w * (1.0 + tau)) * np.exp(-w * (1.0 + tau)))[:, None]
    np.testing.assert_allclose(rows[:, 4:7], pos, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="reference_trajectory"):
        nmpc.update(1.005, x, params, reference_trajectory=np.zeros((3, 6)))


@pytest.mark.parametrize("shooting, dummy", [("multiple", "continued"), ("single", "eliminated"), ("single", "continued")])
def test_other_solver_forms_hold_hover_with_a_fault(nmpc_build, vehicle, controller_config, solver_config, shooting, dummy):
    cfg = dataclasses.replace(solver_config, shooting=shooting, dummy_inputs=dummy)
    ctrl = NmpcController(nmpc_build, vehicle, controller_config, cfg)
    params = NmpcParameters.hover(vehicle, controller_config).replace(effectiveness=(0.6, 1.0, 1.0, 1.0))
    from sim.plant import Fault

    x0 = model.hover_state()
    plant_faults = (Fault(0.0, 1, 0.6),)
    from sim.plant import Plant

    plant = Plant(vehicle, faults=plant_faults)
    plant.reset(0.0, x0)
    u = ctrl.reset(0.0, plant.state, params)
    for _ in range(300):
        plant.step(u, 0.005)
        u = ctrl.update(plant.time_s, plant.state, params)
    assert np.linalg.norm(plant.state[0:3]) < 5e-3
    assert ctrl.last.residual < 1e-2 and not ctrl.last.unsolved


def test_time_going_backwards_and_long_gaps_are_handled(nmpc, vehicle, controller_config):
    params = NmpcParameters.hover(vehicle, controller_config)
    x = model.hover_state()
    nmpc.reset(1.0, x, params)
    nmpc.update(1.005, x, params)
    u = nmpc.update(1.0, x, params)  # earlier than the previous update
    assert nmpc.last.unsolved and nmpc.last.status == "time went backwards"
    np.testing.assert_allclose(u, vehicle.hover_thrust_n, rtol=1e-4)  # the last accepted plan, at hover
    u = nmpc.update(2.0, x, params)  # 1 s gap > max_update_gap_s: fresh start at (t, x)
    assert nmpc.last.status.startswith("update after a long gap") and not nmpc.last.unsolved
    assert nmpc.last.horizon_s == pytest.approx(nmpc.solver.horizon_initial_s)
    assert np.all(np.isfinite(u))


def _expected_horizon(solver, elapsed_s, growth_per_s):
    return solver.horizon_initial_s + (solver.horizon_final_s - solver.horizon_initial_s) * (1 - math.exp(-growth_per_s * elapsed_s))


def test_the_horizon_grows_back_faster_after_a_restart_in_flight_than_after_an_engagement(nmpc, vehicle, controller_config):
    """An engagement grows the horizon at the paper's alpha (Table III); a restart in flight (a resumed
    reset, a long gap) at horizon_regrowth_per_s, in the C solver and in the Python reference rows alike."""
    solver = nmpc.solver
    assert solver.regrowth_per_s > 2 * solver.horizon_growth_per_s
    params = NmpcParameters.hover(vehicle, controller_config)
    x = model.hover_state()
    cases = [("engagement", lambda t: nmpc.reset(t, x, params), solver.horizon_growth_per_s),
             ("resumed reset", lambda t: nmpc.reset(t, x, params, resumed=True), solver.regrowth_per_s),
             ("long gap", lambda t: nmpc.update(t, x, params), solver.regrowth_per_s)]
    nmpc.reset(0.0, x, params)
    for t0, (what, restart, growth) in zip((1.0, 2.0, 3.0), cases):
        restart(t0)
        assert nmpc.last.horizon_s == pytest.approx(solver.horizon_initial_s), what
        for k in range(1, 41):  # 0.2 s of updates
            nmpc.update(t0 + 0.005 * k, x, params)
        expected = _expected_horizon(solver, 0.2, growth)
        assert nmpc.last.horizon_s == pytest.approx(expected, rel=1e-9), what
        assert nmpc.horizon_s(t0 + 0.2) == pytest.approx(expected, rel=1e-9), what
    assert _expected_horizon(solver, 0.3, solver.regrowth_per_s) > 0.95 * solver.horizon_final_s


def test_a_spent_cycle_budget_sends_the_plan_and_keeps_the_work(vehicle, controller_config):
    """A budget of a tenth of what a re-initialisation needs here: the updates stop early,
    the command is the last accepted solution's plan, and the partial work carries over from
    update to update until a solution is accepted."""
    import time

    nmpc = NmpcController.build(vehicle, controller_config)
    params = NmpcParameters.hover(vehicle, controller_config)
    x = model.hover_state()
    x_off = x.copy()
    x_off[6:9] = (0.5, -0.5, 0.2)  # a start Newton needs ~100 GMRES iterations for
    nmpc.set_cycle_budget(0.0)
    needed_s = math.inf
    for _ in range(3):  # the fastest of three: this machine may be loaded
        start = time.perf_counter()
        nmpc.reset(0.0, x_off, params)
        needed_s = min(needed_s, time.perf_counter() - start)
        assert not nmpc.last.unsolved

    nmpc.reset(0.0, x, params)
    planned = nmpc.update(0.005, x, params)
    assert not nmpc.last.unsolved
    nmpc.set_cycle_budget(needed_s / 10)
    u, t, cut = nmpc.reset(0.01, x_off, params), 0.01, 0
    while nmpc.last.unsolved and t < 1.0:
        cut += 1
        assert nmpc.last.budget_spent and nmpc.last.status.startswith("cycle budget spent")
        np.testing.assert_allclose(u, planned, rtol=1e-3)  # the hover solution accepted at 0.005 s, planned ahead
        t += 0.005
        u = nmpc.update(t, x_off, params)
    assert cut >= 1 and nmpc.budget_count >= cut and nmpc.unsolved_count == cut
    assert not nmpc.last.unsolved, "the work of the cut updates must add up to an accepted solution"


@pytest.mark.realtime  # a 3 ms wall-clock budget: what fits in it depends on what else the machine runs
def test_one_preempted_newton_iteration_does_not_forbid_newton_for_good(vehicle, controller_config):
    """The budget's duration estimates are learned from the work they let run. The process is
    stopped (SIGSTOP, as a preemption would) for 30 ms in the middle of a re-initialisation, so
    one Newton iteration lasts that long; under a 3 ms budget the next re-initialisations refuse
    Newton. The estimate must come down from refusals alone, or Newton never runs again."""
    import os
    import subprocess
    import sys

    nmpc = NmpcController.build(vehicle, controller_config)
    params = NmpcParameters.hover(vehicle, controller_config)
    hard = model.hover_state()
    hard[6:9] = (20.0, 20.0, 20.0)  # Newton-GMRES iterates here for about 10 ms, none converges
    start = model.hover_state()
    start[6:9] = (0.5, -0.5, 0.2)  # converges in about 1.6 ms of Newton-GMRES
    for _attempt in range(5):  # until the stop lands inside a Newton iteration (not in Python, between calls)
        nmpc.set_cycle_budget(10.0)  # finite: the durations are learned, and nothing is cut
        stopper = subprocess.Popen([sys.executable, "-c", (
            "import os, signal, sys, time; pid = int(sys.argv[1]); time.sleep(0.05); "
            "os.kill(pid, signal.SIGSTOP); time.sleep(0.03); os.kill(pid, signal.SIGCONT)"), str(os.getpid())])
        while stopper.poll() is None:  # re-initialisations back to back, so that the stop lands inside one
            nmpc.reset(0.0, hard, params)
        nmpc.set_cycle_budget(0.003)
        nmpc.reset(0.0, start, params)
        if nmpc.last.gmres_iterations == 0:
            break
    assert nmpc.last.gmres_iterations == 0, "the 30 ms stop never lasted longer than the 3 ms budget's reserve"
    runs = [0]
    for _ in range(60):
        nmpc.reset(0.0, start, params)
        runs.append(nmpc.last.gmres_iterations)
    first = next((k for k, n in enumerate(runs) if n > 0), None)
    assert first is not None and first <= 40, f"Newton never ran again under the budget: GMRES iterations {runs}"
    assert not nmpc.last.unsolved


def _closed_loop(ctrl, vehicle, controller_config):
    """benchmarks/nmpc.py's closed loop: 3 s of hover, rotor 1 losing 40 % at 1 s, the NMPC told
    the truth; per-update GMRES iterations, unsolved flags and positions."""
    from sim.plant import Fault, Plant

    hover = NmpcParameters.hover(vehicle, controller_config)
    faulty = hover.replace(effectiveness=(0.6, 1.0, 1.0, 1.0))
    plant = Plant(vehicle, rate_hz=1000.0, faults=(Fault(1.0, 1, 0.6),))
    plant.reset(0.0, model.hover_state())
    u = ctrl.reset(0.0, plant.state, hover)
    iterations, unsolved, positions = [], [], []
    for _ in range(600):
        plant.step(u, 0.005)
        u = ctrl.update(plant.time_s, plant.state, faulty if plant.time_s >= 1.0 - 1e-9 else hover)
        iterations.append(ctrl.last.gmres_iterations)
        unsolved.append(ctrl.last.unsolved)
        positions.append(plant.state[model.POSITION].copy())
    return np.array(iterations), np.array(unsolved), np.array(positions)


@pytest.mark.truth("regression", "the same closed loop with either preconditioner; iteration counts measured")
def test_the_riccati_preconditioner_solves_in_fewer_iterations_and_flies_the_same_loop(nmpc_build, vehicle, controller_config,
                                                                                     solver_config):
    """The Gauss-Newton (Riccati) preconditioner of cgmres.c: GMRES stops at the same tolerance in
    1-2 iterations instead of 5-19 (measured median 1 against 9), and the loop is the same one."""
    runs = {}
    for name in ("diagonal", "riccati"):
        ctrl = NmpcController(nmpc_build, vehicle, controller_config, dataclasses.replace(solver_config, preconditioner=name))
        runs[name] = _closed_loop(ctrl, vehicle, controller_config)
    (it_d, unsolved_d, pos_d), (it_r, unsolved_r, pos_r) = runs["diagonal"], runs["riccati"]
    assert not unsolved_d.any() and not unsolved_r.any()
    assert np.median(it_d) >= 5 and np.median(it_r) <= 2
    assert np.abs(pos_r - pos_d).max() < 1e-4  # m; both hold within 0.02 mm of the hover point


@pytest.mark.truth("regression", "a noisy hover in process; updates rejected counted")
def test_the_riccati_preconditioned_solves_keep_every_update_of_a_noisy_hover():
    """Each difference probe moves U by fd_step whatever the direction's length (cgmres.c apply_op).
    With the step fixed, GMRES's first product (the previous solution rate, ~500 long in this hover)
    and its preconditioned ones (~0.2) carried errors its residual estimate did not show: with the
    Riccati preconditioner 1e-3 true against 5e-6 estimated, and most updates rejected."""
    from companion.config import load_solver
    from companion.ftc import FaultTolerantController
    from sim.runner import run_scenario
    from sim.scenario import load_scenario

    scenario = dataclasses.replace(load_scenario("hover_healthy_noisy"), duration_s=1.0)
    solver = dataclasses.replace(load_solver(), preconditioner="riccati")
    ctrl = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, solver=solver, progress=False)
    infos = recorded_updates(ctrl)
    run = run_scenario(scenario, ctrl)
    assert not run.diverged and len(infos) == 200
    # no update rejected (a correction of an update above correction_residual is accepted, not a rejection:
    # one here, at 0.79 s, with the disturbance observer at 20 rad/s)
    assert not any(i.unsolved or i.recovery in ("corrector", "re-initialised") for i in infos)
    assert [i.recovery for i in infos].count("corrected") <= 2
    assert np.median([i.gmres_iterations for i in infos]) <= 6  # the diagonal: 17


def test_the_riccati_preconditioner_needs_the_eliminated_dummies(solver_config):
    from companion.config import ConfigError, SolverSettings, build

    fields = {**dataclasses.asdict(solver_config), "preconditioner": "riccati", "dummy_inputs": "continued"}
    with pytest.raises(ConfigError, match="preconditioner.*dummy_inputs: eliminated"):
        build(SolverSettings, fields, "solver.yaml")
