"""Compiled C/GMRES NMPC: timing, and closed-loop demonstrations.

    python benchmarks/nmpc.py               # per-update timing table; last line JSON
    python benchmarks/nmpc.py --offsets     # convergence to hover from initial offsets
    python benchmarks/nmpc.py --scenario    # the paper's Fig. 4 fault schedule, 20 s

Timing: a closed-loop hover of 3 s with the plant of ``sim.plant`` (RK4 at 1 kHz, thrust
clipped to [u_min, u_max]); rotor 1 loses 40 % at t = 1 s and the NMPC is given the true
m_hat from then on. Every ``update`` call is timed (Python wrapper included). The same
run is repeated with another number of continuation steps per update (5 x 1 ms).

Baseline, measured in the same run on the same updates: the same algorithm written in
Python over uncompiled casadi functions (casadi's SX virtual machine). From the compiled
solver's solution at four points of the flight (0.5 s, at the fault, 1.5 s, 2.5 s) both
take the same five updates (same states, same parameters, same starting solution); both
are timed on those 20 updates and their thrusts must agree. The reference C++ figures
(AutoGenU) are quoted from its authors' measurement, not measured here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import tempfile
import time
from pathlib import Path

# numpy's BLAS threads would spin on the cores the timed solver runs on (run as a script; imported, as by
# nmpc_equal_work.py and the tests, it leaves the environment of the importer's later processes alone)
if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import casadi as ca
import numpy as np

from companion import model
from companion.config import load_controller, load_solver, load_vehicle
from companion.nmpc import NmpcController, NmpcParameters
from companion.nmpc.codegen import build_solver_library
from companion.nmpc.problem import PARAMETER_SIZE, build_problem
from firmware_bridge.rotations import quaternion_from_euler
from sim.plant import Fault, Plant

PERIOD_S = 0.005
# quoted, not measured here: reference C++ (AutoGenU), median per update, -O3
QUOTED_AUTOGENU_MS_US = 120.0  # multiple shooting
QUOTED_AUTOGENU_SS_US = 156.0  # single shooting
BASELINE_STARTS_S = (0.5, 1.0, 1.5, 2.5)  # where the two solvers take the same updates (the fault is at 1.0 s)
BASELINE_UPDATES = 5  # consecutive updates from each start


# --------------------------------------------------------------------------- baseline
class CasadiPythonCgmres:
    """The compiled solver's algorithm (condensed multiple shooting, (u', mu) eliminated)
    in Python, with the horizon recursions as uncompiled casadi SX functions."""

    def __init__(self, vehicle, controller, solver):
        prob = build_problem(vehicle, controller)
        n = solver.grid_points
        self.n, self.s = n, solver
        ubar = 0.5 * (vehicle.thrust_max_n + vehicle.thrust_min_n)
        half = 0.5 * (vehicle.thrust_max_n - vehicle.thrust_min_n)
        rd = controller.weights.dummy
        self.ubar, self.half = ubar, half
        self.r_dummy = np.tile(rd, n)
        self.r_thrust = np.tile(controller.weights.thrust, n)
        T = ca.SX.sym("T")
        x0 = ca.SX.sym("x0", 13)
        uu = ca.SX.sym("u", 4 * n)
        P = ca.SX.sym("P", PARAMETER_SIZE * (n + 1))
        rx = ca.SX.sym("rx", 13 * n)
        rl = ca.SX.sym("rl", 13 * n)
        Xs = ca.SX.sym("X", 13 * n)
        Ls = ca.SX.sym("L", 13 * n)

        def stage_v(i):
            u = uu[4 * i : 4 * i + 4]
            ud = ca.sqrt(half**2 - (u - ubar) ** 2)
            mu = ca.vertcat(*[rd[j] / (2 * ud[j]) for j in range(4)])
            return ca.vertcat(u, ud, mu)

        def prm(i):
            return P[PARAMETER_SIZE * i : PARAMETER_SIZE * (i + 1)]

        dtau = T / n
        # rollout with target residuals
        xs, X = [x0], []
        for i in range(n):
            xn = xs[i] + dtau * prob.f(xs[i], stage_v(i), prm(i)) - rx[13 * i : 13 * i + 13]
            xs.append(xn)
            X.append(xn)
        L = [None] * n
        L[n - 1] = prob.phix(X[n - 1], prm(n)) - rl[13 * (n - 1) :]
        fu = [None] * n
        for i in range(n - 1, -1, -1):
            hx, hv = prob.hxu(xs[i], stage_v(i), L[i], prm(i))
            fu[i] = hv[0:4]
            if i > 0:
                L[i - 1] = L[i] + dtau * hx - rl[13 * (i - 1) : 13 * i]
        self.roll = ca.Function("roll", [T, x0, uu, P, rx, rl], [ca.vertcat(*fu), ca.vertcat(*X), ca.vertcat(*L)])
        # residual at given X, L
        xs2 = [x0] + [Xs[13 * i : 13 * i + 13] for i in range(n)]
        Li = [Ls[13 * i : 13 * i + 13] for i in range(n)]
        fu2, fx2, fl2 = [], [], [None] * n
        for i in range(n):
            v = stage_v(i)
            fx2.append(xs2[i] + dtau * prob.f(xs2[i], v, prm(i)) - xs2[i + 1])
            hx, hv = prob.hxu(xs2[i], v, Li[i], prm(i))
            fu2.append(hv[0:4])
            if i > 0:
                fl2[i - 1] = Li[i] + dtau * hx - Li[i - 1]
        fl2[n - 1] = prob.phix(xs2[n], prm(n)) - Li[n - 1]
        self.resid = ca.Function("resid", [T, x0, uu, Xs, Ls, P], [ca.vertcat(*fu2), ca.vertcat(*fx2), ca.vertcat(*fl2)])

    def load(self, ctrl: NmpcController, t_prev, x_prev):
        """Copy the compiled controller's solution after its update at (t_prev, x_prev)."""
        U, X, L = ctrl.solution()
        self.u = U[:, 0:4].ravel().copy()
        self.X, self.L = X.ravel().copy(), L.ravel().copy()
        self.udot = ctrl._c.solution_rate().ravel().copy()
        self.t_prev, self.x_prev = t_prev, np.array(x_prev, dtype=float)
        self.P0 = ctrl._shaper.rows.ravel().copy()
        self.t0 = ctrl._t0

    def _T(self, t):
        s = self.s
        return s.horizon_initial_s + (s.horizon_final_s - s.horizon_initial_s) * (1 - math.exp(-s.horizon_growth_per_s * max(0.0, t - self.t0)))

    def _gmres(self, op, b, x, minv):
        """GMRES right-preconditioned by diag(minv), as in cgmres.c."""
        kmax = self.s.gmres_max_iterations
        r = b - op(x)
        bn, beta = np.linalg.norm(b), np.linalg.norm(r)
        if not beta > self.s.gmres_absolute_tolerance:
            return x
        V = np.zeros((kmax + 1, b.size))
        H = np.zeros((kmax + 1, kmax))
        V[0] = r / beta
        k_done = 0
        for k in range(kmax):
            w = op(minv * V[k])
            for j in range(k + 1):
                H[j, k] = w @ V[j]
                w -= H[j, k] * V[j]
            H[k + 1, k] = np.linalg.norm(w)
            k_done = k + 1
            if H[k + 1, k] > 0:
                V[k + 1] = w / H[k + 1, k]
            e1 = np.zeros(k + 2)
            e1[0] = beta
            y, *_ = np.linalg.lstsq(H[: k + 2, : k + 1], e1, rcond=None)
            res = np.linalg.norm(H[: k + 2, : k + 1] @ y - e1)
            if res <= self.s.gmres_tolerance * bn or res <= self.s.gmres_absolute_tolerance or H[k + 1, k] == 0:
                break
        return x + minv * (V[:k_done].T @ y)

    def update(self, t, x, rows):
        s, h, zeta = self.s, self.s.finite_difference_step, self.s.stabilization_per_s
        P1 = rows.ravel()
        el = t - self.t_prev
        steps = s.steps_per_period
        dt = el / steps
        xdot = (x - self.x_prev) / el
        for k in range(steps):
            wa = k / steps
            wb = wa + h / el
            xs = self.x_prev + wa * (x - self.x_prev)
            pa, pb = self.P0 + wa * (P1 - self.P0), self.P0 + wb * (P1 - self.P0)
            tau = self.t_prev + k * dt
            T, Th = self._T(tau), self._T(tau + h)
            fu, fx, fl = (np.asarray(a).ravel() for a in self.resid(T, xs, self.u, self.X, self.L, pa))
            rx, rl = (1 - h * zeta) * fx, (1 - h * zeta) * fl
            x1 = xs + h * xdot
            fu1 = np.asarray(self.roll(Th, x1, self.u, pb, rx, rl)[0]).ravel()
            b = ((1 - h * zeta) * fu - fu1) / h

            def op(v):
                return (np.asarray(self.roll(Th, x1, self.u + h * v, pb, rx, rl)[0]).ravel() - fu1) / h

            ud = np.sqrt(self.half**2 - (self.u - self.ubar) ** 2)
            minv = 1.0 / (2.0 * self.r_thrust + self.r_dummy * self.half**2 / ud**3)
            self.udot = self._gmres(op, b, self.udot, minv)
            _, xr, lr = (np.asarray(a).ravel() for a in self.roll(Th, x1, self.u + h * self.udot, pb, rx, rl))
            self.X += dt * (xr - self.X) / h
            self.L += dt * (lr - self.L) / h
            self.u += dt * self.udot
        self.t_prev, self.x_prev, self.P0 = t, x.copy(), P1.copy()
        return np.clip(self.u[0:4], VEHICLE.thrust_min_n, VEHICLE.thrust_max_n)


