"""The in-process flight's cost: the paper's 20 s Fig. 4 scenario, its CPU time and its start-up.

    python benchmarks/scenario.py [--scenario fig4] [--variant proposed]
    python benchmarks/scenario.py --check              # exit 1 on a > 10 % regression against the reference
    python benchmarks/scenario.py --update-reference   # store this run in benchmarks/reference/scenario.json

Every test, benchmark and campaign case pays for this flight, so it has targets: the 20 s flight in
at most 1 s of CPU after start-up (at least 20x real time) and a start-up of at most 1.5 s with the
caches warm.

- flight: CPU time (``time.process_time``, every thread of the process) and wall time of
  ``sim.runner.run_scenario`` with a controller already built; the fastest of ``--repeats``.
- start-up: wall time of a fresh ``python`` process that does what ``python -m sim scenario`` does
  before its first cycle (imports, the scenario, the controller with its compiled solver and
  equilibrium table from the warm caches) and exits; the median of ``--startups`` after one
  unmeasured run that warms the caches.
- baseline, measured in the same run: the same runner (telemetry schedule, plant, sensors,
  recording) with a stand-in controller that returns the hover thrust at once, on the scenario
  without its faults, i.e. the simulator's own share. Its CPU time is also this machine's speed:
  the reference comparison scales the stored figures by it, so that a slower machine is not read
  as a regression.

Reference: ``benchmarks/reference/scenario.json`` (``--update-reference`` rewrites it) holds the
flight's and the start-up's figures and the baseline's CPU time, with the commit they were
measured at. Each run prints its ratios to it, scaled by this run's baseline / the stored
baseline; a ratio above 1.10 prints a WARNING line, and with ``--check`` ends with exit 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import statistics
import subprocess
import sys
import time
from types import SimpleNamespace

import harness
import numpy as np

from companion.controller import ThrustOnly
from companion.ftc import VARIANTS, FaultTolerantController
from sim.metrics import run_metrics
from sim.runner import run_scenario
from sim.scenario import load_scenario

REFERENCE = harness.ROOT / "benchmarks" / "reference" / "scenario.json"
TOLERANCE = 0.10  # a figure over its (machine-scaled) reference by more than this fraction is a regression
FLIGHT_CPU_TARGET_S = 1.0
STARTUP_TARGET_S = 1.5

#: what ``python -m sim scenario`` does before its first control cycle
_STARTUP = """
import sim.__main__
from companion.ftc import FaultTolerantController
from sim.scenario import load_scenario
scenario = load_scenario({scenario!r})
FaultTolerantController.build({variant!r}, vehicle=scenario.vehicle, progress=False)
"""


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


@dataclasses.dataclass(frozen=True)
class Timing:
    """One timed run: CPU seconds (all threads) and wall seconds."""

    cpu_s: float
    wall_s: float


def timed(fly) -> tuple[Timing, object]:
    """``fly()`` timed; returns its timing and its result."""
    cpu, wall = time.process_time(), time.perf_counter()
    result = fly()
    return Timing(time.process_time() - cpu, time.perf_counter() - wall), result


def fastest(timings: list[Timing]) -> Timing:
    return min(timings, key=lambda t: t.cpu_s)


def simulator_only(scenario) -> Timing:
    """The runner with the hover stand-in, on the scenario without its faults."""
    healthy = dataclasses.replace(scenario, faults=())
    timing, run = timed(lambda: run_scenario(healthy, HoverCommand(scenario.vehicle)))
    if run.diverged or run.time_s[-1] < scenario.duration_s - 0.01:
        raise RuntimeError(f"the hover baseline did not fly {scenario.name} to its end")
    return timing


def startup_s(scenario_name: str, variant: str) -> float:
    """Wall time of one fresh process that starts up as ``python -m sim scenario`` does (s)."""
    code = _STARTUP.format(scenario=scenario_name, variant=variant)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, cwd=harness.ROOT)
    return time.perf_counter() - start


def load_reference() -> dict:
    return json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}


def reference_ratios(figures: dict, reference: dict) -> dict[str, float]:
    """Each compared figure / its reference, the reference scaled by this machine's speed (the
    baseline's CPU time here / in the reference); empty when no reference is stored."""
    ref = reference.get("figures")
    if not ref:
        return {}
    speed = figures["baseline_simulator_only_cpu_s"] / ref["baseline_simulator_only_cpu_s"]
    return {key: figures[key] / (ref[key] * speed) for key in ("flight_cpu_s", "startup_s")}


