"""Emergency descent: the compiled descent search, the table's descent nodes and their interpolation,
the companion's EMERGENCY DESCENT status and STATUSTEXT, and the descent flights' touchdown bar."""

from __future__ import annotations

import dataclasses
import io
import math
import time

import numpy as np
import pytest
from fakes import RecordingLink, recorded_updates
from pymavlink.dialects.v20 import common as mavlink

from companion.app import AppSettings, CompanionApp, format_report
from companion.config import load_vehicle
from companion.controller import CycleReport, DescentStarted, Mode, MotorsCut
from companion.equilibrium import EquilibriumSolver, load_table, solve_descent
from companion.equilibrium.descent import TABLE_GYRO_MARGIN_RADPS, TABLE_SEARCH, max_weight_descents
from companion.equilibrium.kernels import NODE_LAYOUT
from firmware_bridge import telemetry
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample

VEHICLE = load_vehicle()
SMALL_AXIS = (0.0, 0.1, 0.16, 0.2, 0.6, 1.0, 1.2)  # as tests/test_reference_table.py: built in seconds


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    """The small table, built in a cache of its own; the flights below use the suite's shipped table."""
    mp = pytest.MonkeyPatch()
    mp.setenv("FTC_CACHE_DIR", str(tmp_path_factory.mktemp("ftc-cache")))
    try:
        return load_table(VEHICLE, axis=SMALL_AXIS, workers=2, progress=False)
    finally:
        mp.undo()


def _margined(vehicle=VEHICLE):
    """The vehicle whose gyro range the table's descents keep to."""
    return dataclasses.replace(vehicle, gyro_limit_radps=vehicle.gyro_limit_radps - TABLE_GYRO_MARGIN_RADPS)


# ------------------------------------------------------------------ the compiled search


def test_the_compiled_level_descent_is_the_analytic_one():
    # rotors 1 and 3 (the front pair) at 10 %: level, no spin, four equal thrusts at 0.1 u_max
    r = max_weight_descents([(0.1, 1.0, 0.1, 1.0)], VEHICLE)
    analytic = VEHICLE.gravity_mps2 - 4 * 0.1 * VEHICLE.thrust_max_n / VEHICLE.mass_kg
    assert r["acceleration_mps2"][0] == pytest.approx(analytic, abs=1e-6)
    assert r["yaw_rate_radps"][0] == 0.0
    assert r["effective_thrust_n"][0] == pytest.approx([0.1 * VEHICLE.thrust_max_n] * 4, abs=1e-6)


def test_the_compiled_search_agrees_with_the_bisection():
    patterns = [
        (0, 1, 1, 1),
        (0, 0, 1, 1),
        (0.04, 0.2, 1, 1),
        (0.12, 0.45, 0.08, 1),
        (0, 1, 0, 1),
        (1, 0, 0.04, 1),
        (0.3, 1, 1, 1),
    ]
    r = max_weight_descents(patterns, VEHICLE)
    for k, m in enumerate(patterns):
        d = solve_descent(m, VEHICLE)  # smallest a by scan and bisection, 0.005 m/s^2 tolerance
        if d is None:
            assert math.isnan(r["acceleration_mps2"][k]), m
            continue
        # the maximum weight is exact: never above the bisection's a, below it by its tolerance at most
        assert d.acceleration_mps2 - 0.006 <= r["acceleration_mps2"][k] <= d.acceleration_mps2 + 1e-9, m


def test_a_gyro_margin_costs_acceleration():
    a = max_weight_descents([(0, 1, 1, 1)], VEHICLE)["acceleration_mps2"][0]
    b = max_weight_descents([(0, 1, 1, 1)], VEHICLE, gyro_margin_radps=TABLE_GYRO_MARGIN_RADPS)["acceleration_mps2"][0]
    assert b > a + 0.05
    assert b == pytest.approx(solve_descent((0, 1, 1, 1), _margined()).acceleration_mps2, abs=0.006)


# ------------------------------------------------------------------ the table's descent nodes