VEHICLE = load_vehicle()


# --------------------------------------------------------------------------- runs
def fly(ctrl, x0, duration_s, params_at, faults=(), on_update=None):
    """Closed loop with ``sim.plant.Plant``; returns per-update arrays."""
    return fly_together({"": ctrl}, x0, duration_s, params_at, faults, on_update)[""]


def fly_together(ctrls: dict, x0, duration_s, params_at, faults=(), on_update=None) -> dict:
    """The closed loop of :func:`fly` flown by each of ``ctrls`` (name -> controller), each on its own
    plant, in lockstep: every period each controller takes its update in turn, the order alternating.
    Their timings are then taken microseconds apart, so a machine whose speed swings (other tenants,
    frequency scaling) slows them alike. Returns name -> the per-update arrays of :func:`fly`."""
    n = int(round(duration_s / PERIOD_S))
    flights = {}
    for name, ctrl in ctrls.items():
        plant = Plant(ctrl.vehicle, rate_hz=1000.0, faults=faults)
        plant.reset(0.0, x0)
        out = {k: np.zeros(n) for k in ("t", "us", "residual", "constraint", "gmres", "unsolved")}
        out["x"] = np.zeros((n, 13))
        out["u"] = np.zeros((n, 4))
        flights[name] = (ctrl, plant, out, [ctrl.reset(0.0, plant.state, params_at(0.0))])
    flying = list(ctrls)
    for k in range(n):
        for name in flying[:] if k % 2 == 0 else flying[::-1]:
            ctrl, plant, out, u = flights[name]
            plant.step(u[0], PERIOD_S)
            t, x = plant.time_s, plant.state
            p = params_at(t)
            start = time.perf_counter_ns()
            u[0] = ctrl.update(t, x, p)
            out["us"][k] = (time.perf_counter_ns() - start) / 1e3
            if on_update is not None:
                on_update(k, t, x, p)
            info = ctrl.last
            out["t"][k], out["x"][k], out["u"][k] = t, x, u[0]
            out["residual"][k], out["constraint"][k] = info.residual, info.constraint
            out["gmres"][k], out["unsolved"][k] = info.gmres_iterations, info.unsolved
            if not np.all(np.isfinite(x)) or np.abs(x[0:3]).max() > 5.0:
                for key in out:
                    out[key] = out[key][: k + 1]
                out["diverged_at_s"] = t
                flying.remove(name)
        if not flying:
            break
    return {name: out for name, (_, _, out, _) in flights.items()}


