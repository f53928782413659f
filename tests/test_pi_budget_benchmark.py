"""benchmarks/pi_budget.py: the budget it divides reaches the NMPC, and without one the flight is the
reproducible one; the worst of the rounds and the ratios are taken figure by figure."""

import dataclasses

import pi_budget  # benchmarks/pi_budget.py (tests/conftest.py puts the folder on the path)

from sim.scenario import load_scenario


def test_without_a_budget_the_flight_repeats_and_a_small_one_cuts_the_nmpc():
    scenario = dataclasses.replace(load_scenario("fig4"), duration_s=0.3)
    unbounded = pi_budget.fly(scenario, None)
    assert pi_budget.fly(scenario, None) == unbounded and unbounded["budget_cuts"] == 0
    assert pi_budget.fly(scenario, 1e-5)["budget_cuts"] > 0  # the start's Newton iterations do not fit in 0.1 ms


def test_the_worst_round_and_its_ratio_are_per_figure():
    rounds = [
        {"budget_cuts": 3, "unsolved_updates": 0, "rms_error_mm": 1.0, "max_error_after_faults_mm": [2.0, 1.0],
         "touchdown_speed_mps": None, "diverged": False},
        {"budget_cuts": 1, "unsolved_updates": 2, "rms_error_mm": 1.5, "max_error_after_faults_mm": [1.0, 4.0],
         "touchdown_speed_mps": None, "diverged": False},
    ]
    w = pi_budget.worst(rounds)
    assert (w["budget_cuts"], w["unsolved_updates"], w["rms_error_mm"], w["max_error_after_faults_mm"]) == (3, 2, 1.5, [2.0, 4.0])
    assert pi_budget.ratios(w, {**rounds[0], "max_error_after_faults_mm": [1.0, 0.0]}) == {
        "rms_error": 1.5, "max_error_after_faults": [2.0, None]}
