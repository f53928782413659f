"""The degraded mode's LQR about a dynamic equilibrium, flown alone on the plant (no NMPC).

Verified where the fault-tolerant controller uses it: the healthy hover, the first fault of
Fig. 4 (class a, no spin) and the second (class b, a relaxed hover spinning at -3.48 rad/s),
each from a start off the equilibrium in body rates and position.
"""

import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from companion import model
from companion.config import load_vehicle
from companion.equilibrium import load_table
from companion.equilibrium_lqr import EquilibriumLqr, _stabilising_care
from sim.plant import Fault, Plant

VEHICLE = load_vehicle()


@pytest.fixture(scope="module")
def table():
    return load_table(VEHICLE, progress=False)


@pytest.mark.parametrize("m", [(1.0, 1.0, 1.0, 1.0), (0.6, 1.0, 1.0, 1.0), (0.6, 1.0, 0.1, 1.0)])
def test_the_lqr_alone_recovers_and_holds_the_equilibrium(table, m):
    ref = table.query(np.array(m))
    lqr = EquilibriumLqr(VEHICLE)
    assert lqr.design(m, ref.rate_radps, ref.thrust_n, VEHICLE.mass_kg)
    plant = Plant(VEHICLE, 1000.0, 0.0, tuple(Fault(0.0, i + 1, mi) for i, mi in enumerate(m)))
    x0 = model.hover_state((0.1, -0.1, 1.0))
    x0[model.RATE] = np.array(ref.rate_radps) + (0.5, -0.5, 0.3)
    plant.reset(0.0, x0)
    worst = 0.0
    for _ in range(1600):  # 8 s at 200 Hz
        u = lqr.command(plant.state, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
        assert np.all(np.isfinite(u)) and np.all(u >= VEHICLE.thrust_min_n) and np.all(u <= VEHICLE.thrust_max_n)
        plant.step(u, 0.005)
        worst = max(worst, float(np.linalg.norm(plant.state[model.POSITION] - (0, 0, 1))))
    x = plant.state
    # rotor 3 saturates on the spinning one: the LQR settles 0.12 rad/s off its roll rate, on a
    # neighbouring equilibrium (no integral action), with the same yaw rate
    np.testing.assert_allclose(x[model.RATE], ref.rate_radps, atol=0.15)
    assert abs(x[8] - ref.rate_radps[2]) < 0.05
    assert abs(x[2] - 1.0) < 0.02
    # horizontally: the equilibrium's circle (5.8 cm for the spinning one) plus the slow outer loop
    assert np.linalg.norm(x[0:2]) < 0.12 and worst < 0.3


def test_design_refuses_an_equilibrium_it_cannot_stabilise():
    lqr = EquilibriumLqr(VEHICLE)
    # two adjacent rotors lost: no torque about one axis is left, no stabilising gain exists
    assert not lqr.design((0.0, 1.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 4.0, 0.0, 4.0), VEHICLE.mass_kg)
    with pytest.raises(RuntimeError, match="design"):
        lqr.command(model.hover_state(), (0, 0, 0), (0, 0, 0))


@pytest.mark.truth("analytic", "the Riccati solution against scipy's QZ solver and the equation itself")
@pytest.mark.parametrize("m", [(1.0, 1.0, 1.0, 1.0), (0.6, 1.0, 0.1, 1.0)])
def test_the_schur_riccati_solution_is_scipys_and_solves_the_equation(table, m):
    ref = table.query(np.array(m))
    lqr = EquilibriumLqr(VEHICLE)
    spin = np.linalg.norm(ref.rate_radps)
    n = np.asarray(ref.rate_radps) / spin if spin > 0.5 else np.array([0.0, 0.0, 1.0])
    n = -n if n[2] < 0 else n
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    _, a, b = (np.asarray(v) for v in lqr._linearised(np.r_[ref.rate_radps, 0, 0, 0, 0], ref.thrust_n, m, n, e1,
                                                      np.cross(n, e1), VEHICLE.mass_kg, VEHICLE.gravity_mps2))
    q, r = lqr._q, lqr._r
    p = _stabilising_care(a, b, q, r)
    np.testing.assert_allclose(p, solve_continuous_are(a, b, q, r), rtol=1e-9, atol=1e-9 * np.abs(p).max())
    residual = a.T @ p + p @ a - p @ b @ np.linalg.solve(r, b.T @ p) + q
    assert np.abs(residual).max() < 1e-8 * np.abs(q).max()
    assert np.max(np.linalg.eigvals(a - b @ np.linalg.solve(r, b.T @ p)).real) < 0.0  # the stabilising one


@pytest.mark.truth("analytic", "a descent at a is an equilibrium at g - a: its design balances that gravity")
def test_a_design_for_a_descent_balances_the_lighter_gravity():
    lqr = EquilibriumLqr(VEHICLE)
    a = 2.0
    lighter = VEHICLE.mass_kg * (VEHICLE.gravity_mps2 - a) / 4
    assert not lqr.design((1.0,) * 4, (0.0, 0.0, 0.0), (lighter,) * 4, VEHICLE.mass_kg)  # not a hover at g
    lqr.forget(VEHICLE.gravity_mps2 - a)
    assert lqr.design((1.0,) * 4, (0.0, 0.0, 0.0), (lighter,) * 4, VEHICLE.mass_kg)
    lqr.forget()
    assert lqr.gravity_mps2 == VEHICLE.gravity_mps2 and lqr.gain is None