def test_descent_nodes_are_the_descending_equilibrium(table):
    """Every (c)/(d) node holds its descent (a as solve_descent finds it) or, where none exists, nothing of
    its own (source 'none'); the stored state is an equilibrium of eq. (8) at gravity g - a within the bounds."""
    values = table.values.reshape(-1, table.values.shape[-1])
    axis = np.array(SMALL_AXIS)
    grid = np.stack(np.meshgrid(axis, axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 4)
    cls = values[:, NODE_LAYOUT["class_code"].start]
    own = values[:, NODE_LAYOUT["own_solution"].start]
    a = values[:, NODE_LAYOUT["descent_mps2"].start]
    assert np.all(a[cls <= 1] <= 0.0)  # hover nodes: a <= 0 (minus the margin, next to descents)
    assert np.any(a[cls <= 1] < 0.0)
    descents, nothing = np.flatnonzero((cls >= 2) & (own == 1)), np.flatnonzero(own == 0)
    assert len(descents) > 100 and len(nothing) > 10
    assert np.all(a[descents] > 0.0)
    rng = np.random.default_rng(7)
    for k in rng.choice(descents, 8, replace=False):
        m = grid[k]
        ref = table.query(m)
        assert ref.descent and ref.source == "exact" and ref.descent_mps2 == a[k], m
        d = solve_descent(m, _margined())
        # the same a as the bisection, or (the exact maximum where the bisection's attitude grid misses a
        # thin feasible set) a little less; the state below proves it feasible
        # (the table's coarser search: up to 0.01 above)
        assert d is not None and d.acceleration_mps2 - 0.02 <= ref.descent_mps2 <= d.acceleration_mps2 + 0.01, m
        lighter = dataclasses.replace(VEHICLE, gravity_mps2=VEHICLE.gravity_mps2 - ref.descent_mps2)
        eq = dataclasses.replace(
            d.equilibrium, roll_rad=ref.roll_rad, pitch_rad=ref.pitch_rad, rate_radps=ref.rate_radps, thrust_n=ref.thrust_n
        )
        assert np.max(np.abs(EquilibriumSolver(lighter).residual(eq))) < 1e-6, m
        assert abs(ref.rate_radps[2]) <= VEHICLE.gyro_limit_radps - TABLE_GYRO_MARGIN_RADPS + 1e-6
        assert all(VEHICLE.thrust_min_n <= u <= VEHICLE.thrust_max_n for u in ref.thrust_n)
    for k in rng.choice(nothing, 4, replace=False):
        assert solve_descent(grid[k], _margined()) is None, grid[k]
        assert table.query(grid[k]).source == "none"


def test_a_cell_between_a_hover_and_a_descent_interpolates_the_acceleration(table):
    """Rotor 1 from 0 (a descent node, class c) to 0.1 (a hover node, class b): the interpolated a is the
    linear estimate of g - W_max / M between the descent's a and minus the hover's margin; a descent
    where it is positive, a hover beyond its zero, continuous across it."""
    lo, hi = table.query((0, 1, 1, 1)), table.query((0.1, 1, 1, 1))
    assert lo.descent and not hi.descent and hi.class_letter == "b"
    axis = list(SMALL_AXIS)
    node = table.values[axis.index(0.1), axis.index(1.0), axis.index(1.0), axis.index(1.0)]
    margin = node[NODE_LAYOUT["descent_mps2"].start]  # minus the hover's acceleration margin
    assert margin < 0.0
    a_hover = -max_weight_descents([(0.1, 1, 1, 1)], VEHICLE, **TABLE_SEARCH)["margin_mps2"][0]
    assert -margin == pytest.approx(a_hover, abs=1e-9)
    xs = np.linspace(0.0, 0.1, 41)
    refs = [table.query((x, 1, 1, 1)) for x in xs]
    a = np.array([r.descent_mps2 for r in refs])
    linear = lo.descent_mps2 * (0.1 - xs) / 0.1 + margin * xs / 0.1
    assert a == pytest.approx(np.maximum(0.0, linear), abs=1e-9)
    edge = lo.descent_mps2 / (lo.descent_mps2 - margin) * 0.1
    assert all(r.descent and r.class_letter in "cd" for x, r in zip(xs, refs) if x < edge - 1e-9)
    assert all(not r.descent and r.class_letter == "b" for x, r in zip(xs, refs) if x > edge + 1e-9)
    w3 = np.array([r.rate_radps[2] for r in refs])
    assert np.max(np.abs(np.diff(w3))) < 0.5  # continuous: no jump between the hover's spin and the descent's


# ------------------------------------------------------------------ the companion says so


class _DescendingController:
    """Hover thrust; its emergency descent starts at ``start_s`` and its motors are cut at ``cut_s``, reported
    as FaultTolerantController.cycle reports them (the event once, the state while it lasts)."""

    def __init__(self, start_s, cut_s=math.inf):
        self.start_s, self.cut_s, self.descent_started = start_s, cut_s, False
        self.repeat_cut = False

    def engage(self, position_m, keep_diagnosis=False):
        pass

    def after_command(self):
        pass

    def cycle(self, imu, attitude, position, inputs):
        t, events = imu.time_s, []
        if t >= self.start_s and not self.descent_started:
            self.descent_started = True
            events.append(DescentStarted(t, 3.72))
        cut = self.cut_s if t >= self.cut_s else None
        if cut is not None and (t - self.cut_s < 0.005 or self.repeat_cut):
            events.append(MotorsCut(cut))
        report = CycleReport(t, Mode.DESCENT if self.descent_started else Mode.NMPC, equilibrium="c",
                             descent_acceleration_mps2=3.72 if self.descent_started else None, motors_cut_s=cut,
                             events=tuple(events))
        return np.full(4, VEHICLE.hover_thrust_n), report


def _app(controller) -> CompanionApp:
    """A companion app around ``controller`` with a recording link, engaging at once, no status period."""
    app = CompanionApp(
        AppSettings(
            vehicle=VEHICLE,
            engage_immediately=True,
            status_period_s=0.0,
            control_period_s=0.005,
            min_imu_rate_hz=0.0,
            lockstep=True,  # samples are fed as fast as the test runs: a lockstep feed
            read_failsafe_params=False,
        ),
        controller,
        out=io.StringIO(),
    )
    app.link = RecordingLink()
    return app


def test_an_emergency_descent_is_sent_once_as_an_emergency_statustext_and_shown_in_the_status_line():
    controller = _DescendingController(start_s=0.0525)
    app = _app(controller)
    for k in range(1, 41):
        t = 0.005 * k
        for msg in (
            telemetry.encode_local_position_ned(PositionSample(t, np.array([0.0, 0.0, 5.0]), np.zeros(3))),
            telemetry.encode_attitude_quaternion(AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.zeros(3))),
            telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, VEHICLE.gravity_mps2]), np.zeros(3))),
        ):
            if msg.get_type() == "HIGHRES_IMU":
                app._note_imu_stamp(t)
            app._on_message(msg, time.perf_counter())
    texts = [(m.severity, m.text) for m in app.link.sent if m.get_type() == "STATUSTEXT"]
    assert len(texts) == 1 and texts[0][0] == mavlink.MAV_SEVERITY_EMERGENCY and "EMERGENCY DESCENT" in texts[0][1]
    assert app.summary.emergency_descents == 1 and app.summary.emergency_descent_time_s == pytest.approx(0.055)
    out = io.StringIO()
    app.out = out
    app._print_status()
    assert "EMERGENCY DESCENT a=3.72 m/s^2" in out.getvalue()
    assert not any("EMERGENCY" in part for part in format_report(CycleReport(1.0, equilibrium="b")))