def _stats(us):
    return float(np.median(us)), float(np.percentile(us, 99)), float(np.max(us))


def run_benchmark():
    vehicle, controller, solver = VEHICLE, load_controller(), load_solver()
    with tempfile.TemporaryDirectory() as tmp:
        first = build_solver_library(vehicle, controller, cache_root=Path(tmp))
        cached = build_solver_library(vehicle, controller, cache_root=Path(tmp))
    build = build_solver_library(vehicle, controller)
    hover = NmpcParameters.hover(vehicle, controller)
    faulty = hover.replace(effectiveness=(0.6, 1.0, 1.0, 1.0))
    faults = (Fault(1.0, 1, 0.6),)

    def params_at(t):
        return faulty if t >= 1.0 - 1e-9 else hover

    x0 = model.hover_state()
    runs = {}
    other = 5 if solver.steps_per_period != 5 else 1
    for label, steps in (("default", solver.steps_per_period), (f"{other}_steps", other)):
        cfg = dataclasses.replace(solver, steps_per_period=steps)
        ctrl = NmpcController(build, vehicle, controller, cfg)
        fly(ctrl, x0, 0.3, params_at)  # warm-up (page faults, caches)
        runs[label] = (cfg, fly(ctrl, x0, 3.0, params_at, faults))

    # uncompiled casadi, same algorithm, and the compiled solver on the same updates
    cfg, log = runs["default"]
    ref = CasadiPythonCgmres(vehicle, controller, cfg)
    ctrl = NmpcController(build, vehicle, controller, cfg)
    py_us, same_c_us, agree = [], [], []
    for start_s in BASELINE_STARTS_S:
        k0 = int(round(start_s / PERIOD_S))

        def grab(k, t, x, p, k0=k0):
            if k == k0 - 1:
                ref.load(ctrl, t, x)

        fly(ctrl, x0, start_s, params_at, faults, on_update=grab)
        for j in range(BASELINE_UPDATES):
            t, x = log["t"][k0 + j], log["x"][k0 + j]
            p = params_at(t)
            start = time.perf_counter_ns()
            u_c = ctrl.update(t, x, p)
            same_c_us.append((time.perf_counter_ns() - start) / 1e3)
            rows = ctrl._shaper.rows.copy()
            start = time.perf_counter_ns()
            u_py = ref.update(t, x, rows)
            py_us.append((time.perf_counter_ns() - start) / 1e3)
            agree.append(float(np.abs(u_py - u_c).max()))

    table = []
    figures = {}
    for label, (cfg, out) in runs.items():
        med, p99, mx = _stats(out["us"])
        steps = cfg.steps_per_period
        table.append((label, steps, med, p99, mx, med / steps, float(np.median(out["gmres"])), float(out["residual"][-1])))
        prefix = "update" if label == "default" else f"{label}_update"
        figures.update({f"{prefix}_median_us": med, f"{prefix}_p99_us": p99, f"{prefix}_max_us": mx})
        if label == "default":
            figures["step_median_us"] = med / steps
            figures["steps_per_update"] = steps
            figures["gmres_iterations_per_update_median"] = float(np.median(out["gmres"]))
            figures["final_residual"] = float(out["residual"][-1])
            figures["max_position_error_m"] = float(np.abs(out["x"][:, 0:3]).max())
    py_med, same_med = float(np.median(py_us)), float(np.median(same_c_us))
    figures["same_updates_count"] = len(py_us)
    figures["same_updates_compiled_median_us"] = same_med
    figures["same_updates_casadi_python_median_us"] = py_med
    figures["ratio_casadi_python_over_compiled_same_updates"] = py_med / same_med
    figures["same_updates_max_thrust_difference_n"] = max(agree)
    figures["first_compile_s"] = round(first.seconds, 3)
    figures["cached_load_s"] = round(cached.seconds, 4)
    figures["cache_hit"] = not cached.compiled
    figures["quoted_reference_cpp_multiple_shooting_update_median_us"] = QUOTED_AUTOGENU_MS_US
    figures["quoted_reference_cpp_single_shooting_update_median_us"] = QUOTED_AUTOGENU_SS_US
    figures["ratio_update_median_over_quoted_reference_cpp_multiple_shooting"] = figures["update_median_us"] / QUOTED_AUTOGENU_MS_US

    print("C/GMRES NMPC, closed-loop hover 3 s with a 40 % loss of rotor 1 at 1 s (N = 50, k_max = 20, 5 ms period)")
    print(f"{'variant':<10} {'steps':>5} {'median us':>10} {'p99 us':>9} {'max us':>9} {'per step us':>12} {'GMRES it':>9} {'final ||F||':>12}")
    for label, steps, med, p99, mx, per, it, res in table:
        print(f"{label:<10} {steps:>5} {med:>10.1f} {p99:>9.1f} {mx:>9.1f} {per:>12.1f} {it:>9.0f} {res:>12.2e}")
    print(f"same {len(py_us)} updates ({BASELINE_UPDATES} from each of {', '.join(f'{s:g}' for s in BASELINE_STARTS_S)} s), "
          f"median per update: compiled {same_med:.0f} us, uncompiled casadi + Python (same algorithm) {py_med:.0f} us "
          f"({py_med / same_med:.0f}x); max thrust difference {max(agree):.2e} N")
    print(f"first compile {first.seconds:.2f} s; cached load {cached.seconds * 1e3:.1f} ms")
    print(f"quoted, not measured here: reference C++ (AutoGenU) median per update, 1 step: {QUOTED_AUTOGENU_MS_US:.0f} us "
          f"(multiple shooting), {QUOTED_AUTOGENU_SS_US:.0f} us (single shooting)")
    print(json.dumps(figures))


