"""Offline optimal control of a fall with two adjacent rotors lost: what a thrust schedule on the two
remaining rotors could do if the controller knew the height of the ground.

Run: ``python benchmarks/no_equilibrium_ocp.py [--height 5] [--pair 13]``. Flies the scenario
(hover at HEIGHT m, ground at 0, rotors of PAIR lost at 1 s, sensor noise, the real diagnosis)
with the controller up to the moment it cuts the motors, takes the true state there, and
solves with IPOPT (casadi) the thrust schedule of the remaining pair over the rest of the fall
(RK4 multiple shooting of the shared model, 80 intervals, free final time; z(T) = ground):

* ``cut``: every rotor at u_min (what the controller does), simulated with the same model;
* ``slowest``: minimise the touchdown vertical speed subject to a touchdown tilt <= 0.7 rad;
* ``upright``: minimise the touchdown tilt, then (weighted 1e-3) the vertical speed.

Prints one row per case (touchdown vertical speed, horizontal speed, tilt, |body rate|) and,
last, one JSON object of the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math

import casadi as ca
import numpy as np

from companion import model
from companion.ftc import FaultTolerantController
from sim.runner import run_scenario
from sim.scenario import Fault, load_scenario

INTERVALS = 80
TILT_MAX_RAD = 0.7


def state_at_cut(height_m: float, pair: tuple[int, int]):
    scenario = load_scenario("no_equilibrium_front_pair")
    initial = scenario.initial_state.copy()
    initial[2] = height_m
    faults = tuple(Fault(1.0, r, 0.0) for r in pair)
    scenario = dataclasses.replace(scenario, initial_state=initial, faults=faults)
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    run = run_scenario(scenario, controller)
    k = int(np.searchsorted(run.time_s, controller.motors_cut_s))
    return scenario.plant_vehicle, run.state[k], run.touchdown, controller.motors_cut_s


def touchdown_figures(x):
    q = x[model.QUATERNION]
    return {
        "vertical_speed_mps": float(-x[5]),
        "horizontal_speed_mps": float(math.hypot(x[3], x[4])),
        "tilt_rad": float(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2))))),
        "body_rate_radps": float(np.linalg.norm(x[model.RATE])),
    }


def solve(vehicle, x0, m, objective: str, guess=None):
    opti = ca.Opti()
    n = INTERVALS
    xs = opti.variable(model.STATE_SIZE, n + 1)
    us = opti.variable(4, n)
    total = opti.variable()
    dt = total / n
    opti.subject_to(xs[:, 0] == x0)
    for k in range(n):
        opti.subject_to(xs[:, k + 1] == model.rk4_step(xs[:, k], us[:, k], m, dt, vehicle))
    opti.subject_to(opti.bounded(vehicle.thrust_min_n, ca.vec(us), vehicle.thrust_max_n))
    opti.subject_to(opti.bounded(0.05, total, 3.0))
    opti.subject_to(xs[2, n] == 0.0)
    opti.subject_to(xs[2, :] >= 0.0)
    q = xs[model.QUATERNION, n]
    tilt = q[1] ** 2 + q[2] ** 2  # (1 - cos tilt) / 2
    vz = xs[5, n]
    if objective == "slowest":
        opti.subject_to(tilt <= (1.0 - math.cos(TILT_MAX_RAD)) / 2.0)
        opti.minimize(vz**2)
    else:
        opti.minimize(tilt + 1e-3 * vz**2)
    fall = math.sqrt(2 * max(x0[2], 1e-3) / vehicle.gravity_mps2)
    opti.set_initial(total, fall)
    opti.set_initial(us, vehicle.thrust_min_n if guess is None else guess)
    t = np.linspace(0.0, fall, n + 1)
    xg = np.repeat(np.asarray(x0)[:, None], n + 1, axis=1)
    xg[2] = np.maximum(x0[2] + x0[5] * t - 0.5 * vehicle.gravity_mps2 * t**2, 0.0)
    xg[5] = x0[5] - vehicle.gravity_mps2 * t
    opti.set_initial(xs, xg)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": 3000, "tol": 1e-8})
    try:
        sol = opti.solve()
        return sol.value(xs), sol.value(us), float(sol.value(total)), "ok"
    except RuntimeError:
        return opti.debug.value(xs), opti.debug.value(us), float(opti.debug.value(total)), "failed"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=float, default=5.0)
    parser.add_argument("--pair", default="13", help="the two lost rotors, e.g. 13 (front), 24, 14, 23")
    args = parser.parse_args(argv)
    logging.disable(logging.WARNING)
    pair = (int(args.pair[0]), int(args.pair[1]))
    vehicle, x0, flown, cut_s = state_at_cut(args.height, pair)
    m = np.ones(4)
    m[[pair[0] - 1, pair[1] - 1]] = 0.0
    print(
        f"fall from {args.height} m, rotors {pair} lost at 1 s; motors cut at {cut_s:.3f} s at z = {x0[2]:.3f} m, "
        f"v_z = {x0[5]:.2f} m/s, |body rate| = {np.linalg.norm(x0[model.RATE]):.2f} rad/s"
    )
    out = {"height_m": args.height, "pair": list(pair), "cut_time_s": cut_s, "flown_cut": flown}
    rows = [("flown: the controller, motors cut (plant)", flown, "")]
    # the cut simulated with the same model: every rotor at u_min to the ground
    x, dt = np.asarray(x0, float), 1e-3
    while x[2] > 0.0:
        x = np.asarray(model.rk4_step(x, np.full(4, vehicle.thrust_min_n), m, dt, vehicle), dtype=float).ravel()
    rows.append(("cut (model, RK4)", touchdown_figures(x), ""))
    for objective in ("slowest", "upright"):
        xs, us, total, status = solve(vehicle, x0, m, objective)
        fig = touchdown_figures(np.asarray(xs)[:, -1])
        fig["fall_s"] = total
        out[objective] = {**fig, "status": status}
        rows.append((f"{objective} (IPOPT, knows the ground)", fig, status))
    print(f"{'case':<46} {'v_z (m/s)':>9} {'v_h (m/s)':>9} {'tilt (rad)':>10} {'|w| (rad/s)':>11}")
    for name, fig, status in rows:
        print(
            f"{name:<46} {fig['vertical_speed_mps']:>9.2f} {fig['horizontal_speed_mps']:>9.2f} {fig['tilt_rad']:>10.2f} "
            f"{fig['body_rate_radps']:>11.2f} {status}"
        )
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
