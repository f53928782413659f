"""Wall time of the paper's 20 s Fig. 4 scenario in one process (target: >= 10x real time).

    python benchmarks/scenario.py [--scenario fig4] [--variant proposed]

Baseline measured in the same run: the same loop with the plant and sensors only (a
constant hover command instead of the controller), i.e. the simulator's own share.
Build and table loading happen before timing (they are cached after the first run).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from companion.ftc import VARIANTS, FaultTolerantController
from sim.metrics import run_metrics
from sim.plant import Plant
from sim.runner import run_scenario
from sim.scenario import load_scenario
from sim.sensors import SensorModel


def plant_only_seconds(scenario) -> float:
    plant = Plant(scenario.vehicle, scenario.plant.rate_hz, 0.0, ())
    plant.reset(0.0, scenario.initial_state)
    sensors = SensorModel(scenario.sensors, scenario.seed)
    u = np.full(4, scenario.vehicle.hover_thrust_n)
    dt = scenario.control_period_s
    start = time.perf_counter()
    for k in range(int(round(scenario.duration_s / dt))):
        x = plant.state
        sensors.imu(k * dt, x, plant.specific_force_mps2), sensors.attitude(k * dt, x), sensors.position(k * dt, x)
        plant.step(u, dt)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="fig4")
    parser.add_argument("--variant", choices=VARIANTS, default="proposed")
    parser.add_argument("--repeats", type=int, default=2, help="runs; the fastest counts")
    args = parser.parse_args()
    scenario = load_scenario(args.scenario)
    controller = FaultTolerantController.build(args.variant, vehicle=scenario.vehicle, progress=False)
    walls = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        run = run_scenario(scenario, controller)
        walls.append(time.perf_counter() - start)
    wall = min(walls)
    baseline = min(plant_only_seconds(scenario) for _ in range(args.repeats))
    m = run_metrics(run)
    cycles = len(run.time_s)
    per_cycle_us = wall / cycles * 1e6
    rows = [
        ("scenario", f"{scenario.name} ({scenario.duration_s:.0f} s simulated, {cycles} cycles)"),
        ("controller", args.variant),
        ("wall time, full loop", f"{wall:.2f} s"),
        ("real-time factor", f"{scenario.duration_s / wall:.1f}x (target >= 10x)"),
        ("per control cycle", f"{per_cycle_us:.0f} us"),
        ("  of which NMPC solve (median)", f"{m['solve_time_median_us']:.0f} us"),
        ("baseline: plant + sensors only", f"{baseline:.2f} s ({scenario.duration_s / baseline:.0f}x real time)"),
        ("full loop / baseline", f"{wall / baseline:.1f}"),
        ("diverged", str(m["diverged"])),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    print(json.dumps({
        "scenario": scenario.name,
        "controller": args.variant,
        "wall_s": round(wall, 3),
        "realtime_factor": round(scenario.duration_s / wall, 2),
        "cycle_mean_us": round(per_cycle_us, 1),
        "nmpc_solve_median_us": round(m["solve_time_median_us"], 1),
        "baseline_plant_only_s": round(baseline, 3),
        "ratio_full_to_baseline": round(wall / baseline, 2),
        "diverged": m["diverged"],
    }))


if __name__ == "__main__":
    main()
