"""The acceptance flights on the independent plant: the baseline a disturbance observer is to beat.

    python benchmarks/independent_plant.py [--seeds 7 8 ...] [--jobs 2] [--controller-lag vehicle|plant]
        [--aero-scale X] [--wind N W U] [SCENARIO ...]

Default: the packaged ``rotorpy_*`` scenarios (``sim/scenarios/``), each on RotorPy's multirotor
with its aerodynamics on (the vehicle's coefficients), motors lagging their commands by 30 ms
that the controller is not told of (its vehicle keeps the paper's 0; ``--controller-lag plant``
tells it the plant's), IMU and estimate noise:

- ``rotorpy_fig4``: the Fig. 4 faults (rotor 1 -> 0.6 at 3 s, rotor 3 -> 0.1 at 10 s), still air;
- ``rotorpy_fig4_wind``: the same in a 2 m/s wind with 0.5 m/s gusts;
- ``rotorpy_rotor_loss_1`` .. ``_4``: each rotor lost at 3 s, the 2000 deg/s Clover, still air;
- ``rotorpy_hover_wind``: a 60 s healthy hover in a 3 m/s wind with 0.5 m/s gusts.

Baseline, measured in the same run: each flight on the paper backend (the controller's own model)
with aerodynamics off and no wind, the motor lag, noise, faults and seed kept, so the ratio
(RotorPy / paper) is what the air and the independent plant add. The acceptance is checked again
on air the controller was not developed in: ``--aero-scale X`` multiplies every aerodynamic
coefficient the RotorPy plant flies (frame drag, rotor drag, inflow, translational lift, flapping;
not the rotor speed), ``--wind N W U`` replaces the mean wind (m/s, where the air moves towards) of
the scenarios that have one, their gusts kept. Each seed (default: the
scenario's own) replaces the scenario's (sensor noise and gusts). In process
(``sim.runner.run_scenario``), the proposed controller, no wall-clock budget (the flights are the
same on any machine); ``--jobs`` processes in parallel.

Figures per flight, from the true state, position error e = position - the held position (m):
diverged (it left the 10 m box or tilted past 90 deg: the flight stops there); RMS |e| over
1-3 s, before any fault (none if a fault comes earlier); the steady offset, |mean e| from 1 s to
the first fault (to the end without faults); max |e| after each fault (to the next, or the end);
RMS |e| over the last 2 s flown; after a rotor loss, the mean spin (inertial yaw rate) over the
last 2 s and the least circle a relaxed hover spinning at it flies (the final RMS's floor for the
near-level hovers the controller flies, set by the air's yaw drag; ``benchmarks/relaxed_hover_air.py``
solves them on RotorPy's own physics); rotor-loss manoeuvres started (``controller.manoeuvres``); fault
events of the diagnosis and, of those, false alarms (``sim.metrics.run_metrics``: before the
first fault or on a healthy rotor). Prints a table; the last line is one JSON object of the figures.

Reading it: with the lag unknown to the controller (the default) the unmodelled 30 ms lag dominates
every figure on either backend (10-20 cm off in hover, hundreds of false alarms, the rotor losses
lost on the paper backend too); ``--controller-lag plant`` leaves only what the air and the
independent plant add. The recorded runs: docs/results.md (``independent-plant*``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import logging
import time

import numpy as np

from companion import model
from companion.config import override_vehicle
from companion.ftc import FaultTolerantController
from companion.rotor_loss.relaxed_hover import spin_rate_radps
from sim.metrics import run_metrics
from sim.plants import with_backend
from sim.runner import run_scenario
from sim.scenario import PlantAerodynamics, load_scenario

DEFAULT = ("rotorpy_fig4", "rotorpy_fig4_wind", "rotorpy_rotor_loss_1", "rotorpy_rotor_loss_2", "rotorpy_rotor_loss_3",
           "rotorpy_rotor_loss_4", "rotorpy_hover_wind")
BACKENDS = ("rotorpy", "paper")  # the flight as packaged; the baseline: paper backend, aerodynamics off, no wind
PRE_FAULT_S = (1.0, 3.0)  # the window of the pre-fault RMS (s)
LAST_S = 2.0  # the window of the final RMS (s)

_controllers: dict = {}  # per worker process: vehicle -> controller (built once, re-engaged for each flight)


def flight_scenario(name: str, seed: int | None, backend: str, controller_lag: str, aero_scale: float = 1.0,
                    wind_mps=None):
    """The scenario ``name`` (its seed replaced) as flown on ``backend`` (``paper``: the baseline), its air
    scaled by ``aero_scale`` and its mean wind replaced by ``wind_mps`` (m/s; None: its own)."""
    scenario = load_scenario(name)
    if seed is not None:
        scenario = dataclasses.replace(scenario, seed=seed)
    air = scenario.plant_aerodynamics
    if aero_scale != 1.0 and air is not None:
        scaled = tuple(sorted((f.name, np.multiply(getattr(air, f.name), aero_scale).tolist())
                              for f in dataclasses.fields(air) if f.name != "rotor_speed_max_radps"))
        scenario = dataclasses.replace(scenario, plant=dataclasses.replace(
            scenario.plant, aerodynamics=PlantAerodynamics("overrides", scaled)))
    if wind_mps is not None and scenario.wind is not None:
        scenario = dataclasses.replace(scenario, wind=dataclasses.replace(scenario.wind, mean_mps=tuple(wind_mps)))
    if controller_lag == "plant":  # the controller is told the plant's motor lag
        lag = {"motor_time_constant_s": scenario.plant_vehicle.motor_time_constant_s}
        scenario = dataclasses.replace(scenario, vehicle=override_vehicle(scenario.vehicle, lag, "--controller-lag plant"))
    if backend == "paper":  # the controller's own world: no air in the plant, none in the vehicle it is told of
        scenario = with_backend(scenario, "paper", None, wind=None)
        scenario = dataclasses.replace(scenario, vehicle=dataclasses.replace(scenario.vehicle, aerodynamics=None))
    return scenario


def figures(run, controller) -> dict:
    """The figures of one flight (module docstring), SI units in the keys."""
    t = run.time_s
    error = run.state[:, model.POSITION] - run.target_position_m
    distance = np.linalg.norm(error, axis=1)
    first_fault = min((f.time_s for f in run.scenario.faults), default=np.inf)
    pre = (t >= PRE_FAULT_S[0]) & (t <= PRE_FAULT_S[1])
    steady = (t >= PRE_FAULT_S[0]) & (t < first_fault)
    metrics = run_metrics(run)
    offset = error[steady].mean(axis=0) if np.any(steady) else np.full(3, np.nan)
    return {
        "diverged": bool(run.diverged),
        "flown_s": float(t[-1]),
        "rms_error_1_3s_m": float(np.sqrt(np.mean(distance[pre] ** 2))) if first_fault >= PRE_FAULT_S[1] and np.any(pre) else None,
        "steady_offset_m": float(np.linalg.norm(offset)) if np.any(steady) else None,
        "steady_offset_xyz_m": [float(v) for v in offset] if np.any(steady) else None,
        "max_error_after_fault_m": [f["max_position_error_m"] for f in metrics["faults"]],
        "rms_error_last_2s_m": float(np.sqrt(np.mean(distance[t >= t[-1] - LAST_S] ** 2))),
        **_circle_floor(run, controller, t >= t[-1] - LAST_S),
        "manoeuvres": int(controller.manoeuvres),
        "fault_events": len(metrics["fault_events"]),
        "false_alarms": len(metrics["false_alarms"]),
    }


def _circle_floor(run, controller, last) -> dict:
    """After a rotor loss, the vehicle's spin over the last seconds and the least circle (m) a relaxed
    hover spinning at it can fly (interpolated between the controller's solved relaxed hovers): the
    floor of the final RMS error of a near-level relaxed hover, whose spin is set by the air's yaw drag,
    not by the controller (steep, fast-spinning hovers with a rotor at full speed fly smaller circles:
    ``benchmarks/relaxed_hover_air.py``). Empty without a manoeuvre flown to the end."""
    tracker = controller.manoeuvre
    if tracker is None or run.diverged:
        return {}
    spin = float(np.mean([spin_rate_radps(x) for x in run.state[last]]))
    members = sorted(tracker.final.members, key=lambda h: abs(h.spin_radps))
    speeds = [abs(h.spin_radps) for h in members]
    radii = [float(np.linalg.norm(h.state[0:2])) for h in members]
    inside = 0.999 * speeds[0] <= abs(spin) <= 1.001 * speeds[-1]  # the plan's own spin is the fastest member's
    return {"spin_last_2s_radps": spin, "least_circle_at_spin_m": float(np.interp(abs(spin), speeds, radii)) if inside else None}


def _quiet() -> None:
    logging.disable(logging.WARNING)


def fly(task) -> dict:
    """One flight of ``task`` = (scenario name, seed, backend, controller lag, air scale, wind): its figures and wall time."""
    name, seed, backend, controller_lag, aero_scale, wind = task
    scenario = flight_scenario(name, seed, backend, controller_lag, aero_scale, wind)
    controller = _controllers.get(scenario.vehicle)
    if controller is None:
        controller = _controllers[scenario.vehicle] = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    start = time.perf_counter()
    run = run_scenario(scenario, controller)
    return {"scenario": name, "seed": scenario.seed, "backend": backend, **figures(run, controller),
            "wall_s": round(time.perf_counter() - start, 1)}


def _ratio(a, b):
    if a is None or b is None or not b > 0:
        return None
    return a / b


def ratios(rotorpy: dict, paper: dict) -> dict:
    """RotorPy / paper of each error figure (None where the baseline's is zero or absent)."""
    return {
        "rms_error_1_3s": _ratio(rotorpy["rms_error_1_3s_m"], paper["rms_error_1_3s_m"]),
        "steady_offset": _ratio(rotorpy["steady_offset_m"], paper["steady_offset_m"]),
        "max_error_after_fault": [_ratio(a, b) for a, b in zip(rotorpy["max_error_after_fault_m"], paper["max_error_after_fault_m"])],
        "rms_error_last_2s": _ratio(rotorpy["rms_error_last_2s_m"], paper["rms_error_last_2s_m"]),
    }


def _mm(value) -> str:
    return "-" if value is None else f"{value * 1e3:.1f}"


def _x(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def table(rows: list[dict]) -> str:
    head = (f"{'flight':<22} {'seed':>4} {'plant':<14} {'diverged':<9} {'RMS 1-3 s':>9} {'offset':>7} "
            f"{'max err after faults':>20} {'RMS last 2 s':>12} {'circle floor':>12} {'manoeuvres':>10} {'events':>6} {'false':>5}")
    lines = [head, f"{'':<22} {'':>4} {'':<14} {'':<9} {'(mm)':>9} {'(mm)':>7} {'(mm)':>20} {'(mm)':>12} {'(mm)':>12}"]
    for r in rows:
        label = "RotorPy+air" if r["backend"] == "rotorpy" else "paper (base)"
        if r["diverged"]:
            label_div = f"at {r['flown_s']:.2f}s"
        else:
            label_div = "no"
        faults = " / ".join(_mm(v) for v in r["max_error_after_fault_m"]) or "-"
        lines.append(f"{r['scenario']:<22} {r['seed']:>4} {label:<14} {label_div:<9} {_mm(r['rms_error_1_3s_m']):>9} "
                     f"{_mm(r['steady_offset_m']):>7} {faults:>20} {_mm(r['rms_error_last_2s_m']):>12} "
                     f"{_mm(r.get('least_circle_at_spin_m')):>12} {r['manoeuvres']:>10} "
                     f"{r['fault_events']:>6} {r['false_alarms']:>5}")
        if "ratio" in r:
            q = r["ratio"]
            faults = " / ".join(_x(v) for v in q["max_error_after_fault"]) or "-"
            lines.append(f"{'':<22} {'':>4} {'ratio':<14} {'':<9} {_x(q['rms_error_1_3s']):>9} {_x(q['steady_offset']):>7} "
                         f"{faults:>20} {_x(q['rms_error_last_2s']):>12}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenarios", nargs="*", default=list(DEFAULT))
    parser.add_argument("--seeds", type=int, nargs="+", default=[None], help="seeds replacing the scenarios' own (default: theirs)")
    parser.add_argument("--jobs", type=int, default=2, help="flights flown in parallel processes (default 2)")
    parser.add_argument("--controller-lag", choices=("vehicle", "plant"), default="vehicle",
                        help="the motor lag the controller is told: its vehicle's (default, the paper's 0) or the plant's")
    parser.add_argument("--aero-scale", type=float, default=1.0, metavar="X",
                        help="multiply the RotorPy plant's aerodynamic coefficients by X (default 1)")
    parser.add_argument("--wind", type=float, nargs=3, default=None, metavar=("N", "W", "U"),
                        help="the mean wind (m/s) of the scenarios that have one (default: theirs)")
    args = parser.parse_args(argv)
    if not args.aero_scale >= 0.0:
        parser.error(f"--aero-scale must be >= 0, got {args.aero_scale}")
    _quiet()
    wind = tuple(args.wind) if args.wind is not None else None
    tasks = [(name, seed, backend, args.controller_lag, args.aero_scale if backend == "rotorpy" else 1.0,
              wind if backend == "rotorpy" else None)
             for name in args.scenarios for seed in args.seeds for backend in BACKENDS]
    start = time.perf_counter()
    # the longest first: RotorPy flights cost ~1.5 ms of plant per 1 ms sub-step, the paper backend's ~0.1
    order = sorted(tasks, key=lambda k: -load_scenario(k[0]).duration_s * (15.0 if k[2] == "rotorpy" else 1.0))
    if args.jobs > 1:
        with concurrent.futures.ProcessPoolExecutor(args.jobs, initializer=_quiet) as pool:
            done = dict(zip(order, pool.map(fly, order)))
    else:
        done = {task: fly(task) for task in order}
    rows = []
    for name in args.scenarios:
        for seed in args.seeds:
            rotorpy, paper = (done[task] for task in tasks if task[0] == name and task[1] == seed)
            rows += [rotorpy, {**paper, "ratio": ratios(rotorpy, paper)}]
    wall = time.perf_counter() - start
    print(f"controller told the motor lag of: {args.controller_lag} ({'the paper 0' if args.controller_lag == 'vehicle' else 'the plant'}); "
          f"air x {args.aero_scale:g}, wind {'as the scenarios' if wind is None else wind} m/s; "
          f"the ratio is RotorPy+air / paper; wall {wall:.0f} s with {args.jobs} job(s)")
    print(table(rows))
    print(json.dumps({"controller_lag": args.controller_lag, "aero_scale": args.aero_scale, "wind_mps": wind,
                      "wall_s": round(wall, 1), "jobs": args.jobs, "flights": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
