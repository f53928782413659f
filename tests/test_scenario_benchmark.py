"""The pure parts of benchmarks/scenario.py: the reference comparison is scaled by the machine's speed
(the same-run simulator baseline), so a slower machine is not a regression and a slower flight is,
and the stored reference holds what the comparison needs."""

from __future__ import annotations

import pytest
import scenario  # benchmarks/scenario.py

REFERENCE = {"figures": {"flight_cpu_s": 0.7, "startup_s": 0.4, "baseline_simulator_only_cpu_s": 0.2}}


def figures(flight_cpu_s, startup_s, baseline_s):
    return {"flight_cpu_s": flight_cpu_s, "startup_s": startup_s, "baseline_simulator_only_cpu_s": baseline_s}


def test_a_machine_twice_as_slow_is_not_a_regression():
    ratios = scenario.reference_ratios(figures(1.4, 0.8, 0.4), REFERENCE)
    assert ratios == pytest.approx({"flight_cpu_s": 1.0, "startup_s": 1.0})


def test_a_flight_slower_on_the_same_machine_is_one():
    ratios = scenario.reference_ratios(figures(0.7 * 1.2, 0.4, 0.2), REFERENCE)
    assert ratios["flight_cpu_s"] == pytest.approx(1.2) and ratios["flight_cpu_s"] > 1.0 + scenario.TOLERANCE
    assert ratios["startup_s"] == pytest.approx(1.0)


def test_no_stored_reference_compares_nothing():
    assert scenario.reference_ratios(figures(1.0, 1.0, 1.0), {}) == {}


def test_the_stored_reference_has_what_the_comparison_needs():
    stored = scenario.load_reference()
    assert stored["commit"] and stored["figures"]["scenario"] == "fig4"
    assert all(stored["figures"][k] > 0 for k in ("flight_cpu_s", "startup_s", "baseline_simulator_only_cpu_s"))