def run_offsets(duration_s=3.0, solver=None):
    vehicle, controller, solver = VEHICLE, load_controller(), solver or load_solver()
    ctrl = NmpcController.build(vehicle, controller, solver)
    hover = NmpcParameters.hover(vehicle, controller)
    cases = [
        ("exact hover", 0.0, (0.0, 0.0, 0.0)),
        ("5 cm / 0.1 rad roll, pitch, yaw", 0.05, (0.1, 0.1, 0.1)),
        ("20 cm / 0.3 rad roll, 0.3 rad yaw", 0.2, (0.3, 0.0, 0.3)),
        ("20 cm / 0.3 rad pitch, 0.3 rad yaw", 0.2, (0.0, 0.3, 0.3)),
        ("20 cm / 0.2 rad roll, pitch, yaw", 0.2, (0.2, 0.2, 0.2)),
        ("20 cm / 0.3 rad roll, pitch, yaw", 0.2, (0.3, 0.3, 0.3)),
    ]
    figures = {}
    print(f"closed loop, plant saturating thrust, 5 ms period, {duration_s:.0f} s; offset on each position axis")
    print(f"{'start':<38} {'result':<10} {'final |pos| m':>14} {'max |w| rad/s':>14} {'final ||F||':>12} {'max ||F||':>10}")
    for name, dp, eul in cases:
        x0 = model.hover_state((dp, dp, dp))
        x0[9:13] = quaternion_from_euler(*eul)
        out = fly(ctrl, x0, duration_s, lambda t: hover)
        final = out["x"][-1]
        ok = "diverged_at_s" not in out and np.linalg.norm(final[0:3]) < 0.01 and out["residual"][-1] < 1e-2
        res = "converged" if ok else (f"lost {out['diverged_at_s']:.2f}s" if "diverged_at_s" in out else "not conv.")
        print(f"{name:<38} {res:<10} {np.linalg.norm(final[0:3]):>14.4f} {np.abs(out['x'][:, 6:9]).max():>14.2f} "
              f"{out['residual'][-1]:>12.2e} {out['residual'].max():>10.2e}")
        key = name.split(" ")[0] + "_" + "_".join(f"{a:.1f}" for a in eul)
        figures[f"{key}_converged"] = bool(ok)
        figures[f"{key}_final_position_error_m"] = float(np.linalg.norm(final[0:3]))
    print(json.dumps(figures))


