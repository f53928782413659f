"""What skipping the diagnosis' intervals after late commands costs, in a noisy healthy hover in process.

The plant applies each command ``--delay-ms`` + U(0, ``--jitter-ms``) after its sample (the
companion's latency and the autopilot's lateness in sending the sample, as a real-time flight has
them); the diagnosis is told each cycle's delay, as the companion measures it, and models the previous
command acting until then (:func:`companion.model.mean_delayed_thrust`). Three rules for which
intervals it does not learn from (``FaultDiagnosis.skip_next``) are flown on the same noise:

* ``never``: every interval learnt from;
* ``half period``: the interval after a command later than half a period (the companion's rule
  before the delay was modelled);
* ``companion``: the companion's rule (``companion.app.LATE_COMMAND_PERIODS``: a command later
  than that many periods skips the next two intervals, since the command before it acted beyond
  the interval that the delay model covers).

Reported per rule: the fraction of intervals skipped, m_hat's standard deviation about 1, the
99.9th percentile of |m_hat - 1|, the largest departure held for the confirmation time
(``fault_confirm_s``; against ``fault_threshold``), fault events (all false), the thrust chatter
(rms change from one cycle to the next) and the largest position error. The first 2 s (the
diagnosis' calibration) are not counted. Deterministic: the same figures on any machine.

    python benchmarks/command_delay.py [--seconds 8] [--seed 1] [--delay-ms 2.3] [--jitter-ms 2]

The last line printed is one JSON object of figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from companion import model
from companion.app import LATE_COMMAND_PERIODS
from companion.config import load_controller
from companion.ftc import FaultTolerantController
from sim.runner import run_scenario
from sim.scenario import load_scenario

SETTLE_S = 2.0
RULES = ("never", "half period", "companion")


def _skips(rule: str, delay_s: float, period_s: float, after_late: bool) -> tuple[bool, bool]:
    """(skip the next interval, skip the one after it too) under ``rule`` for a command ``delay_s`` late."""
    if rule == "half period":
        return delay_s > 0.5 * period_s, False
    if rule == "companion":
        late = delay_s > LATE_COMMAND_PERIODS * period_s
        return late or after_late, late
    return False, False


def fly(rule: str, seconds: float, seed: int, delay_s: float, jitter_s: float) -> dict:
    """One noisy healthy hover with delayed commands under the skip ``rule``; returns its figures."""
    scenario = dataclasses.replace(load_scenario("hover_healthy_noisy"), duration_s=seconds + SETTLE_S, seed=seed)
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    period = controller.settings.sampling_period_s
    delays = np.random.default_rng((seed, 0xDE1A))
    state = {"after_late": False, "skipped": 0, "counted": 0}

    def command_delay(t: float) -> float:
        """This cycle's delay, told to the diagnosis as the companion measures it, and the rule's skips."""
        delay = delay_s + delays.uniform(0.0, jitter_s)
        controller.command_delay_s = delay
        skip, state["after_late"] = _skips(rule, delay, period, state["after_late"])
        if skip:
            controller.diagnosis.skip_next()
        if t >= SETTLE_S:
            state["skipped"] += skip
            state["counted"] += 1
        return delay

    run = run_scenario(scenario, controller, command_delay=command_delay)
    k = run.time_s >= SETTLE_S
    deviation = np.abs(run.effectiveness_hat[k] - 1.0)
    window = max(1, round(load_controller().diagnosis.fault_confirm_s / period))
    held = max(float(deviation[i:i + window].min(axis=0).max()) for i in range(deviation.shape[0] - window + 1))
    return {
        "rule": rule,
        "skipped_fraction": state["skipped"] / max(state["counted"], 1),
        "m_hat_std": float((run.effectiveness_hat[k] - 1.0).std()),
        "m_hat_deviation_p999": float(np.percentile(deviation, 99.9)),
        "largest_held_departure": held,
        "false_alarms": len(run.fault_events),
        "thrust_change_rms_n": float(np.sqrt(np.mean(np.diff(run.thrust_n[k], axis=0) ** 2))),
        "max_position_error_m": float(np.linalg.norm(run.state[k][:, model.POSITION] - run.target_position_m, axis=1).max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="hover counted after the 2 s calibration")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--delay-ms", type=float, default=2.3, help="the command's fixed delay after its sample")
    parser.add_argument("--jitter-ms", type=float, default=2.0, help="plus a uniform random delay up to this")
    args = parser.parse_args()
    threshold = load_controller().diagnosis.fault_threshold
    results = [fly(rule, args.seconds, args.seed, args.delay_ms * 1e-3, args.jitter_ms * 1e-3) for rule in RULES]
    print(f"commands {args.delay_ms:g} + U(0, {args.jitter_ms:g}) ms after their samples, {args.seconds:g} s of noisy hover, seed {args.seed}")
    print(f"{'rule':>12} {'skipped':>8} {'m_hat std':>9} {'p99.9':>6} {'held 50 ms':>10} {'alarms':>6} {'chatter N':>9} {'max err mm':>10}")
    for r in results:
        print(f"{r['rule']:>12} {100 * r['skipped_fraction']:>7.1f}% {r['m_hat_std']:>9.4f} {r['m_hat_deviation_p999']:>6.3f} "
              f"{r['largest_held_departure']:>10.3f} {r['false_alarms']:>6} {r['thrust_change_rms_n']:>9.3f} {1e3 * r['max_position_error_m']:>10.2f}")
    print(f"(the fault threshold: {threshold})")
    base = results[0]
    figures = {"seconds": args.seconds, "seed": args.seed, "delay_ms": args.delay_ms, "jitter_ms": args.jitter_ms,
               "fault_threshold": threshold}
    for r in results:
        key = r["rule"].replace(" ", "_")
        figures.update({f"{key}_skipped_fraction": round(r["skipped_fraction"], 4), f"{key}_m_hat_std": round(r["m_hat_std"], 5),
                        f"{key}_largest_held_departure": round(r["largest_held_departure"], 4), f"{key}_false_alarms": r["false_alarms"],
                        f"{key}_thrust_change_rms_n": round(r["thrust_change_rms_n"], 4),
                        f"{key}_max_position_error_m": round(r["max_position_error_m"], 5),
                        f"{key}_m_hat_std_ratio_vs_never": round(r["m_hat_std"] / base["m_hat_std"], 3)})
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
