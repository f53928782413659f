"""Campaign throughput on dask.distributed: cases per second on 1 and 2 local workers, and the
per-case overhead beyond the flight itself (targets: speed-up >= 1.8x, overhead <= 5 %).

    python benchmarks/campaign.py [--cases 32] [--workers 1 2]

The cases are a seeded random subset of the packaged ``envelope`` campaign (6 s flights,
single and double faults; diverging flights included, as in the campaign). Each worker count flies them into a fresh folder on its own
embedded LocalCluster. Throughput counts from the moment the cluster is up (its start is
reported separately) to the last row on disk. Overhead, on one worker: the dispatch wall
time minus the sum of the flights' own wall time (``flight_time_s``), over that sum; it
holds the controller build on the worker, the equilibrium solve and metrics of every case,
serialisation, scheduling and the streamed writes. Busy: the sum of the flights' wall time
over workers x dispatch time, i.e. how well the workers were kept flying; on a machine whose
cores are shared the speed-up is also bounded by how much slower each flight gets when two
run at once (compare the flight seconds per case of the rows).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from sim.campaign import load_campaign
from sim.campaign.engine import run_campaign


def fly(campaign, workers: int) -> dict:
    marks = {"start": time.perf_counter()}

    def echo(line: str) -> None:
        if line.startswith("scheduler "):
            marks["up"] = time.perf_counter()

    with tempfile.TemporaryDirectory() as out:
        rows = run_campaign(campaign, Path(out), workers=workers, progress=False, echo=echo)
    end = time.perf_counter()
    dispatch_s = end - marks["up"]
    flight_s = sum(r["flight_time_s"] for r in rows)
    in_worker_s = sum(r["wall_time_s"] for r in rows)
    return {
        "workers": workers,
        "cluster_start_s": marks["up"] - marks["start"],
        "dispatch_s": dispatch_s,
        "cases_per_s": len(rows) / dispatch_s,
        "flight_s": flight_s,
        "overhead_fraction": (dispatch_s * workers - flight_s) / flight_s,
        "busy_fraction": flight_s / (dispatch_s * workers),
        "in_worker_overhead_fraction": (in_worker_s - flight_s) / flight_s,
        "flown": sum(r["outcome"] == "flown" for r in rows),
        "cases": len(rows),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", type=int, default=32, help="cases flown per worker count (default 32)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="local worker counts (default 1 2)")
    args = parser.parse_args()
    envelope = load_campaign("envelope")
    pick = np.sort(np.random.default_rng(0).choice(len(envelope.cases), min(args.cases, len(envelope.cases)), replace=False))
    campaign = dataclasses.replace(envelope, cases=tuple(envelope.cases[k] for k in pick))
    results = [fly(campaign, w) for w in args.workers]
    base = results[0]
    print(f"{len(campaign.cases)} cases of the envelope campaign ({campaign.cases[0].row['duration_s']:g} s flights)")
    print(f"{'workers':>7} {'cluster start (s)':>17} {'dispatch (s)':>12} {'cases/s':>8} {'speed-up':>8} "
          f"{'flight s/case':>13} {'overhead %':>10} {'in-worker %':>11} {'busy %':>6} {'flown':>6}")
    for r in results:
        print(f"{r['workers']:>7} {r['cluster_start_s']:>17.2f} {r['dispatch_s']:>12.2f} {r['cases_per_s']:>8.2f} "
              f"{r['cases_per_s'] / base['cases_per_s']:>8.2f} {r['flight_s'] / r['cases']:>13.3f} "
              f"{100 * r['overhead_fraction']:>10.1f} {100 * r['in_worker_overhead_fraction']:>11.1f} "
              f"{100 * r['busy_fraction']:>6.1f} "
              f"{r['flown']:>3}/{r['cases']}")
    print("targets: speed-up >= 1.8x on 2 workers; overhead <= 5 % (1 worker)")
    summary = {"cases": len(campaign.cases), "flight_duration_s": campaign.cases[0].row["duration_s"]}
    for r in results:
        w = r["workers"]
        summary[f"cases_per_s_{w}_workers"] = round(r["cases_per_s"], 3)
        summary[f"cluster_start_s_{w}_workers"] = round(r["cluster_start_s"], 2)
        summary[f"flight_s_per_case_{w}_workers"] = round(r["flight_s"] / r["cases"], 4)
        summary[f"overhead_percent_{w}_workers"] = round(100 * r["overhead_fraction"], 2)
        summary[f"in_worker_overhead_percent_{w}_workers"] = round(100 * r["in_worker_overhead_fraction"], 2)
        summary[f"busy_percent_{w}_workers"] = round(100 * r["busy_fraction"], 1)
    if len(results) > 1:
        summary[f"speedup_{results[-1]['workers']}_over_{base['workers']}_workers"] = round(
            results[-1]["cases_per_s"] / base["cases_per_s"], 3)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
