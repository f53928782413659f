"""How close the controller comes, after Fig. 4's second fault, to the least excursion any controller could fly.

    python benchmarks/fault_bound.py [--window 1.0] [--lag 0.03] [--delays 0,0.005,0.01,0.02]

The bound: an optimal-control problem on the fault-aware model (``companion.model``, the motor lag
``--lag`` s as the actuated state's rotor-speed lag), solved by IPOPT in casadi. From the
equilibrium flown before the second fault (rotor 1 at 0.6: the static hover, level, at rest), rotor 3
drops to 0.1 at t = 0 and the commands u(t) (held over 5 ms, within the thrust range) minimise the
peak of |position - the held position| over ``--window`` s, the body rates within the gyro's range.
The problem knows the fault at its onset (or, with ``--delays``, holds the pre-fault commands for that
long first: a diagnosis' delay) and asks nothing of the state at the window's end, so no causal
controller can fly less (a relaxation); IPOPT finds a local optimum, which is that bound only if it is
the global one, and the peak is taken at the samples: a bound measured, not proved. The complete loss
of a rotor has its own, :mod:`rotor_loss_bound`.

The baseline, measured in the same run: the proposed controller flying the same scenario in process
on the paper backend (``fig4``, noise-free, with the lag in plant and controller), its max |e| over the
same window after the second fault, as the acceptance figures measure it. The ratio is the controller's excursion
over the bound. The last line is one JSON object of the figures.

Measured with the earlier thrust lag (u - f) / tau (the current run: docs/results.md, ``fault-bound``; the controller
12.3 mm under the rotor-speed lag) (30 ms lag, 1 s window): 2.60 mm at the fault's onset, 5.85 / 11.3 / 30.8 mm with the commands
held 5 / 10 / 20 ms (one 200 Hz sample is the least a sampled controller needs to see the fault),
181 mm held 50 ms; the controller 16.8 mm, what a reaction of about 13 ms allows (25.7 mm, about
17 ms, while its horizon grew back at the paper's alpha after the fault's re-initialisation). So Fig. 4's
< 2 cm after the second fault is not forbidden by the lag: it needs the commands to answer within about
15 ms.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from companion import model
from companion.ftc import FaultTolerantController
from sim.runner import run_scenario
from sim.scenario import load_scenario

PERIOD_S = 0.005
BEFORE = np.array([0.6, 1.0, 1.0, 1.0])
AFTER = np.array([0.6, 1.0, 0.1, 1.0])
SECOND_FAULT_S = 10.0


def hover_thrusts(vehicle, effectiveness) -> np.ndarray:
    """The thrusts (N) that hold the level vehicle at rest with ``effectiveness``: Newton on the
    velocity and rate derivatives of eq. (10)."""
    x = model.hover_state((0.0, 0.0, 1.0))

    def residual(f):
        d = model.state_derivative(x, f, effectiveness, vehicle)
        return np.concatenate([d[model.VELOCITY], d[model.RATE]])

    f = np.full(4, vehicle.hover_thrust_n)
    for _ in range(20):
        jacobian = np.column_stack([(residual(f + 1e-7 * e) - residual(f)) / 1e-7 for e in np.eye(4)])
        f = f - np.linalg.lstsq(jacobian, residual(f), rcond=None)[0]
    if np.abs(residual(f)).max() > 1e-9 or f.min() < vehicle.thrust_min_n or f.max() > vehicle.thrust_max_n:
        raise RuntimeError(f"no static hover with effectiveness {effectiveness.tolist()} within the thrust range: {f}")
    return f


def least_peak_m(vehicle, window_s: float, delay_s: float = 0.0) -> dict:
    """The optimal-control bound (see the module docstring): the least peak |e| (m) and its solution's
    figures; for the first ``delay_s`` the commands stay the pre-fault hover's. ``vehicle`` must have
    a motor lag (the actuated state's thrusts)."""
    steps = int(round(window_s / PERIOD_S))
    held = int(round(delay_s / PERIOD_S))
    f0 = hover_thrusts(vehicle, BEFORE)
    x0 = np.concatenate([model.hover_state((0.0, 0.0, 1.0)), f0])
    opti = ca.Opti()
    x = opti.variable(x0.size, steps + 1)
    u = opti.variable(4, steps)
    peak2 = opti.variable()
    opti.subject_to(x[:, 0] == x0)
    for k in range(steps):
        opti.subject_to(x[:, k + 1] == model.actuated_rk4_step(x[:, k], u[:, k], AFTER, PERIOD_S, vehicle))
        if k < held:
            opti.subject_to(u[:, k] == f0)
        else:
            opti.subject_to(opti.bounded(vehicle.thrust_min_n, u[:, k], vehicle.thrust_max_n))
        opti.subject_to(opti.bounded(-vehicle.gyro_limit_radps, x[model.RATE, k + 1], vehicle.gyro_limit_radps))
        e = x[model.POSITION, k + 1] - x0[model.POSITION]
        opti.subject_to(ca.dot(e, e) <= peak2)
    opti.minimize(1e6 * peak2)  # in mm^2: well scaled for IPOPT's tolerance
    opti.set_initial(x, np.tile(x0, (steps + 1, 1)).T)
    opti.set_initial(u, np.tile(f0, (steps, 1)).T)
    opti.set_initial(peak2, 1e-4)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": 3000, "tol": 1e-10, "sb": "yes"})
    start = time.process_time()
    solution = opti.solve()
    return {
        "least_peak_m": float(np.sqrt(max(solution.value(peak2), 0.0))),
        "max_rate_radps": float(np.abs(solution.value(x)[model.RATE]).max()),
        "solve_cpu_s": time.process_time() - start,
        "hover_thrusts_before_n": f0.tolist(),
    }


def lagged_fig4(lag_s: float, folder: Path):
    """The paper's Fig. 4 scenario (noise-free) with the motors (plant and controller) lagging ``lag_s`` s."""
    text = load_scenario("fig4").path.read_text()
    if "motor_time_constant_s: 0.0," not in text:
        raise RuntimeError("fig4.yaml no longer sets motor_time_constant_s: 0.0 in its vehicle_overrides")
    path = folder / "fig4_lagged.yaml"
    path.write_text(text.replace("motor_time_constant_s: 0.0,", f"motor_time_constant_s: {lag_s!r},"))
    return load_scenario(path)


def controller_peak_m(lag_s: float, window_s: float) -> float:
    """The proposed controller's max |e| (m) over ``window_s`` after Fig. 4's second fault, the lag told."""
    with tempfile.TemporaryDirectory() as folder:
        scenario = lagged_fig4(lag_s, Path(folder))
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    run = run_scenario(scenario, controller)
    if run.diverged:
        raise RuntimeError("the controller's flight diverged")
    t = np.asarray(run.time_s)
    error = np.linalg.norm(np.asarray(run.state)[:, model.POSITION] - run.target_position_m, axis=1)
    after = (t >= SECOND_FAULT_S) & (t <= SECOND_FAULT_S + window_s)
    return float(error[after].max())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--window", type=float, default=1.0, help="the window after the fault, s (default 1)")
    parser.add_argument("--lag", type=float, default=0.03, help="the motors' first-order lag, s (> 0; default 0.03)")
    parser.add_argument("--delays", type=lambda text: [float(v) for v in text.split(",")], default=[0.0, 0.005, 0.01, 0.02],
                        help="comma-separated delays before the commands may answer the fault, s (default 0,0.005,0.01,0.02)")
    args = parser.parse_args(argv)
    if not args.lag > 0.0:
        # without a lag the thrusts answer the fault at once and the bound is 0 (IPOPT: 1e-12 m)
        parser.error(f"--lag must be > 0 s, got {args.lag}")
    with tempfile.TemporaryDirectory() as folder:
        vehicle = lagged_fig4(args.lag, Path(folder)).vehicle
    bounds = [least_peak_m(vehicle, args.window, d) for d in args.delays]
    flown = controller_peak_m(args.lag, args.window)
    print(f"Fig. 4's second fault (rotor 3 -> 0.1 beside rotor 1 at 0.6), motor lag {1e3 * args.lag:g} ms, "
          f"{args.window:g} s window")
    print(f"{'':44s} {'peak |e| (mm)':>14s}")
    for d, b in zip(args.delays, bounds):
        print(f"{f'least any controller flies, {1e3 * d:g} ms delay':44s} {1e3 * b['least_peak_m']:14.2f}"
              f"   (max |omega| {b['max_rate_radps']:.2f} rad/s, IPOPT {b['solve_cpu_s']:.0f} s CPU)")
    print(f"{'the proposed controller (baseline)':44s} {1e3 * flown:14.2f}   "
          + ", ".join(f"{flown / b['least_peak_m']:.1f} x the {1e3 * d:g} ms bound" for d, b in zip(args.delays, bounds)))
    print(json.dumps({"lag_s": args.lag, "window_s": args.window, "controller_peak_m": flown, "bounds": [
        {"delay_s": d, "least_peak_m": b["least_peak_m"], "max_rate_radps": b["max_rate_radps"],
         "solve_cpu_s": b["solve_cpu_s"], "controller_over_bound_ratio": flown / b["least_peak_m"]}
        for d, b in zip(args.delays, bounds)]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