def run_scenario(solver=None):
    """Fig. 4: rotor 1 loses 40 % at 3 s, rotor 3 loses 90 % at 10 s; NMPC told the truth."""
    vehicle, controller, solver = VEHICLE, load_controller(), solver or load_solver()
    ctrl = NmpcController.build(vehicle, controller, solver)
    faults = (Fault(3.0, 1, 0.6), Fault(10.0, 3, 0.1))
    m_at = {0.0: (1.0, 1.0, 1.0, 1.0), 3.0: (0.6, 1.0, 1.0, 1.0), 10.0: (0.6, 1.0, 0.1, 1.0)}
    hover = NmpcParameters.hover(vehicle, controller)
    try:
        from companion.equilibrium import solve_equilibrium
    except ImportError:
        solve_equilibrium = None
    variants = {"W/O DES": {}, "W/O DES&penalty": {}}
    if solve_equilibrium is not None:
        des = {}
        for t_fault, m in m_at.items():
            eq = solve_equilibrium(m, vehicle)
            des[t_fault] = hover.replace(
                effectiveness=m, rate_ref_radps=eq.rate_radps, thrust_ref_n=eq.thrust_n, tilt_ref=eq.tilt
            )
        variants = {"W/ DES": des, **variants}
    for t_fault, m in m_at.items():
        variants["W/O DES"][t_fault] = hover.replace(effectiveness=m)
        variants["W/O DES&penalty"][t_fault] = hover.replace(effectiveness=m, rate_penalty_gain=0.0)
    figures = {}
    print("Fig. 4 schedule: rotor 1 -> 0.6 at 3 s, rotor 3 -> 0.1 at 10 s; true m_hat given at the fault times; 20 s")
    print(f"{'control':<16} {'flies 20 s':<11} {'RMSE x mm':>9} {'y mm':>7} {'z mm':>7} {'max |pos| mm':>12} "
          f"{'max |w| rad/s':>13} {'final w3':>9} {'max ||F||':>10} {'unsolved':>9} {'median us':>9}")
    for label, sched in variants.items():
        def params_at(t, sched=sched):
            return sched[max(k for k in sched if k <= t + 1e-9)]

        out = fly(ctrl, model.hover_state(), 20.0, params_at, faults)
        flies = "diverged_at_s" not in out
        err = out["x"][:, 0:3]
        rmse = np.sqrt((err**2).mean(axis=0)) * 1e3
        wmax = float(np.abs(out["x"][:, 6:9]).max())
        flown = "yes" if flies else f"NO at {out['diverged_at_s']:.2f} s"
        print(f"{label:<16} {flown:<11} {rmse[0]:>9.2f} {rmse[1]:>7.2f} "
              f"{rmse[2]:>7.2f} {np.abs(err).max() * 1e3:>12.2f} {wmax:>13.2f} {out['x'][-1, 8]:>9.2f} "
              f"{out['residual'].max():>10.2e} {int(out['unsolved'].sum()):>9} {np.median(out['us']):>9.0f}")
        key = label.replace("/", "").replace("&", "_").replace(" ", "_").lower()
        figures.update({f"{key}_flies": flies, f"{key}_rmse_mm": rmse.tolist(), f"{key}_max_rate_radps": wmax})
    print(json.dumps(figures))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--offsets", action="store_true", help="closed-loop convergence from initial offsets")
    ap.add_argument("--scenario", action="store_true", help="the paper's Fig. 4 fault schedule")
    ap.add_argument("--duration", type=float, default=6.0, help="seconds of flight for --offsets")
    ap.add_argument("--solver", type=Path, help="NMPC solver YAML (default: the packaged Table III file)")
    args = ap.parse_args()
    solver = load_solver(args.solver) if args.solver else None
    if args.offsets:
        run_offsets(args.duration, solver)
    elif args.scenario:
        run_scenario(solver)
    else:
        run_benchmark()


if __name__ == "__main__":
    main()
