"""benchmarks/relaxed_hover_air.py's relaxed hovers of RotorPy's physics against the controller's model.

With RotorPy's aerodynamics off, a steady spin that RotorPy's wrench holds (the lost rotor's partner at
its least speed) must be a steady state of :func:`companion.model.state_derivative` as well: body
rates constant and the acceleration the centripetal one of the circle. That checks the benchmark's
equations and the vehicle's mapping onto RotorPy (rotor numbering, yaw signs, thrust and drag) on a
tilted, spinning state that no hover test reaches; a wrong sign gives O(1) residuals.
"""

import numpy as np
import pytest
from relaxed_hover_air import RelaxedHovers  # benchmarks/relaxed_hover_air.py

from companion import model
from firmware_bridge.rotations import rotation_matrix


def _quaternion_with_vertical(e) -> np.ndarray:
    """A body-to-inertial quaternion (w, x, y, z) whose inertial vertical, seen in the body frame, is ``e``."""
    axis = np.cross(e, [0.0, 0.0, 1.0])  # R e = e_z: rotate e onto e_z
    angle = np.arccos(np.clip(e[2], -1.0, 1.0))
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


@pytest.mark.parametrize("rotor", [1, 3])
def test_a_relaxed_hover_of_rotorpy_without_air_is_a_steady_state_of_the_controllers_model(rotor):
    hovers = RelaxedHovers(rotor, 0.0)
    hover = hovers.solve_from(0.15, 0.0, 7.0)
    assert hover is not None and np.max(np.abs(hovers.residual(hover))) <= 1e-9
    q = _quaternion_with_vertical(hover.vertical)
    r = np.array(rotation_matrix(q))
    assert np.allclose(r @ hover.vertical, [0.0, 0.0, 1.0], atol=1e-12)
    omega = hover.spin_radps * hover.vertical
    x = np.concatenate([[0.0, 0.0, 1.0], r @ hover.velocity_mps, omega, q])
    m = np.ones(4)
    m[rotor - 1] = 0.0
    thrust = hovers.k_eta * hover.speeds_radps ** 2
    xdot = np.asarray(model.state_derivative(x, thrust, m, hovers.vehicle)).ravel()
    assert np.max(np.abs(xdot[model.RATE])) < 1e-9  # rad/s^2
    assert np.allclose(xdot[model.VELOCITY], r @ np.cross(omega, hover.velocity_mps), atol=1e-9)  # m/s^2
    # the least circle spins the lost rotor's way, on the paper's physics as the controller's plans do
    assert np.sign(hover.spin_radps) == hovers.spin_sign and 6.5 < abs(hover.spin_radps) < 7.5
