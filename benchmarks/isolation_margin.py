"""How close a recorded healthy flight came to a fault alarm, with and without the diagnosis' isolation.

Reads a controller's cycle records (``python benchmarks/soak.py ... --healthy --record FILE``, or
``python -m companion run --record FILE``) and replays its m_hat and commands:

* m_hat - 1 decomposed along the four directions of a quad-X's rotors (common; roll, pitch: the
  rotors' y and x signs; yaw: the spin signs), each a unit vector: their standard deviations;
* the largest departure held for the confirmation time (``fault_confirm_s``) under the test on
  |m_hat_i - 1| alone, and under the isolation (``companion.diagnosis.FaultDiagnosis.isolated_fault``),
  each against ``fault_threshold``. The isolation's margin is the largest single-rotor depth
  (the yaw direction a free nuisance, no threshold) held beside a departure on its side, and the
  number of samples at which it takes a rotor. Its thrusts are the recorded commands through the
  diagnosis' 30 Hz command filter, each acting over the interval after it: the diagnosis' own,
  without the measured command delay.

    python benchmarks/isolation_margin.py RECORDS.npz

The last line printed is one JSON object of figures.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from companion.config import load_controller, load_vehicle
from companion.diagnosis import FaultDiagnosis
from companion.records import CONTROLLER_RECORDS

SETTLE_S = 2.0  # the start-up transient left out


def held(values: np.ndarray, samples: int) -> tuple[float, int, int]:
    """The largest v such that one column of ``values`` (n, 4) stays >= v for ``samples`` consecutive
    rows; with its first row and column."""
    if len(values) < samples:
        return 0.0, 0, 0
    windows = np.lib.stride_tricks.sliding_window_view(values, samples, axis=0).min(axis=2)
    row, col = np.unravel_index(int(np.argmax(windows)), windows.shape)
    return float(windows[row, col]), int(row), int(col)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("records", help="controller cycle records (npz)")
    args = parser.parse_args(argv)
    r = CONTROLLER_RECORDS.read(args.records)
    t, m_hat, command = r["time_s"], r["effectiveness_hat"], r["thrust_n"]
    settings = load_controller().diagnosis
    vehicle = load_vehicle()
    diag = FaultDiagnosis(vehicle, settings)
    tau = 1.0 / (2.0 * math.pi * settings.filter_cutoff_hz)
    filtered = command.copy()
    for i in range(1, len(t)):
        gain = 1.0 - math.exp(-(t[i] - t[i - 1]) / tau)
        filtered[i] = filtered[i - 1] + gain * (command[i - 1] - filtered[i - 1])
    keep = t > t[0] + SETTLE_S
    t, m_hat, filtered = t[keep], m_hat[keep], filtered[keep]
    departure = m_hat - 1.0
    directions = {"common": (1, 1, 1, 1), "roll": (-1, 1, 1, -1), "pitch": (1, -1, 1, -1), "yaw": (-1, -1, 1, 1)}
    std = {k: float(np.std(departure @ (np.array(v) / 2.0))) for k, v in directions.items()}
    samples = max(1, round(settings.fault_confirm_s / float(np.median(np.diff(t)))))
    plain, plain_row, plain_rotor = held(np.abs(departure), samples)
    single = np.zeros_like(departure)
    taken = 0
    for n in range(len(t)):
        u = np.maximum(filtered[n], 1e-6)
        for j in range(4):
            single[n, j] = diag.fault_depths([j], departure[n].tolist(), u.tolist())[0]
        taken += bool(np.any(diag.isolated_fault(m_hat[n], u)))
    beside = np.where(np.sign(single) == np.sign(-departure), np.minimum(np.abs(single), np.abs(departure)), 0.0)
    isolated, iso_row, iso_rotor = held(beside, samples)
    print(f"{args.records}: {len(t)} cycles after the first {SETTLE_S:g} s, {samples} samples = the confirmation time")
    print("standard deviation of m_hat - 1 along: " + ", ".join(f"{k} {v:.4f}" for k, v in std.items()))
    print(f"{'test':<40} {'largest departure held':>22} {'at s':>9} {'rotor':>5}  threshold {settings.fault_threshold:g}")
    print(f"{'|m_hat - 1| alone':<40} {plain:>22.3f} {t[plain_row]:>9.2f} {plain_rotor + 1:>5}")
    print(f"{'isolated (single-rotor depth beside it)':<40} {isolated:>22.3f} {t[iso_row]:>9.2f} {iso_rotor + 1:>5}"
          f"  samples with a rotor taken: {taken}")
    print(json.dumps({
        "cycles": int(len(t)),
        "std_common": std["common"], "std_roll": std["roll"], "std_pitch": std["pitch"], "std_yaw": std["yaw"],
        "held_departure_plain": plain, "held_departure_isolated": isolated,
        "samples_with_a_rotor_taken": taken,
        "threshold_over_held_plain": settings.fault_threshold / plain if plain > 0 else None,
        "threshold_over_held_isolated": settings.fault_threshold / isolated if isolated > 0 else None,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
