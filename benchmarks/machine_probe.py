"""The machine's own speed over time: the controller's same work, timed by its CPU time, at a fixed rate.

A real-time benchmark on a shared (virtual) machine measures the machine as well as the code:
the host's other tenants share this core's caches, memory bandwidth and sibling hyperthread, and
time the host takes from a virtual CPU without reporting it as steal time is charged to the
thread that was running, so the same work can cost more CPU time in some minutes than in others.
This probe flies the packaged noisy hover (``hover_healthy_noisy``, the soak's flight) in
lockstep, in its own process, with the same fault-tolerant controller, but paced: one control
update every ``--period`` seconds (0.05: 2 % of a core), each timed by its thread CPU time. The
flight is seeded and restarts identically, so the work is the same in every minute, and it is
the companion's work: same code, same memory. It runs at normal priority, so a SCHED_FIFO loop
preempts it and it takes no time from the loop. Its per-window figures say how fast the machine
ran the companion's work meanwhile; ``benchmarks/soak.py`` runs it next to the companion.
``--cpu`` pins it to one CPU: the soak, when it pins the loop, puts the probe on the loop's own
core at the loop's own period, so that it shares what the loop shares (the core's caches, its
hyperthread sibling, the host's slowing of that virtual CPU) and runs in the loop's idle time.

    python benchmarks/machine_probe.py --minutes 10 [--window 60] [--cpu 1 --period 0.005]
    python benchmarks/machine_probe.py --out samples.npy --minutes 11   # (monotonic s, CPU s) per update

The last line printed is one JSON object of figures.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time

import numpy as np

from companion.ftc import FaultTolerantController
from firmware_bridge.scheduling import pin_to_cpu
from sim.runner import run_scenario
from sim.scenario import load_scenario

SLOW_FACTOR = 2.0  # an update that took more than this times the median CPU time is a slow one
PERIOD_S = 0.05
SCENARIO = "hover_healthy_noisy"


class _Stopped(Exception):
    pass


def cpu_pair(text: str) -> tuple[int, int]:
    """The argparse type of ``--pin LOOP,AUTOPILOT``: the companion loop's CPU and the autopilot's."""
    try:
        loop, autopilot = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: two CPUs, LOOP,AUTOPILOT (e.g. 1,0)") from None
    return loop, autopilot


def run(duration_s: float, period_s: float = PERIOD_S, cpu: int | None = None) -> np.ndarray:
    """Fly SCENARIO over and over, one controller update every ``period_s``, for ``duration_s`` (or
    until SIGTERM/SIGINT), on CPU ``cpu`` only if given; returns (updates, 2): the monotonic time
    each update started (s) and its thread CPU time (s)."""
    if cpu is not None:
        pin_to_cpu(cpu)
    stop = []
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.append(True))
    scenario = load_scenario(SCENARIO)
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    update = controller.update
    samples = []
    start = deadline = time.monotonic()

    def paced(*args):
        nonlocal deadline
        if stop or time.monotonic() - start >= duration_s:
            raise _Stopped
        deadline += period_s
        wait = deadline - time.monotonic()
        if wait > 0.0:
            time.sleep(wait)
        begin, cpu = time.monotonic(), time.thread_time()
        u = update(*args)
        samples.append((begin, time.thread_time() - cpu))
        return u

    controller.update = paced
    try:
        while True:
            run_scenario(scenario, controller)
    except _Stopped:
        pass
    return np.array(samples).reshape(-1, 2)


def window_figures(samples: np.ndarray, starts, window_s: float) -> list[dict]:
    """Per window [start, start + window_s) of ``starts`` (monotonic s): the updates, their CPU-time
    median and p99 (ms) and the fraction of slow updates (over SLOW_FACTOR x the median of all)."""
    if samples.size == 0:
        return [{"updates": 0, "median_ms": float("nan"), "p99_ms": float("nan"), "slow_fraction": float("nan")} for _ in starts]
    t, cpu = samples[:, 0], samples[:, 1] * 1e3
    slow = cpu > SLOW_FACTOR * np.median(cpu)
    out = []
    for start in starts:
        m = (t >= start) & (t < start + window_s)
        n = int(m.sum())
        out.append({
            "updates": n,
            "median_ms": float(np.median(cpu[m])) if n else float("nan"),
            "p99_ms": float(np.percentile(cpu[m], 99)) if n else float("nan"),
            "slow_fraction": float(slow[m].mean()) if n else float("nan"),
        })
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="how long to run (default 10)")
    parser.add_argument("--window", type=float, default=60.0, help="seconds per window of the table (default 60)")
    parser.add_argument("--period", type=float, default=PERIOD_S, help=f"seconds between updates (default {PERIOD_S:g})")
    parser.add_argument("--cpu", type=int, default=None, help="run on this CPU only (default: wherever the scheduler puts it)")
    parser.add_argument("--out", default=None, help="write the samples (monotonic s, CPU s) to this .npy and print nothing")
    args = parser.parse_args(argv)
    samples = run(60.0 * args.minutes, args.period, args.cpu)
    if args.out is not None:
        np.save(args.out, samples)
        return 0
    if samples.size == 0:
        print(json.dumps({"updates": 0}))
        return 1
    starts = np.arange(samples[0, 0], samples[-1, 0], args.window)
    windows = window_figures(samples, starts, args.window)
    print(f"{'window':>6} {'updates':>7} {'median ms':>9} {'p99 ms':>8} {'slow %':>7}")
    for i, w in enumerate(windows):
        print(f"{i + 1:>6} {w['updates']:>7} {w['median_ms']:>9.3f} {w['p99_ms']:>8.3f} {100 * w['slow_fraction']:>7.2f}")
    p99 = [w["p99_ms"] for w in windows if w["updates"]]
    print(json.dumps({
        "updates": int(samples.shape[0]),
        "median_ms": float(np.median(samples[:, 1]) * 1e3),
        "p99_ms_per_window": [round(v, 3) for v in p99],
        "p99_worst_ratio": max(p99) / p99[0],
        "slow_fraction_per_window": [round(w["slow_fraction"], 4) for w in windows],
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
