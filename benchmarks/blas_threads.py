"""The control loop beside a busy core: BLAS/LAPACK on one thread against OpenBLAS's default pool.

    python benchmarks/blas_threads.py [--flights 4] [--busy 1] [--scenario fig4_imu100]

Flies the scenario in one process (``sim.runner``) under the controller's wall-clock cycle budget,
as the companion's loop runs, while ``--busy`` processes spin on the machine's other cores (an
autopilot, a simulator, a logger). Each flight is flown twice, interleaved: with the thread limit
the loop runs under (``firmware_bridge.scheduling.single_threaded_blas``) and, as the baseline
measured in the same run, with the process's default BLAS pools (one thread per core). Reported per
flight: NMPC updates the budget cut short, updates with no accepted solution, the largest position
error after each fault. The last line is one JSON object of the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import multiprocessing
import os
import statistics

import harness

harness.measure_this_checkout()

import sim.runner  # noqa: E402  (after the checkout is on the path)
from companion.ftc import FaultTolerantController  # noqa: E402
from sim.metrics import run_metrics  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402


def _spin() -> None:
    while True:
        pass


def fly(scenario, one_thread: bool) -> dict:
    """One flight under the wall-clock budget; its solver counts and errors after each fault (mm)."""
    ctrl = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    limit = sim.runner.single_threaded_blas
    if not one_thread:
        sim.runner.single_threaded_blas = contextlib.nullcontext
    try:
        m = run_metrics(sim.runner.run_scenario(scenario, ctrl, wall_clock_budget=True))
    finally:
        sim.runner.single_threaded_blas = limit
    return {"budget_cuts": ctrl.nmpc.budget_count, "unsolved_updates": ctrl.nmpc.unsolved_count,
            "max_error_after_faults_mm": [round(f["max_position_error_m"] * 1e3, 1) for f in m["faults"]]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flights", type=int, default=4)
    parser.add_argument("--busy", type=int, default=1, help="processes spinning beside the flight")
    parser.add_argument("--scenario", default="fig4_imu100")
    args = parser.parse_args(argv)
    if args.flights < 1 or args.busy < 0:
        parser.error("--flights must be >= 1 and --busy >= 0")
    logging.disable(logging.WARNING)  # the NMPC's per-episode warnings: the table counts them
    scenario = load_scenario(args.scenario)
    spinners = [multiprocessing.Process(target=_spin, daemon=True) for _ in range(args.busy)]
    for p in spinners:
        p.start()
    runs = {"one thread": [], "default pool": []}
    try:
        for i in range(args.flights):
            for name in runs:
                r = fly(scenario, one_thread=name == "one thread")
                runs[name].append(r)
                print(f"flight {i} {name:12s}: {r['budget_cuts']:4d} budget cuts, {r['unsolved_updates']:4d} unsolved, "
                      f"after faults {' / '.join(f'{v:.1f}' for v in r['max_error_after_faults_mm'])} mm", flush=True)
    finally:
        for p in spinners:
            p.kill()
    print()

    def worst(name, k):
        return max(r["max_error_after_faults_mm"][k] for r in runs[name])

    faults = range(len(runs["one thread"][0]["max_error_after_faults_mm"]))
    figures = {}
    for name, rs in runs.items():
        key = name.replace(" ", "_")
        figures[f"{key}_unsolved_updates_median"] = statistics.median(r["unsolved_updates"] for r in rs)
        figures[f"{key}_flights_without_unsolved"] = sum(r["unsolved_updates"] == 0 for r in rs)
        figures[f"{key}_worst_max_error_after_fault_mm"] = [worst(name, k) for k in faults]
    harness.print_rows([("scenario", args.scenario), ("busy processes beside the flight", args.busy),
                        ("cores", os.cpu_count()), ("flights each", args.flights)] + [
        (f"{name}: flights without an unsolved update", f"{figures[name.replace(' ', '_') + '_flights_without_unsolved']} of {args.flights}")
        for name in runs] + [
        (f"{name}: worst max error after each fault (mm)", " / ".join(f"{worst(name, k):.1f}" for k in faults))
        for name in runs])
    default_worst = figures["default_pool_worst_max_error_after_fault_mm"][-1]
    print(json.dumps({"scenario": args.scenario, "busy_processes": args.busy, "cores": os.cpu_count(), "flights": args.flights,
                      **figures, "worst_error_after_last_fault_ratio_one_thread_to_default":
                      round(figures["one_thread_worst_max_error_after_fault_mm"][-1] / default_worst, 3) if default_worst else None,
                      "per_flight": runs}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