def write_reference(figures: dict) -> None:
    sha, dirty = harness.commit()
    keep = ("scenario", "controller", "flight_cpu_s", "startup_s", "baseline_simulator_only_cpu_s")
    REFERENCE.write_text(json.dumps({
        "description": "the in-process flight's CPU time and start-up, written by python benchmarks/scenario.py --update-reference",
        "commit": sha,
        "uncommitted_changes": dirty,
        "measured_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "figures": {k: figures[k] for k in keep},
    }, indent=2) + "\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="fig4")
    parser.add_argument("--variant", choices=VARIANTS, default="proposed")
    parser.add_argument("--repeats", type=int, default=3, help="flights timed; the fastest counts (default 3)")
    parser.add_argument("--startups", type=int, default=5, help="fresh processes timed; the median counts (default 5)")
    parser.add_argument("--check", action="store_true", help="exit 1 when a figure exceeds the reference by more than 10 %%")
    parser.add_argument("--update-reference", action="store_true", help=f"rewrite {REFERENCE.relative_to(harness.ROOT)}")
    args = parser.parse_args()
    if args.repeats < 1 or args.startups < 1:
        parser.error("--repeats and --startups must be at least 1")
    if args.update_reference and (args.scenario, args.variant) != ("fig4", "proposed"):
        parser.error("--update-reference measures the default scenario and variant")

    scenario = load_scenario(args.scenario)
    controller = FaultTolerantController.build(args.variant, vehicle=scenario.vehicle, progress=False)
    flights = [timed(lambda: run_scenario(scenario, controller)) for _ in range(args.repeats)]
    flight, run = min(flights, key=lambda f: f[0].cpu_s)
    baseline = fastest([simulator_only(scenario) for _ in range(args.repeats)])
    startup_s(args.scenario, args.variant)  # warms the caches (build outputs, bytecode)
    startups = [startup_s(args.scenario, args.variant) for _ in range(args.startups)]
    startup = statistics.median(startups)

    m = run_metrics(run)
    cycles = len(run.time_s)
    figures = {
        "scenario": scenario.name,
        "controller": args.variant,
        "cycles": cycles,
        "flight_cpu_s": round(flight.cpu_s, 3),
        "flight_wall_s": round(flight.wall_s, 3),
        "realtime_factor_cpu_x": round(scenario.duration_s / flight.cpu_s, 2),
        "cycle_cpu_mean_us": round(flight.cpu_s / cycles * 1e6, 1),
        "nmpc_solve_median_us": round(m["solve_time_median_us"], 1),
        "startup_s": round(startup, 3),
        "startup_runs_s": [round(s, 3) for s in startups],
        "baseline_simulator_only_cpu_s": round(baseline.cpu_s, 3),
        "ratio_flight_cpu_to_baseline": round(flight.cpu_s / baseline.cpu_s, 2),
        "flight_cpu_target_s": FLIGHT_CPU_TARGET_S,
        "startup_target_s": STARTUP_TARGET_S,
        "meets_flight_cpu_target": flight.cpu_s <= FLIGHT_CPU_TARGET_S,
        "meets_startup_target": startup <= STARTUP_TARGET_S,
        "diverged": m["diverged"],
    }
    reference = load_reference()
    ratios = reference_ratios(figures, reference)
    for key, ratio in ratios.items():
        figures[f"{key.removesuffix('_s')}_ratio_to_reference"] = round(ratio, 3)
    figures["reference_commit"] = reference.get("commit")
    figures["regressions_over_10_percent"] = sorted(k for k, r in ratios.items() if r > 1.0 + TOLERANCE)

    harness.print_rows([
        ("scenario", f"{scenario.name} ({scenario.duration_s:.0f} s simulated, {cycles} cycles)"),
        ("controller", args.variant),
        ("flight, CPU time", f"{flight.cpu_s:.2f} s ({scenario.duration_s / flight.cpu_s:.1f}x real time; target <= {FLIGHT_CPU_TARGET_S:.1f} s)"),
        ("flight, wall time", f"{flight.wall_s:.2f} s"),
        ("per control cycle, CPU", f"{flight.cpu_s / cycles * 1e6:.0f} us"),
        ("  of which NMPC solve (median)", f"{m['solve_time_median_us']:.0f} us"),
        ("start-up, caches warm (median)", f"{startup:.2f} s (target <= {STARTUP_TARGET_S:.1f} s)"),
        ("baseline: runner, plant, sensors, hover command", f"{baseline.cpu_s:.2f} s CPU"),
        ("flight / baseline, CPU", f"{flight.cpu_s / baseline.cpu_s:.1f}"),
        ("diverged", str(m["diverged"])),
    ])
    ref_commit = reference.get("commit")
    print(f"\nreference: {REFERENCE.relative_to(harness.ROOT)}" + (f" (commit {ref_commit[:10]}, {reference.get('measured_utc')})" if ref_commit else " (none stored)"))
    for key, ratio in ratios.items():
        print(f"  {key}: {ratio:.3f} x the reference, scaled by this machine's speed")
        if ratio > 1.0 + TOLERANCE:
            print(f"WARNING: {key} is {ratio:.3f} x its reference (more than {1 + TOLERANCE:.2f} x): a regression")
    if args.update_reference:
        write_reference(figures)
        print(f"reference written: {REFERENCE.relative_to(harness.ROOT)}")
    print(json.dumps(figures))
    return 1 if args.check and figures["regressions_over_10_percent"] else 0


if __name__ == "__main__":
    sys.exit(main())
