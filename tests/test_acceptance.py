"""Acceptance: the figures README.md states, produced the way the README says.

The full 20 s Fig. 4 scenario (rotor 1 at 60 % from 3 s, rotor 3 at 10 % from 10 s) in one
process for the three controllers ('python -m sim scenario fig4 --compare') and over MAVLink
between two processes ('python -m sim sitl fig4', the main job), replay of the main job's
.tlog, the noisy scenario in one process and in real time, and the shipped 12^4 reference
table against the solver. Each band is centred on the README's figure: wide enough for
floating-point and scheduling differences between machines, too narrow for a broken
controller, diagnosis or solver (the variants differ from each other by more than the bands).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.equilibrium import AXIS, EquilibriumSolver, load_table
from companion.ftc import VARIANTS, FaultTolerantController
from companion.replay import replay, write_outputs
from sim.metrics import run_metrics
from sim.runner import run_scenario
from sim.scenario import load_scenario
from sim.sitl import fly_sitl

MM = 1e-3
BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


def fly_in_process(name, variant="proposed"):
    scenario = load_scenario(name)
    return run_metrics(run_scenario(scenario, FaultTolerantController.build(variant, vehicle=scenario.vehicle, progress=False)))


@pytest.fixture(scope="module")
def fig4():
    """The three controllers of Table IV on the noise-free Fig. 4 scenario, in one process."""
    return {variant: fly_in_process("fig4", variant) for variant in VARIANTS}


@pytest.fixture(scope="module")
def main_job(tmp_path_factory):
    """The main job: 'python -m sim sitl fig4' (lockstep, two processes over UDP)."""
    out = tmp_path_factory.mktemp("fig4_sitl")
    return out, fly_sitl("fig4", out, echo=lambda *_: None, timeout_s=300.0)


def assert_readme_fig4_figures(m, rmse_mm):
    """The 'Results against the paper' rows for the proposed controller (and the main job's print)."""
    assert not m["diverged"] and m["duration_s"] == pytest.approx(20.0, abs=0.01)
    for axis, value in zip("xyz", rmse_mm):
        assert m["rmse_m"][axis] == pytest.approx(value * MM, abs=0.03 * MM), (axis, m["rmse_m"])
    first, second = m["faults"]
    assert first["max_position_error_m"] == pytest.approx(0.29 * MM, abs=0.03 * MM)
    assert second["max_position_error_m"] == pytest.approx(1.88 * MM, abs=0.1 * MM)
    assert max(m["max_abs_rate_radps"]) == pytest.approx(3.529, abs=0.01)
    assert m["time_above_rate_limit_s"] == 0.0
    assert first["equilibrium_class"] == "a" and abs(first["steady_yaw_rate_radps"]) < 0.005
    assert second["equilibrium_class"] == "b"
    assert second["steady_yaw_rate_radps"] == pytest.approx(-3.529, abs=0.005)
    assert second["equilibrium_yaw_rate_radps"] == pytest.approx(-3.479, abs=5e-4)
    assert abs(second["steady_yaw_rate_radps"] / second["equilibrium_yaw_rate_radps"] - 1) < 0.015  # "within 1.4 %"
    # diagnosis within +-0.05, held 0.1 s: 0.040 s and 0.050 s (one 5 ms sample of slack)
    assert first["diagnosis_delay_s"] == pytest.approx(0.040, abs=0.0051)
    assert second["diagnosis_delay_s"] == pytest.approx(0.050, abs=0.0051)
    assert m["false_alarms"] == []
    # the motion flown: the nearly level spin, not the optimum's 0.072 rad tilt
    assert second["equilibrium_tilt_rad"] == pytest.approx(0.072, abs=1e-3)
    assert second["steady_tilt_rad"] == pytest.approx(0.002, abs=0.001)
    assert second["steady_circle_radius_m"] == pytest.approx(1.4 * MM, abs=0.3 * MM)


@pytest.mark.slow
@pytest.mark.truth("regression", "the README's Fig. 4 figures, flown on the project's own model")
def test_fig4_in_process_gives_the_readme_figures(fig4):
    assert_readme_fig4_figures(fig4["proposed"], rmse_mm=(0.68, 0.68, 0.22))


@pytest.mark.slow
@pytest.mark.truth("paper", "Fig. 5: a fixed hover reference yaws after the first fault and spins faster after the second")
def test_fig4_without_des_yaws_after_the_first_fault_and_spins_faster(fig4):
    m = fig4["no-des"]
    assert not m["diverged"] and m["false_alarms"] == []
    first, second = m["faults"]
    assert first["steady_yaw_rate_radps"] == pytest.approx(0.335, abs=0.005)
    assert second["steady_yaw_rate_radps"] == pytest.approx(-4.283, abs=0.005)
    assert m["time_above_rate_limit_s"] == 0.0


@pytest.mark.slow
@pytest.mark.truth("paper", "Fig. 5: without the penalty (eq. 11) the gyro limit is exceeded; the 8.8 s is a regression figure")
def test_fig4_without_des_and_penalty_exceeds_the_rate_limit_for_8_8_s(fig4):
    m = fig4["no-des-no-penalty"]
    assert not m["diverged"]
    second = m["faults"][1]
    # its gyro saturates at 4.36 rad/s from 10.5 s on (the diagnosis keeps its m_hat meanwhile): the
    # paper's -5.11 needs a gyro that reads beyond its range
    assert second["steady_yaw_rate_radps"] == pytest.approx(-5.209, abs=0.005)
    assert m["time_above_rate_limit_s"] == pytest.approx(8.785, abs=0.05)


@pytest.mark.slow
@pytest.mark.truth("regression", "the MAVLink path reproduces the in-process flight")
def test_main_job_over_mavlink_gives_the_in_process_figures(main_job, fig4):
    out, m = main_job
    assert_readme_fig4_figures(m, rmse_mm=(0.689, 0.687, 0.213))
    a = m["sitl"]["autopilot"]
    assert a["cycles"] == 4000 and a["commands"] >= 4000
    assert a["lockstep_timeouts"] == 0 and a["commands_rejected"] == 0 and a["failsafe_at_s"] is None
    # "same figures" as in-process: the two differ only in the lockstep's extra t = 0 samples
    local = fig4["proposed"]
    for axis in "xyz":
        assert m["rmse_m"][axis] == pytest.approx(local["rmse_m"][axis], rel=0.02)
    for remote, here in zip(m["faults"], local["faults"]):
        assert remote["steady_yaw_rate_radps"] == pytest.approx(here["steady_yaw_rate_radps"], abs=0.002)
        assert remote["max_position_error_m"] == pytest.approx(here["max_position_error_m"], rel=0.05)
        assert remote["diagnosis_delay_s"] == pytest.approx(here["diagnosis_delay_s"], abs=0.0051)
    for name in ("metrics.json", "flight.png", "companion.tlog", "autopilot.tlog"):
        assert (out / name).stat().st_size > 0


@pytest.mark.slow
@pytest.mark.truth("regression", "the replayed diagnosis finds the injected faults of a flight on the project's own model")
def test_replay_of_the_main_jobs_tlog_recovers_both_faults(main_job, tmp_path):
    out, _ = main_job
    result = replay(out / "companion.tlog", load_vehicle())
    np.testing.assert_allclose(result.effectiveness_hat[-1], [0.6, 1.0, 0.1, 1.0], atol=0.01)
    assert [e.rotor for e in result.fault_events] == [1, 3]
    assert [e.time_s for e in result.fault_events] == pytest.approx([3.05, 10.05], abs=0.03)
    summary = write_outputs(result, tmp_path)
    assert set(summary["classes"]) >= {"a", "b"} and summary["classes"].get("c", 0) == summary["classes"].get("d", 0) == 0
    assert summary["classes"]["a"] == pytest.approx(summary["classes"]["b"], rel=0.05)  # 10 s each: (a) until the second fault, then (b)


@pytest.mark.slow
@pytest.mark.truth("regression", "the README's noisy Fig. 4 figures")
def test_noisy_fig4_in_process_gives_the_readme_figures():
    m = fly_in_process("fig4_noisy")
    assert not m["diverged"] and m["false_alarms"] == []
    for axis, value in zip("xyz", (0.77, 0.81, 0.29)):
        assert m["rmse_m"][axis] == pytest.approx(value * MM, rel=0.1), (axis, m["rmse_m"])
    assert max(m["max_abs_rate_radps"]) == pytest.approx(3.54, abs=0.02)
    assert m["time_above_rate_limit_s"] == 0.0
    first, second = m["faults"]
    assert second["steady_yaw_rate_radps"] == pytest.approx(-3.521, abs=0.01)
    # fault 1: diagnosed in 0.10 s, then in tolerance 99 % of the time, RMS error <= 0.018
    assert first["diagnosis_delay_s"] == pytest.approx(0.10, abs=0.03)
    assert first["diagnosis_in_tolerance_fraction"] >= 0.97
    assert max(first["diagnosis_rms_error"]) <= 0.02
    # fault 2: rotor 3 at once; healthy rotor 4 at ~1 N, whose ratio's noise the thrust weight
    # holds down (RMS 0.030; unweighted 0.037, in tolerance after 1.36 s, then 80 %): 0.05 s, then 91 %
    assert second["diagnosis_rms_error"][2] <= 0.01
    assert second["diagnosis_rms_error"][3] == pytest.approx(0.030, abs=0.004)
    # the delay is when rotor 4's noisy m_hat first stays within +-0.05 for 0.1 s: 0.11-0.34 s over seeds
    # 1, 2, 3, 7 with either preconditioner (0.34 s at this seed with the Riccati one, 0.11 s with the diagonal)
    assert second["diagnosis_delay_s"] is not None and second["diagnosis_delay_s"] <= 0.4
    assert second["diagnosis_in_tolerance_fraction"] == pytest.approx(0.91, abs=0.04)


# Flies in a child process: measure() may switch its thread to SCHED_FIFO, which must not outlive the test.
_REAL_TIME_FLIGHT = """
import json, os, sys, tempfile
sys.path.insert(0, sys.argv[1])  # benchmarks/, as when the benchmark runs as python benchmarks/loop_latency.py
import loop_latency as bench
try:  # SCHED_FIFO where allowed: the flight's figures must not depend on the other work on the machine
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    priority = 50
except (AttributeError, OSError):
    priority = None
with tempfile.TemporaryDirectory() as folder:
    r = bench.measure(bench._ftc_factory("proposed"), 0.0, bench.Path(folder), "fault", priority, scenario="fig4_noisy")
print(json.dumps({**r, "sched_fifo_priority": priority}))
"""


@pytest.mark.realtime
@pytest.mark.truth("regression", "the noisy Fig. 4 flown in real time over MAVLink")
def test_noisy_fig4_in_real_time_over_mavlink_is_flown():
    """README: flown to the end, max position error 2.6 mm, final m_hat (0.60, 1.00, 0.10, 1.01),
    latency median 1.47 ms, 5 of 4001 periods held ('python benchmarks/loop_latency.py --ftc
    proposed --scenario fig4_noisy' reports them). Real time on a shared machine: under SCHED_FIFO
    where allowed, else normal scheduling (then a heavily loaded machine can lose the flight);
    the timing bands are loose, the flight's are not."""
    child = subprocess.run([sys.executable, "-c", _REAL_TIME_FLIGHT, str(BENCHMARKS)],
                           capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, child.stderr[-3000:]
    r = json.loads(child.stdout.strip().splitlines()[-1])
    assert r["failsafe_at_s"] is None, r
    assert r["autopilot_cycles"] >= 3980, r  # flown to the end (20 s at 200 Hz; a stall of the autopilot process skips a sample or two)
    assert 0.5 * MM <= r["max_position_error_m"] <= 6 * MM, r
    m_hat = np.array(r["final_effectiveness_hat"])
    np.testing.assert_allclose(m_hat[:3], [0.6, 1.0, 0.1], atol=0.05)
    assert m_hat[3] == pytest.approx(1.0, abs=0.12)  # the noisiest estimate (1/u4 amplification)
    # Timing is the machine's as much as the code's (README: 5 of 4001 held one day, 21-96 on another), and
    # benchmarks/loop_latency.py measures it; these bands only catch a companion that cannot keep up at all
    # (one over its 5 ms period would hold every one).
    assert r["autopilot_missed"] <= 200, r  # <= 5 % of the periods held
    assert r["median_ms"] <= 4.0, r
    # the companion's own latency starts at the same kernel arrival stamp as the benchmark's clock
    assert r["companion_median_ms"] == pytest.approx(r["median_ms"], abs=0.1), r


# ------------------------------------------------------------------ the shipped reference table


@pytest.fixture(scope="module")
def shipped_table():
    return load_table(load_vehicle(), workers=2, progress=False)


@pytest.fixture(scope="module")
def solver():
    return EquilibriumSolver(load_vehicle())


@pytest.mark.slow
def test_shipped_table_nodes_are_the_solver_on_non_a_cells(shipped_table, solver):
    axis = np.array(AXIS)
    rng = np.random.default_rng(21)
    low = np.flatnonzero(axis < 0.2)  # at least one rotor below mg/(4 u_max): never class (a)
    seen = {"b": 0, "c": 0, "d": 0}
    for _ in range(60):
        m = axis[rng.integers(0, axis.size, 4)]
        m[rng.integers(0, 4)] = axis[rng.choice(low)]
        eq, ref = solver.solve(m), shipped_table.query(m)
        assert eq.class_letter != "a", m
        seen[eq.class_letter] += 1
        if eq.class_letter in "cd":  # no hover in the gyro range: its descent, or nothing (tests/test_descent.py)
            assert (ref.class_letter, ref.source, ref.descent) == (eq.class_letter, "exact", True) or ref.source == "none", m
            continue
        assert (ref.class_letter, ref.source) == (eq.class_letter, "exact"), m
        assert ref.rate_radps == pytest.approx(eq.rate_radps, abs=1e-9)
        assert ref.thrust_n == pytest.approx(eq.thrust_n, abs=1e-9)
    assert min(seen.values()) >= 3, seen  # all three non-(a) classes sampled


@pytest.mark.slow
def test_shipped_table_interpolates_close_to_the_solver_between_nodes(shipped_table, solver):
    """Random two-rotor faults, one rotor below the class-(a) boundary (benchmarks/equilibrium.py
    measures on 400: class agrees 99 %, |d omega3| median 0.0007, p95 0.05 rad/s)."""
    from companion.equilibrium.descent import TABLE_SEARCH, max_weight_descents

    rng = np.random.default_rng(22)
    errors, agree, interpolated, descents = [], 0, 0, []
    for _ in range(150):
        m = np.ones(4)
        pair = rng.choice(4, 2, replace=False)
        m[pair] = rng.uniform(0, 1, 2)
        m[pair[0]] = rng.uniform(0, 0.2)
        eq, ref = solver.solve(m), shipped_table.query(m)
        agree += ref.class_letter == eq.class_letter
        if ref.descent and ref.class_letter == eq.class_letter and ref.source == "interpolated":
            descents.append((m, ref.descent_mps2))  # no hover in the gyro range: the descent (tests/test_descent.py)
        elif eq.exists and ref.class_letter == eq.class_letter and ref.source != "borrowed" and not ref.descent:
            interpolated += ref.source == "interpolated"  # the rest: class (a), exact in closed form
            errors.append(abs(ref.rate_radps[2] - eq.rate_radps[2]))
    assert agree / 150 >= 0.95
    assert interpolated >= 55
    # p95 0.118 measured (0.1 before the descents): a hover query in a cell with a descent corner
    # blends toward the descent's spin (within the gyro range) where the hover optimum's was stored
    assert np.median(errors) <= 0.005 and np.percentile(errors, 95) <= 0.15 and max(errors) <= 0.5
    # the descents' acceleration against the table's own search at the query (measured: median 0.0013,
    # p95 0.15, max 0.27 m/s^2 on these 74)
    assert len(descents) >= 60
    exact = max_weight_descents([m for m, _ in descents], load_vehicle(), **TABLE_SEARCH)["acceleration_mps2"]
    a_errors = np.abs(np.array([a for _, a in descents]) - exact)
    assert np.median(a_errors) <= 0.01 and np.percentile(a_errors, 95) <= 0.3 and a_errors.max() <= 0.5
    # the paper's second fault is a node: the optimum itself
    # the paper's second fault (0.1 lies between the nodes 0.08 and 0.12): the optimum's -3.479 rad/s
    ref = shipped_table.query((0.6, 1, 0.1, 1))
    assert ref.class_letter == "b" and ref.rate_radps[2] == pytest.approx(-3.479, abs=0.005)


# ------------------------------------------------------------------ "Real actuators" and "Telemetry rates"


@pytest.mark.slow
@pytest.mark.truth("regression", "the README's 30 ms motor-lag row")
def test_fig4_lag30_row():
    m = fly_in_process("fig4_lag30")
    assert not m["diverged"] and m["false_alarms"] == []
    # the second fault's update is re-initialised, and the horizon grows back at horizon_regrowth_per_s
    # (at the paper's alpha: 3.82 / 1.74 / 0.68 mm and 25.5 mm). The plant's rotors lag in speed, the NMPC
    # predicts with the lag's linearisation; with a thrust lag in both: 2.04 / 1.65 / 0.64 mm, 1.41 and 16.2 mm
    for axis, value in zip("xyz", (1.66, 1.29, 0.81)):
        assert m["rmse_m"][axis] == pytest.approx(value * MM, rel=0.15), (axis, m["rmse_m"])
    first, second = m["faults"]
    assert first["max_position_error_m"] == pytest.approx(1.50 * MM, rel=0.2)
    assert second["max_position_error_m"] == pytest.approx(12.8 * MM, rel=0.2)
    assert second["steady_yaw_rate_radps"] == pytest.approx(-3.526, abs=0.01)


@pytest.mark.slow
@pytest.mark.truth("regression", "the README's 160 Hz IMU row")
def test_fig4_imu160_row_in_process():
    m = fly_in_process("fig4_imu160")
    assert not m["diverged"] and m["false_alarms"] == []
    # the disturbance observer's force channel at 20 rad/s; at 10: 0.93 / 0.85 / 0.51 mm, 1.37 / 2.71 mm
    for axis, value in zip("xyz", (0.97, 0.91, 0.52)):
        assert m["rmse_m"][axis] == pytest.approx(value * MM, rel=0.1), (axis, m["rmse_m"])
    first, second = m["faults"]
    assert first["max_position_error_m"] == pytest.approx(1.60 * MM, rel=0.15)
    assert second["max_position_error_m"] == pytest.approx(3.18 * MM, rel=0.15)
    assert second["steady_yaw_rate_radps"] == pytest.approx(-3.530, abs=0.01)
    assert first["diagnosis_delay_s"] == pytest.approx(0.038, abs=0.01)
    assert second["diagnosis_delay_s"] == pytest.approx(0.15, abs=0.06)  # 0.94 s before the thrust weight


@pytest.mark.slow
@pytest.mark.parametrize(
    ("tag", "overrides", "false_alarms", "yaw_rate_radps", "equilibrium_radps"),
    [
        ("mass+10", "{mass_kg: 0.8987}", 0, -4.210, -4.171),
        ("mass-10", "{mass_kg: 0.7353}", 0, -2.852, -2.783),
        # false alarms: measured 2 and 3 before a reported rotor re-armed only after 1 s and a rotor commanded
        # below the informative thrust stopped raising events; 0 now
        ("inertia+20", "{inertia_kgm2: {xx: 0.00516, yy: 0.0054, zz: 0.00828}}", 0, -3.522, -3.473),
        ("yaw-20", "{torque_coefficient_m: 0.00704}", 0, None, None),
    ],
)
@pytest.mark.truth("regression", "the README's plant-mismatch rows")
def test_fig4_noisy_with_a_mismatched_plant(tmp_path, tag, overrides, false_alarms, yaw_rate_radps, equilibrium_radps):
    """The mismatch rows of "Real actuators": fig4_noisy with plant: {vehicle_overrides: ...}."""
    text = load_scenario("fig4_noisy").path.read_text()
    assert "plant: {rate_hz: 1000.0}" in text
    path = tmp_path / f"fig4_noisy_{tag}.yaml"
    path.write_text(text.replace("plant: {rate_hz: 1000.0}", f"plant: {{rate_hz: 1000.0, vehicle_overrides: {overrides}}}"))
    scenario = load_scenario(path)
    run = run_scenario(scenario, FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False))
    m = run_metrics(run)
    assert not m["diverged"]
    assert len(m["false_alarms"]) == false_alarms
    second = m["faults"][1]
    if yaw_rate_radps is not None:
        assert second["steady_yaw_rate_radps"] == pytest.approx(yaw_rate_radps, abs=0.01)
        assert second["equilibrium_yaw_rate_radps"] == pytest.approx(equilibrium_radps, abs=0.002)
    else:  # a yaw-torque error is not a fault: the disturbance observer takes it up. The healthy rotors 2 and 4 are
        # read to 0.005 (measured 0.0008 / -0.0015; fitted into m_hat instead, rotor 4's read 0.20 high after the
        # second fault); the faulted 1 and 3 keep what lies along their own directions (-0.041 / +0.021)
        error = np.abs(second["diagnosis_steady_error"])
        assert error[[1, 3]].max() < 0.005 and error[[0, 2]].max() < 0.05


@pytest.mark.slow
@pytest.mark.truth("regression", "the README's telemetry-rate rows over SITL")
def test_fig4_imu160_and_imu100_over_sitl(tmp_path):
    """The 'sim sitl' column of the telemetry-rates table. Lockstep is declared to the companion, which
    then runs the NMPC without its wall-clock budget: the flight does not move with the machine's load."""
    m = fly_sitl("fig4_imu160", tmp_path / "imu160", echo=lambda *_: None, timeout_s=300.0)
    assert not m["diverged"] and m["false_alarms"] == []
    assert max(m["rmse_m"].values()) < 1.5 * MM, m["rmse_m"]  # measured 0.83 / 0.80 / 0.98 mm
    first, second = m["faults"]
    assert first["max_position_error_m"] < 4 * MM and second["max_position_error_m"] < 6 * MM  # 1.7 / 3.1 mm
    assert second["steady_yaw_rate_radps"] == pytest.approx(-3.527, abs=0.01)
    a = m["sitl"]["autopilot"]
    assert a["cycles"] == 3200 and a["lockstep_timeouts"] == 0
    m = fly_sitl("fig4_imu100", tmp_path / "imu100", echo=lambda *_: None, timeout_s=300.0)
    assert not m["diverged"] and m["false_alarms"] == []  # it diverged at 2.0 s on the uniform grid
    # measured 4.0 / 4.6 mm, no update cut (before lockstep was declared, the wall-clock budget cut
    # updates on a loaded machine and the degraded mode flew them: 104-177 / 277 mm at load average 2-5)
    log = (tmp_path / "imu100" / "companion.log").read_text()
    cuts = int(re.search(r"nmpc_budget_cycles\s+(\d+)", log).group(1))
    inconsistencies = int(re.search(r"inconsistencies\s+(\d+)", log).group(1))  # 13-27 with a 20 ms carried witness
    first, second = (f["max_position_error_m"] for f in m["faults"])
    print(json.dumps({"imu100_budget_cuts": cuts, "imu100_max_error_after_faults_m": [first, second]}))
    assert cuts == 0 and inconsistencies == 0 and first < 0.008 and second < 0.01, (cuts, inconsistencies, first, second)
    assert m["faults"][1]["steady_yaw_rate_radps"] == pytest.approx(-3.5, abs=0.05)
    assert m["sitl"]["autopilot"]["lockstep_timeouts"] == 0
