"""The position-aware equilibrium objective: J = omega_3^2 + beta sum(f^2) + w_r r^2 (vehicle
``equilibrium.circle_radius_weight``), r = g tan(alpha) / psidot^2 the circle the centre of mass flies."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import ConfigError, EquilibriumObjective, default_path, load_vehicle, override_vehicle
from companion.equilibrium import EquilibriumSolver, circle_radius, table_key

WEIGHT = 1.0e4  # (rad/s)^2 per m^2: a 1 cm circle costs (1 rad/s)^2


@pytest.fixture(scope="module")
def paper_vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def wide_gyro():
    return load_vehicle(default_path("vehicle").parent / "clover42_2000dps.yaml")


def radius(eq, vehicle):
    return eq.circle_radius_m(vehicle.gravity_mps2)


def assert_is_equilibrium(solver, eq):
    res = solver.residual(eq)
    assert np.max(np.abs(res)) < 1e-6, res
    u = np.array(eq.thrust_n)
    v = solver.vehicle
    assert np.all(u >= v.thrust_min_n - 1e-12) and np.all(u <= v.thrust_max_n + 1e-12)


def test_the_packaged_vehicles_fly_the_paper_objective_and_the_weight_is_validated(paper_vehicle, tmp_path):
    assert paper_vehicle.equilibrium == EquilibriumObjective(circle_radius_weight=0.0)
    with pytest.raises(ConfigError, match=r"equilibrium.circle_radius_weight'.*>= 0"):
        override_vehicle(paper_vehicle, {"equilibrium": {"circle_radius_weight": -1.0}}, "test.yaml")
    with pytest.raises(ConfigError, match=r"equilibrium.radius'.*unknown key"):
        override_vehicle(paper_vehicle, {"equilibrium": {"radius": 1.0}}, "test.yaml")
    # the weight is part of the table's content hash: a changed weight builds another table
    weighted = override_vehicle(paper_vehicle, {"equilibrium": {"circle_radius_weight": WEIGHT}}, "test.yaml")
    assert weighted.equilibrium.circle_radius_weight == WEIGHT
    assert table_key(weighted) != table_key(paper_vehicle)
    assert table_key(dataclasses.replace(paper_vehicle)) == table_key(paper_vehicle)


def test_circle_radius_is_g_tan_tilt_over_spin_squared():
    g = 9.81
    assert circle_radius(0.0, 0.0, 3.0, g) == 0.0  # level
    assert circle_radius(0.0, 0.0, 0.0, g) == 0.0  # level hover
    assert circle_radius(0.1, 0.0, 0.0, g) == math.inf  # tilted without spin: accelerates sideways
    alpha = math.acos(math.cos(0.05) * math.cos(0.03))
    assert circle_radius(0.05, 0.03, -3.479, g) == pytest.approx(g * math.tan(alpha) / 3.479**2, rel=1e-12)


def test_weight_zero_is_the_paper_s_tilted_optimum_and_a_weight_picks_the_level_spin(paper_vehicle):
    """Fig. 4's second fault: the paper's optimum is tilted by 0.072 rad at -3.479 rad/s and circles
    5.8 cm; the level spin (f3 = m3 u_max, analytic) at -3.4978 rad/s holds its position."""
    m = (0.6, 1.0, 0.1, 1.0)
    paper = EquilibriumSolver(paper_vehicle, circle_radius_weight=0.0)
    eq = paper.solve(m)
    assert eq == EquilibriumSolver(paper_vehicle).solve(m)  # the vehicle's weight is 0
    assert eq.class_letter == "b" and eq.rate_radps[2] == pytest.approx(-3.479, abs=5e-4)
    assert math.acos(math.cos(eq.roll_rad) * math.cos(eq.pitch_rad)) == pytest.approx(0.072, abs=1e-3)
    assert radius(eq, paper_vehicle) == pytest.approx(0.058, abs=1e-3)

    weighted = EquilibriumSolver(paper_vehicle, circle_radius_weight=WEIGHT)
    level = weighted.solve(m)
    k, d3 = paper_vehicle.torque_coefficient_m, paper_vehicle.drag_diag[2]
    level_spin = k * (4 * 0.1 * paper_vehicle.thrust_max_n - paper_vehicle.mass_kg * paper_vehicle.gravity_mps2) / d3
    assert level.class_letter == "b"
    assert level.rate_radps[2] == pytest.approx(level_spin, abs=1e-3)  # -3.4978
    assert radius(level, paper_vehicle) < 1e-3
    assert_is_equilibrium(weighted, level)
    # the trade: a little more spin for a circle 60 times smaller; the weighted cost is the least
    assert abs(level.rate_radps[2]) > abs(eq.rate_radps[2])
    assert level.cost <= eq.cost + WEIGHT * radius(eq, paper_vehicle) ** 2


def test_rotor_1_lost_the_weight_picks_the_spin_of_least_radius(wide_gyro):
    """Rotor 1 lost: the paper's optimum spins at 6.84 rad/s tilted by 0.23 rad (a 47 mm circle).
    With u_min = 0 the level spin f1 = f2 = 0, f3 = f4 = M g / 2 at k M g / d3 = 7.05 rad/s has
    radius 0 and is what the weight picks. With the Clover's u_min = 0.141 N, rotor 2 cannot go to
    zero and its torque needs the gyroscopic moment of a tilt: the least radius then has rotor 2 at
    u_min, and the weight picks it."""
    m = (0.0, 1.0, 1.0, 1.0)
    g, k, d3 = wide_gyro.gravity_mps2, wide_gyro.torque_coefficient_m, wide_gyro.drag_diag[2]
    weight_n = wide_gyro.mass_kg * g
    paper = EquilibriumSolver(wide_gyro, circle_radius_weight=0.0).solve(m)
    assert paper.class_letter == "b" and paper.rate_radps[2] == pytest.approx(6.84, abs=0.01)
    assert radius(paper, wide_gyro) == pytest.approx(0.047, abs=1e-3)

    idle_free = dataclasses.replace(wide_gyro, thrust_min_n=0.0)
    # a trade, continuous in the weight: the spin falls to first order in the tilt, the radius term
    # rises to second order, so the optimum approaches the level spin as the weight grows
    near = EquilibriumSolver(idle_free, circle_radius_weight=WEIGHT).solve(m)
    assert radius(near, idle_free) < 0.006 and near.rate_radps[2] == pytest.approx(k * weight_n / d3, rel=0.01)
    level = EquilibriumSolver(idle_free, circle_radius_weight=100 * WEIGHT).solve(m)
    assert level.rate_radps[2] == pytest.approx(k * weight_n / d3, rel=1e-3)  # 7.05 rad/s
    assert radius(level, idle_free) < 1e-4
    assert level.thrust_n[2:] == pytest.approx((weight_n / 2, weight_n / 2), rel=1e-3)
    # the paper's objective on the same vehicle still tilts
    assert radius(EquilibriumSolver(idle_free, circle_radius_weight=0.0).solve(m), idle_free) > 0.03

    solver = EquilibriumSolver(wide_gyro, circle_radius_weight=WEIGHT)
    least = solver.solve(m)
    assert least.class_letter == "b"
    assert least.thrust_n[1] == pytest.approx(wide_gyro.thrust_min_n, abs=1e-9)
    assert radius(least, wide_gyro) < 0.6 * radius(paper, wide_gyro)  # 27.6 mm against 47.2 mm
    assert_is_equilibrium(solver, least)
    # no feasible spin nearby has a smaller radius: the tilt is what rotor 2's torque at u_min needs
    for dphi, dth in ((0.01, 0.0), (-0.01, 0.0), (0.0, 0.01), (0.0, -0.01)):
        f = solver.effective_thrust(least.roll_rad + dphi, least.pitch_rad + dth, least.yaw_rate_radps)
        assert (
            np.any(f < np.array(m) * wide_gyro.thrust_min_n - 1e-9)
            or np.any(f > np.array(m) * wide_gyro.thrust_max_n)
            or (
                circle_radius(least.roll_rad + dphi, least.pitch_rad + dth, least.yaw_rate_radps, g)
                >= radius(least, wide_gyro) - 1e-4
            )
        )


@pytest.mark.parametrize("m", [(0.0, 0.0, 1.0, 1.0), (0.1, 1.0, 0.3, 1.0), (0.3, 1.0, 0.1, 1.0), (0.5, 0.7, 0.2, 0.9)])
def test_weighted_optima_are_equilibria_no_worse_than_the_paper_s_on_the_weighted_cost(wide_gyro, m):
    paper = EquilibriumSolver(wide_gyro, circle_radius_weight=0.0).solve(m)
    solver = EquilibriumSolver(wide_gyro, circle_radius_weight=WEIGHT)
    eq = solver.solve(m)
    assert eq.exists == paper.exists
    if not eq.exists:
        return
    assert_is_equilibrium(solver, eq)
    paper_cost = paper.cost + WEIGHT * radius(paper, wide_gyro) ** 2  # omega_3^2 + beta sum(f^2) + w_r r^2
    assert eq.cost <= paper_cost + 1e-6
    assert radius(eq, wide_gyro) <= radius(paper, wide_gyro) + 1e-9
