"""Wall time of the paper's 20 s Fig. 4 scenario in one process (target: >= 10x real time).

    python benchmarks/scenario.py [--scenario fig4] [--variant proposed]

Baseline, measured in the same run: the same runner (``sim.runner.run_scenario``: telemetry
schedule, plant, sensors, recording) with a stand-in controller that returns the hover
thrust at once and no faults (a hovering vehicle that does not fall), i.e. the simulator's
own share. Build and table loading happen before timing (they are cached after the first run).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from types import SimpleNamespace

import harness
import numpy as np

from companion.controller import ThrustOnly
from companion.ftc import VARIANTS, FaultTolerantController
from sim.metrics import run_metrics
from sim.runner import run_scenario
from sim.scenario import load_scenario


class HoverCommand(ThrustOnly):
    """Stands in for the controller: the hover thrust m g / 4 at once, nothing diagnosed."""

    variant = "hover command"
    cycle_budget_s = 0.0

    def __init__(self, vehicle):
        self._u = np.full(4, vehicle.hover_thrust_n)
        self.diagnosis = SimpleNamespace(events=[])
        self.last = SimpleNamespace(
            effectiveness=np.ones(4), class_letter="a", residual=0.0, solve_time_s=0.0,
            parameters=SimpleNamespace(rate_ref_radps=np.zeros(3), thrust_ref_n=self._u, tilt_ref=0.0),
        )

    def engage(self, position_m):
        pass

    def update(self, imu, attitude, position):
        return self._u


def simulator_only_seconds(scenario) -> float:
    """Wall time of the runner with the hover stand-in, on the scenario without its faults (s)."""
    healthy = dataclasses.replace(scenario, faults=())
    start = time.perf_counter()
    run = run_scenario(healthy, HoverCommand(scenario.vehicle))
    wall = time.perf_counter() - start
    if run.diverged or run.time_s[-1] < scenario.duration_s - 0.01:
        raise RuntimeError(f"the hover baseline did not fly {scenario.name} to its end")
    return wall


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
    baseline = min(simulator_only_seconds(scenario) for _ in range(args.repeats))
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
        ("baseline: runner, plant, sensors, hover command", f"{baseline:.2f} s ({scenario.duration_s / baseline:.0f}x real time)"),
        ("full loop / baseline", f"{wall / baseline:.1f}"),
        ("diverged", str(m["diverged"])),
    ]
    harness.print_rows(rows)
    print(json.dumps({
        "scenario": scenario.name,
        "controller": args.variant,
        "wall_s": round(wall, 3),
        "realtime_factor_x": round(scenario.duration_s / wall, 2),
        "cycle_mean_us": round(per_cycle_us, 1),
        "nmpc_solve_median_us": round(m["solve_time_median_us"], 1),
        "baseline_simulator_only_wall_s": round(baseline, 3),
        "ratio_full_to_baseline": round(wall / baseline, 2),
        "diverged": m["diverged"],
    }))


if __name__ == "__main__":
    main()