# ------------------------------------------------------------------ the bar: touchdown from 5 m


@pytest.mark.slow
@pytest.mark.parametrize("scenario_name, true_m", [("descent_rotor1", (0, 1, 1, 1)), ("descent_front_pair", (0.1, 1, 0.1, 1))])
@pytest.mark.truth("analytic", "touchdown at sqrt(2 a h): a level front-pair descent's a = g - 0.4 u_max / m in closed form; rotor 1's a from the equilibrium solver (a regression figure) and below free fall")
def test_the_descent_touches_down_at_the_equilibrium_speed(scenario_name, true_m):
    """From 5 m, faults at once in a hover, real diagnosis: the touchdown vertical speed within 10 % of the
    true fault's descending equilibrium, sqrt(2 a h), h descended from the moment the descent starts (the
    diagnosis delay and the 0.05 s confirmation before it, in which the vehicle falls a few centimetres,
    are not counted in h; the speed gained in them is in the touchdown speed), and tilt <= 0.7 rad."""
    from companion.ftc import FaultTolerantController
    from sim.metrics import run_metrics
    from sim.runner import run_scenario
    from sim.scenario import load_scenario

    scenario = load_scenario(scenario_name)
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    m = run_metrics(run_scenario(scenario, controller))
    td, d = m["touchdown"], m["descent"]
    assert td is not None and d is not None
    v = scenario.vehicle
    if true_m == (0.1, 1, 0.1, 1):  # level, no spin, four equal thrusts of 0.1 u_max: in closed form
        a = v.gravity_mps2 - 4 * 0.1 * v.thrust_max_n / v.mass_kg
    else:  # the equilibrium solver's (a regression figure); a descent, slower than a free fall
        a = solve_descent(true_m, v).acceleration_mps2
        assert 0.0 < a < v.gravity_mps2
    assert 1.0 < d["start_time_s"] < 1.2  # after the fault at 1 s: diagnosis and confirmation
    h = d["height_descended_m"]
    assert 4.9 < h <= 5.0
    bar = math.sqrt(2 * a * h)
    assert td["vertical_speed_mps"] == pytest.approx(bar, rel=0.10), (td, d)
    assert td["vertical_speed_mps"] < 0.75 * d["free_fall_touchdown_speed_mps"]
    assert td["tilt_rad"] <= 0.7, td
    assert controller.status()["emergency_descent"] > 0.0


