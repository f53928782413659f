"""The flights as a slower computer would fly them: the cycle budget divided by its slowdown.

    python benchmarks/pi_budget.py [--slowdowns 2 4 8 12] [--rounds 2] [SCENARIO ...]

The companion bounds each cycle to ``cycle_budget_fraction`` of the period, wall clock (3 ms of the
5 ms period with the packaged solver file): the NMPC gets what the cycle's earlier work left of it,
and an update cut short flies the last accepted solution's plan or the degraded mode. On a computer
k times slower than this one every part of the cycle takes k times as long, so what fits in its
budget is what fits here in the budget divided by k: the flight it would fly is, to the timing noise
of this machine, the flight flown here with the budget / k. Each scenario is flown in process
(``sim.runner.run_scenario`` with the budget on, one BLAS thread) for each slowdown, ``--rounds``
times (the cuts depend on the wall clock), and, as the baseline in the same run, once without a
budget: the reproducible flight of the tests and the README.

Which slowdown is a Raspberry Pi 4: ``benchmarks/cycle_cost.py`` counts the instructions of a cycle
and estimates its time on a Pi 4 (its docstring states the instructions-per-clock assumption); its
recorded run (docs/results.md) puts the four modes at 0.37-3.36 ms per cycle on a Pi 4 against
161-306 us measured natively for the same replays on the 2-core x86-64 machine of the recorded runs,
2.3 to 11.0 times slower depending on the mode and the end of the estimate (an earlier run, natively
249-449 us on the same machine under load, gave 1.4 to 8.4; the native figure is that machine's
wall clock, the ratio moves with it): the default slowdowns 2, 4, 8 and 12 span both. An estimate,
not a measurement on a Pi.

Default scenarios: the paper's Fig. 4 (``fig4``) and its noisy twin, a noisy healthy hover, the
complete loss of rotor 1 (``rotor_loss_1``: the NMPC's updates at the loss and its restart after the
manoeuvre are its most expensive), and the emergency descent of the front pair
(``descent_front_pair``: Newton re-initialisations while the vehicle falls at 2-4 m/s).

Figures per flight: NMPC updates the budget cut short, updates with no accepted solution, RMS
position error (mm), the largest position error after each fault (mm), the touchdown's vertical
speed (m/s) where the flight lands. Per scenario and slowdown, the worst of the rounds and its ratio
to the unbounded flight. A table, then one JSON object of the figures as the last line.
"""

from __future__ import annotations

import argparse
import json
import logging
import time

import harness

harness.measure_this_checkout()

from companion.ftc import FaultTolerantController  # noqa: E402  (after the checkout is on the path)
from sim.metrics import run_metrics  # noqa: E402
from sim.runner import run_scenario  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402

SCENARIOS = ("fig4", "fig4_noisy", "hover_healthy_noisy", "rotor_loss_1", "descent_front_pair")
SLOWDOWNS = (2.0, 4.0, 8.0, 12.0)


def fly(scenario, budget_s: float | None) -> dict:
    """One flight with the cycle budget ``budget_s`` (s; None: none, the reproducible flight)."""
    ctrl = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    if budget_s is not None:
        ctrl.cycle_budget_s = budget_s
    run = run_scenario(scenario, ctrl, wall_clock_budget=budget_s is not None)
    m = run_metrics(run)
    return {
        "budget_cuts": ctrl.nmpc.budget_count,
        "unsolved_updates": ctrl.nmpc.unsolved_count,
        "rms_error_mm": round(1e3 * sum(v * v for v in m["rmse_m"].values()) ** 0.5, 3),
        "max_error_after_faults_mm": [round(f["max_position_error_m"] * 1e3, 2) for f in m["faults"]],
        "touchdown_speed_mps": round(run.touchdown["vertical_speed_mps"], 3) if run.touchdown else None,
        "diverged": bool(run.diverged),
    }


