"""The emergency descents from 5 m over seeds: touchdown against the descending equilibrium's sqrt(2 a h).

Run: ``python benchmarks/descent.py [--seeds 1 2 3 4 5] [SCENARIO ...]`` (default: descent_rotor1
and descent_front_pair). Each flight in process, the scenario's seed replaced; prints one row per
flight (touchdown vertical and horizontal speed, tilt, |body rate|; when the descent started, the
height h and vertical speed then; the acceleration flown at the end and the true fault's a;
sqrt(2 a h) and the ratio) and, last, one JSON object of the rows. docs/fault-envelope.md has the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging

from companion.ftc import FaultTolerantController
from sim.metrics import run_metrics
from sim.runner import run_scenario
from sim.scenario import load_scenario


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenarios", nargs="*", default=["descent_rotor1", "descent_front_pair"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    args = parser.parse_args(argv)
    logging.disable(logging.WARNING)
    rows = []
    for name in args.scenarios:
        scenario = load_scenario(name)
        controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
        for seed in args.seeds:
            m = run_metrics(run_scenario(dataclasses.replace(scenario, seed=seed), controller))
            td, d = m["touchdown"], m["descent"]
            rows.append({"scenario": name, "seed": seed, "touchdown": td, "descent": d})
            if td is None or d is None:
                print(f"{name} seed {seed}: touchdown {td}, descent {d}", flush=True)
                continue
            print(f"{name} seed {seed}: touchdown {td['vertical_speed_mps']:.2f} m/s (horizontal {td['horizontal_speed_mps']:.2f}, "
                  f"tilt {td['tilt_rad']:.2f} rad, |w| {td['body_rate_radps']:.2f} rad/s) | descent from {d['start_time_s']:.3f} s, "
                  f"h {d['height_descended_m']:.2f} m, v_z {d['start_velocity_mps'][2]:.2f} m/s, a flown {d['acceleration_mps2']:.2f}, "
                  f"true {d['true_fault_acceleration_mps2']:.2f} m/s^2 | sqrt(2ah) {d['equilibrium_touchdown_speed_mps']:.2f} m/s, "
                  f"ratio {d['touchdown_speed_ratio']:.3f}", flush=True)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