@pytest.mark.slow
@pytest.mark.truth("regression", "the solver's own updates: none unsolved after the descent's onset; without the refinement, many")
def test_the_descents_nmpc_keeps_its_solution_by_refining_the_continuation():
    """In the emergency descent no equilibrium holds and the thrusts ride their bounds: one continuation
    step per period lost the solution (||F|| from ~10 to 1e4 in one update) and the update was rejected
    47 times over 1.5-1.9 s, 18 of them unsolved. An update that ends above correction_residual is flown
    again from the previous solution in descent_refinement_steps x the steps: after the descent's first 0.05 s
    (its onset, which the refinement does not change), none unsolved and at most 2 rejected (measured 1)."""
    from companion.config import load_solver
    from companion.ftc import FaultTolerantController
    from sim.metrics import run_metrics
    from sim.runner import run_scenario
    from sim.scenario import load_scenario

    scenario = load_scenario("descent_front_pair")

    def failures(solver):
        controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, solver=solver, progress=False)
        updates = recorded_updates(controller)
        run = run_scenario(scenario, controller)
        after = run_metrics(run)["descent"]["start_time_s"] + 0.05
        late = [i for i in updates if i.time_s >= after]
        assert len(late) > 150  # the descent flown on the NMPC to the touchdown
        return (sum(i.recovery in ("corrector", "re-initialised") for i in late), sum(i.unsolved for i in late),
                sum(i.recovery == "refined" for i in late))

    solver = load_solver()
    assert solver.descent_refinement_steps > 1
    rejected, unsolved, refined = failures(solver)
    assert unsolved == 0 and rejected <= 2 and refined > 10, (rejected, unsolved, refined)
    rejected, unsolved, refined = failures(dataclasses.replace(solver, descent_refinement_steps=1))
    assert rejected > 20 and unsolved > 5 and refined == 0, (rejected, unsolved, refined)  # what it replaces


@pytest.mark.slow
@pytest.mark.truth("analytic", "motors cut: the touchdown is a free fall, sqrt(2 g h)")
def test_where_nothing_balances_the_motors_are_cut():
    """Rotors 1 and 3 lost at once (no hover, no descent): u_min on every rotor once the table has said so
    for 0.05 s, latched; the fall is a free fall with the least body rate (docs/fault-envelope.md)."""
    from companion.ftc import FaultTolerantController
    from sim.metrics import run_metrics
    from sim.runner import run_scenario
    from sim.scenario import load_scenario

    scenario = load_scenario("no_equilibrium_front_pair")
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    run = run_scenario(scenario, controller)
    m = run_metrics(run)
    assert m["descent"] is None and 1.05 < m["motors_cut_s"] < 1.2
    after = run.time_s >= m["motors_cut_s"]
    assert after.sum() > 100 and np.all(run.thrust_n[after] == VEHICLE.thrust_min_n)
    assert np.any(run.thrust_n[~after] > VEHICLE.thrust_min_n)
    td = m["touchdown"]
    assert td["vertical_speed_mps"] == pytest.approx(math.sqrt(2 * VEHICLE.gravity_mps2 * 5.0), rel=0.03)
    assert td["body_rate_radps"] < 6.0 and td["horizontal_speed_mps"] < 0.5, td
    assert "motors_cut" in controller.status()


def _fly(app, seconds, z=5.0):
    for k in range(1, round(seconds / 0.005) + 1):
        t = 0.005 * k
        for msg in (
            telemetry.encode_local_position_ned(PositionSample(t, np.array([0.0, 0.0, z]), np.zeros(3))),
            telemetry.encode_attitude_quaternion(AttitudeSample(t, np.array([1.0, 0, 0, 0]), np.zeros(3))),
            telemetry.encode_highres_imu(ImuSample(t, np.array([0.0, 0.0, VEHICLE.gravity_mps2]), np.zeros(3))),
        ):
            if msg.get_type() == "HIGHRES_IMU":
                app._note_imu_stamp(t)
            app._on_message(msg, time.perf_counter())


def test_a_motor_cut_is_sent_once_as_an_emergency_statustext():
    controller = _DescendingController(start_s=math.inf, cut_s=0.1)
    controller.repeat_cut = True  # the cut reported again on every cycle (as after re-engagements): the run's first is announced
    app = _app(controller)
    _fly(app, 0.2)
    texts = [(m.severity, m.text) for m in app.link.sent if m.get_type() == "STATUSTEXT"]
    assert texts == [(mavlink.MAV_SEVERITY_EMERGENCY, "FTC NO EQUILIBRIUM: MOTORS CUT t=0.1s")]
    assert app.summary.motors_cut_time_s == pytest.approx(0.1) and app.summary.emergency_descents == 0
    assert "NO EQUILIBRIUM: MOTORS CUT at t=0.10 s" in format_report(app.last_report)