def worst(flights: list[dict]) -> dict:
    """The worst of the rounds, figure by figure (the most cuts, the largest errors, the hardest landing)."""
    errors = [f["max_error_after_faults_mm"] for f in flights]
    speeds = [f["touchdown_speed_mps"] for f in flights if f["touchdown_speed_mps"] is not None]
    return {
        "budget_cuts": max(f["budget_cuts"] for f in flights),
        "unsolved_updates": max(f["unsolved_updates"] for f in flights),
        "rms_error_mm": max(f["rms_error_mm"] for f in flights),
        "max_error_after_faults_mm": [max(e[k] for e in errors) for k in range(len(errors[0]))],
        "touchdown_speed_mps": max(speeds) if speeds else None,
        "diverged": any(f["diverged"] for f in flights),
    }


def ratios(flown: dict, baseline: dict) -> dict:
    """``flown``'s errors over the unbounded flight's (None where the baseline's is 0)."""
    def ratio(a, b):
        return round(a / b, 3) if b > 0 else None

    return {
        "rms_error": ratio(flown["rms_error_mm"], baseline["rms_error_mm"]),
        "max_error_after_faults": [ratio(a, b) for a, b in zip(flown["max_error_after_faults_mm"], baseline["max_error_after_faults_mm"])],
    }


def _row(label: str, f: dict, ratio: dict | None = None) -> str:
    after = " / ".join(f"{v:.1f}" for v in f["max_error_after_faults_mm"]) or "-"
    if ratio is not None and ratio["max_error_after_faults"]:
        after += " (x" + " / ".join("-" if r is None else f"{r:.2f}" for r in ratio["max_error_after_faults"]) + ")"
    landing = "-" if f["touchdown_speed_mps"] is None else f"{f['touchdown_speed_mps']:.2f}"
    return (f"  {label:<12} {f['budget_cuts']:5d} {f['unsolved_updates']:9d} {f['rms_error_mm']:9.2f}  {after:<34} {landing:>9}"
            f"{'  DIVERGED' if f['diverged'] else ''}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenarios", nargs="*", default=list(SCENARIOS))
    parser.add_argument("--slowdowns", type=float, nargs="+", default=list(SLOWDOWNS), help="how many times slower than this machine")
    parser.add_argument("--rounds", type=int, default=2, help="flights per scenario and slowdown (the worst is reported)")
    args = parser.parse_args(argv)
    if args.rounds < 1 or any(not k >= 1.0 for k in args.slowdowns):
        parser.error("--rounds must be >= 1 and every slowdown >= 1")
    logging.disable(logging.WARNING)  # the NMPC's per-episode warnings: the table counts them
    start = time.perf_counter()
    out = {}
    for name in args.scenarios:
        scenario = load_scenario(name)
        budget_s = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False).cycle_budget_s
        baseline = fly(scenario, None)
        row = {"budget_ms": round(budget_s * 1e3, 3), "unbounded": baseline}
        print(f"{name}: cycle budget {budget_s * 1e3:.2f} ms")
        print(f"  {'slowdown':<12} {'cuts':>5} {'unsolved':>9} {'RMS (mm)':>9}  {'max error after faults (mm) (x unbounded)':<34} {'land m/s':>9}")
        print(_row("unbounded", baseline))
        for k in args.slowdowns:
            flights = [fly(scenario, budget_s / k) for _ in range(args.rounds)]
            w = worst(flights)
            ratio = ratios(w, baseline)
            row[f"x{k:g}"] = {"budget_ms": round(budget_s / k * 1e3, 3), "worst": w, "ratio_to_unbounded": ratio, "flights": flights}
            print(_row(f"x{k:g} ({budget_s / k * 1e3:.2f} ms)", w, ratio))
        out[name] = row
        print(flush=True)
    figures = {"slowdowns": args.slowdowns, "rounds": args.rounds, "scenarios": out, "wall_s": round(time.perf_counter() - start, 1)}
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
