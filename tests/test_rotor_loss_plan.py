"""The planned manoeuvre after a complete rotor loss (companion/rotor_loss/): the plans obey the
shared model and their limits, end on the least-circle relaxed hover, and the tracker flies them."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion import model
from companion.equilibrium.solver import circle_radius, solve_equilibrium
from companion.rotor_loss.cache import PLAN_SETTINGS, load_transitions, lost_rotors_with_hover
from companion.rotor_loss.tracker import TransitionTracker
from firmware_bridge.rotations import quaternion_multiply, rotation_matrix
from sim.plant import Fault, Plant
from sim.scenario import load_scenario

pytestmark = pytest.mark.slow  # every test flies or checks the IPOPT rotor-loss plans (about 30 s to build)


@pytest.fixture(scope="module")
def wide():
    return load_scenario("rotor_loss_1").vehicle  # the 2000 deg/s Clover


@pytest.fixture(scope="module")
def plans(wide):
    return load_transitions(wide)


def dead(rotor):
    m = np.ones(4)
    m[rotor - 1] = 0.0
    return m


def test_every_single_loss_of_the_2000dps_clover_has_a_plan_and_the_paper_s_vehicle_none(plans, wide, vehicle):
    assert sorted(plans) == [1, 2, 3, 4] and all(plans[r].rotor == r for r in plans)
    assert lost_rotors_with_hover(vehicle) == []  # 250 deg/s: the spin is beyond its gyro (a descent)


@pytest.mark.parametrize("rotor", [1, 2, 3, 4])
def test_a_plan_obeys_the_model_and_its_limits(plans, wide, rotor):
    p = plans[rotor]  # rotors 2 and 4 are half-turned copies of 1 and 3: they must obey the model too
    steps = [np.asarray(model.rk4_step(p.states[k], p.thrust_n[k], dead(rotor), p.dt_s, wide)).ravel() - p.states[k + 1]
             for k in range(len(p.thrust_n))]
    assert np.max(np.abs(steps)) < 1e-6
    assert np.all(p.thrust_n >= wide.thrust_min_n - 1e-6) and np.all(p.thrust_n <= wide.thrust_max_n + 1e-6)
    hold = p.hold_intervals
    assert hold * p.dt_s == pytest.approx(PLAN_SETTINGS["delay_s"])
    assert np.allclose(p.thrust_n[:hold], wide.hover_thrust_n)
    assert np.max(np.abs(p.states[:, model.RATE])) <= PLAN_SETTINGS["rate_fraction"] * wide.gyro_limit_radps + 1e-6
    tilt = np.arccos(np.clip(1 - 2 * (p.states[:, 10] ** 2 + p.states[:, 11] ** 2), -1, 1))
    assert np.max(tilt) <= PLAN_SETTINGS["tilt_limit_rad"] + 1e-6
    assert p.peak_m == pytest.approx(np.max(np.linalg.norm(p.states[:, model.POSITION], axis=1)))
    assert p.peak_m < 0.2  # measured 0.153 m


@pytest.mark.parametrize("rotor", [1, 3])
def test_a_plan_ends_on_the_least_circle_relaxed_hover_about_the_hold_point(plans, wide, rotor):
    p = plans[rotor]
    x, u = p.states[-1], p.thrust_n[-1]
    xdot = np.asarray(model.state_derivative(x, u, dead(rotor), wide)).ravel()
    assert np.max(np.abs(xdot[model.RATE])) < 1e-6 and abs(xdot[5]) < 1e-6  # rates and height held
    spin = rotation_matrix(x[model.QUATERNION]) @ x[model.RATE]
    assert np.hypot(spin[0], spin[1]) < 1e-6 and spin[2] == pytest.approx(p.spin_radps)
    a = xdot[model.VELOCITY][:2]
    centre = x[:2] + a / p.spin_radps**2
    assert np.hypot(*centre) < 1e-6
    least = solve_equilibrium(dead(rotor), wide, circle_radius_weight=1e7)
    r = circle_radius(least.roll_rad, least.pitch_rad, least.yaw_rate_radps, wide.gravity_mps2)
    assert r == pytest.approx(0.0276, abs=2e-4)  # g tan(0.135 rad) / 6.94^2: u_min on the diagonal partner
    assert np.hypot(*x[:2]) == pytest.approx(r, rel=0.01)
    assert abs(p.spin_radps) == pytest.approx(abs(least.yaw_rate_radps), rel=0.01)


@pytest.mark.parametrize("start_s", [0.02, 0.03])
def test_the_tracker_flies_the_plan_from_its_start_and_holds_the_circle(plans, wide, start_s):
    p = plans[1]
    tracker = TransitionTracker(p, wide, control_period_s=0.005)
    plant = Plant(wide, rate_hz=1000.0, faults=(Fault(0.0, 1, 0.0),))
    hold = np.array([0.0, 0.0, 1.0])
    plant.reset(0.0, model.hover_state(hold))
    u, t, errors = np.full(4, wide.hover_thrust_n), 0.0, []
    while t < 6.0 - 1e-9:
        x = plant.state
        if t >= start_s - 1e-9:
            if not tracker.started:
                tracker.start(t, x, hold)
            u = tracker.command(t, x)
            assert np.all(np.isfinite(u)) and np.all(u >= wide.thrust_min_n) and np.all(u <= wide.thrust_max_n)
        for _ in range(5):
            plant.step(u, 0.001)
        t += 0.005
        errors.append((t, float(np.linalg.norm(plant.state[model.POSITION] - hold))))
    e = np.array(errors)
    peak = e[:, 1].max()
    # measured 0.154 m on time against the plan's 0.153; 0.263 m when the hover thrust was held open loop
    # 10 ms longer than planned (the tilt it leaves is what the plan must then undo)
    assert peak <= (p.peak_m + 0.005 if start_s == 0.02 else 0.3)
    last = e[e[:, 0] > 4.0, 1]
    assert math.sqrt(np.mean(last**2)) == pytest.approx(np.hypot(*p.states[-1, :2]), abs=0.002)


@pytest.mark.parametrize("plan_time_s", [0.013, 0.02, 0.031, 0.047])
def test_the_tracker_starts_at_the_plan_time_the_vehicle_is_at_to_the_millisecond(plans, wide, plan_time_s):
    """A vehicle on the plan between its 20 ms nodes (the plan's state there, yawed and moved) is started at
    that plan time, not at the nearest node: half an interval off moved the flown peak by 40-60 mm."""
    tracker = TransitionTracker(plans[1], wide, control_period_s=0.005)
    x = tracker._continued(plan_time_s)
    x[model.POSITION] += (1.0, -2.0, 3.0)
    x[model.QUATERNION] = quaternion_multiply([math.cos(0.35), 0.0, 0.0, math.sin(0.35)], x[model.QUATERNION])  # yawed 0.7 rad
    assert tracker.start(5.0, x, (1.0, -2.0, 3.0)) == pytest.approx(plan_time_s, abs=1e-3)
    x_ref, _, _ = tracker.reference(5.0)
    assert np.allclose(x_ref[model.RATE], x[model.RATE], atol=0.05)
    assert abs(np.dot(x_ref[model.QUATERNION], x[model.QUATERNION])) == pytest.approx(1.0, abs=1e-3)  # yaw aligned


@pytest.mark.parametrize("rotor", [1, 4])  # spinning either way
def test_the_held_relaxed_hovers_are_equilibria_of_their_yaw_drag_and_spin_slower_with_more(plans, wide, rotor):
    p = plans[rotor]
    family = TransitionTracker(p, wide, control_period_s=0.005).final
    members, start = family.members, family.start
    # the model's own drag: the plan's end (which weighs its circle against the peak, so the least circle
    # lies 0.2 mm away on the one-parameter family of relaxed hovers with the partner at u_min)
    assert start.yaw_drag_nms == wide.drag_diag[2] and start.spin_radps == pytest.approx(p.spin_radps, rel=1e-4)
    assert np.hypot(*start.state[:2]) <= np.hypot(*p.states[-1, :2]) + 1e-9
    assert np.allclose(start.state, p.states[-1], atol=1e-2)  # measured: 5.4e-3 rad/s on the x rate
    for h in members:
        v = dataclasses.replace(wide, rotational_drag_nms=dataclasses.replace(wide.rotational_drag_nms, z=h.yaw_drag_nms))
        xdot = np.asarray(model.state_derivative(h.state, h.thrust_n, dead(rotor), v)).ravel()
        assert np.max(np.abs(xdot[model.RATE])) < 1e-6 and abs(xdot[5]) < 1e-6
        spin = rotation_matrix(h.state[model.QUATERNION]) @ h.state[model.RATE]
        assert np.hypot(spin[0], spin[1]) < 1e-6 and spin[2] == pytest.approx(h.spin_radps)
        partner = {1: 2, 4: 3}[rotor]
        assert h.thrust_n[partner - 1] == pytest.approx(wide.thrust_min_n)  # the diagonal partner rests on u_min
        others = [i for i in range(4) if i + 1 not in (rotor, partner)]
        assert not h.gain[[rotor - 1, partner - 1]].any() and h.gain[others].all(axis=1).all()  # the other two regulate
    speeds = [abs(h.spin_radps) for h in members]
    assert all(a > b for a, b in zip(speeds, speeds[1:]))
    assert len({np.sign(h.spin_radps) for h in members}) == 1


@pytest.mark.parametrize("rotor", [1, 4])  # spinning either way
def test_a_vehicle_with_more_yaw_drag_than_the_model_holds_the_relaxed_hover_that_spins_as_it_does(plans, wide, rotor):
    """The plant has 40 % more yaw drag than the controller's model (rotor drag adds it in real air). Its
    spin settles where its drag balances the three rotors' reaction torque; the tracker holds the relaxed
    hover of that spin, on its circle, without a limit cycle (analytic: the equilibrium of eq. (10) with
    that drag; measured before: the error swung 0.04-0.31 m at a 2 s period on RotorPy)."""
    d3 = 1.4 * wide.drag_diag[2]
    plant_vehicle = dataclasses.replace(wide, rotational_drag_nms=dataclasses.replace(wide.rotational_drag_nms, z=d3))
    tracker = TransitionTracker(plans[rotor], wide, control_period_s=0.005)
    plant = Plant(plant_vehicle, rate_hz=1000.0, faults=(Fault(0.0, rotor, 0.0),))
    hold = np.array([0.0, 0.0, 1.0])
    plant.reset(0.0, model.hover_state(hold))
    u, t, rows = np.full(4, wide.hover_thrust_n), 0.0, []
    while t < 10.0 - 1e-9:
        x = plant.state
        if t >= 0.02 - 1e-9:
            if not tracker.started:
                tracker.start(t, x, hold)
            u = tracker.command(t, x)
        for _ in range(5):
            plant.step(u, 0.001)
        t += 0.005
        s = plant.state
        rows.append((t, np.linalg.norm(s[model.POSITION] - hold), (rotation_matrix(s[model.QUATERNION]) @ s[model.RATE])[2]))
    e = np.array(rows)
    late = e[e[:, 0] > 7.0]
    # the member of that drag, between the solved ones: its spin and circle by interpolation
    members = tracker.final.members
    drags = [h.yaw_drag_nms for h in members]
    spin = np.interp(d3, drags, [h.spin_radps for h in members])
    radius = np.interp(d3, drags, [np.hypot(*h.state[:2]) for h in members])
    assert np.mean(late[:, 2]) == pytest.approx(spin, rel=0.01)
    assert np.mean(late[:, 1]) == pytest.approx(radius, abs=0.005)
    assert np.std(late[:, 1]) < 0.003  # held, not swinging
