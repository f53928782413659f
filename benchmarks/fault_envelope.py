"""The fault envelope's hover patterns, one flight each: how well each fault is held.

    python benchmarks/fault_envelope.py [SCENARIO ...]

Default: the four complete single-rotor losses (and rotor 1's with a 20 and a 30 ms motor lag)
and the lost diagonal pair on the 2000 deg/s Clover, the weak adjacent pairs hit at once and three and four degraded rotors on the paper's
vehicle (``sim/scenarios/``: every fault at once at 1 s out of a noisy hover, 8 s). In process,
the proposed controller, no wall-clock budget (the flights are the same on any machine). The bar
of a flown fault: max position error after it <= 0.3 m, RMS <= 2 cm over the last 2 s, every body
rate within the gyro's range. The RMS cannot be below the circle of the least-radius relaxed hover
for the final faults (``least circle``: the equilibrium solver with a circle weight of 1e7; 2.76 cm
for a lost rotor, whose diagonal partner is held at u_min), so the table also shows the max-error
bar on its own. Baseline, measured in the same run: the same flight with the
paper's W/O DES controller (the same NMPC and diagnosis, hover references instead of the
equilibrium's). Prints a table; the last line is one JSON object of the figures. The descents
are ``benchmarks/descent.py``.
"""

from __future__ import annotations

import argparse
import json
import logging

import numpy as np

from companion.equilibrium.solver import circle_radius, solve_equilibrium
from companion.ftc import FaultTolerantController
from sim.metrics import hold_figures
from sim.runner import run_scenario
from sim.scenario import load_scenario

DEFAULT = ("rotor_loss_1", "rotor_loss_2", "rotor_loss_3", "rotor_loss_4", "rotor_loss_1_lag20", "rotor_loss_1_lag30", "diagonal_pair_loss",
           "adjacent_weak_13", "adjacent_weak_31", "three_degraded", "four_degraded")
BAR_MAX_ERROR_M = 0.3
BAR_RMS_M = 0.02


def fly(scenario, variant: str) -> dict:
    """One flight's :func:`sim.metrics.hold_figures`, whether the bar is met, degraded cycles, final m."""
    controller = FaultTolerantController.build(variant, vehicle=scenario.vehicle, progress=False)
    run = run_scenario(scenario, controller)
    f = hold_figures(run)
    f["max_error_bar"] = bool(f["flown"] and f["max_error_m"] <= BAR_MAX_ERROR_M and f["max_rate_radps"] <= scenario.vehicle.gyro_limit_radps)
    f["bar"] = bool(f["max_error_bar"] and f["rms_last_2s_m"] <= BAR_RMS_M)
    f["degraded_cycles"] = controller.degraded_cycles
    f["final_m"] = tuple(round(float(v), 2) for v in run.effectiveness[-1])
    least = solve_equilibrium(run.effectiveness[-1], scenario.vehicle, circle_radius_weight=1e7)
    f["least_circle_m"] = circle_radius(least.roll_rad, least.pitch_rad, least.yaw_rate_radps, scenario.vehicle.gravity_mps2)
    return f


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenarios", nargs="*", default=list(DEFAULT))
    args = parser.parse_args(argv)
    logging.disable(logging.WARNING)
    rows = {}
    print(f"{'scenario':<20} {'final m':<22} {'gyro (rad/s)':>12} {'max err (m)':>11} {'RMS 2 s (m)':>11} "
          f"{'least circle (m)':>16} {'max|w| (rad/s)':>14} {'w3 (rad/s)':>10} {'degraded':>8} {'max err bar':>11} {'bar':>7}  "
          "W/O DES max err (m)")
    for name in args.scenarios:
        scenario = load_scenario(name)
        f = fly(scenario, "proposed")
        base = fly(scenario, "no-des")
        f["baseline_no_des_max_error_m"] = base["max_error_m"]
        f["baseline_no_des_flown"] = base["flown"]
        f["max_error_ratio_to_no_des"] = f["max_error_m"] / base["max_error_m"]
        rows[name] = f
        print(f"{name:<20} {str(f.pop('final_m')):<22} {scenario.vehicle.gyro_limit_radps:>12.2f} "
              f"{f['max_error_m']:>11.3f} {f['rms_last_2s_m']:>11.4f} {f['least_circle_m']:>16.4f} {f['max_rate_radps']:>14.2f} "
              f"{f['steady_yaw_rate_radps']:>+10.3f} {f['degraded_cycles']:>8d} {'met' if f['max_error_bar'] else 'not met':>11} "
              f"{'met' if f['bar'] else 'not met':>7}  "
              f"{base['max_error_m']:.3f}{'' if base['flown'] else ' (diverged)'}", flush=True)
    figures = {f"{name}_{key}": (round(v, 5) if isinstance(v, float) else v)
               for name, f in rows.items() for key, v in f.items()}
    figures["bar_met_count"] = int(sum(f["bar"] for f in rows.values()))
    figures["max_error_bar_met_count"] = int(sum(f["max_error_bar"] for f in rows.values()))
    figures["flown_count"] = int(sum(f["flown"] for f in rows.values()))
    figures["scenario_count"] = len(rows)
    figures["median_max_error_m"] = float(np.median([f["max_error_m"] for f in rows.values()]))
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
