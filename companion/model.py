"""The fault-aware quadcopter dynamics of eq. (10), written once.

Frames (the paper's): inertial z up; body x forward, y left, z up. The quaternion is
scalar first and rotates body vectors into the inertial frame.

State x (13): position xi (m, inertial), velocity (m/s, inertial), body rates omega
(rad/s), quaternion q. Input u (4): rotor thrusts (N), PX4 quad-X motor order.
Parameter m (4): rotor effectiveness; rotor i produces m_i u_i.

External disturbance (optional, the NMPC's estimate of what acts beyond eq. 10, see
:mod:`companion.disturbance`): a force F_ext (N, inertial frame) adds F_ext / mass to the
translational acceleration and a torque tau_ext (N m, body frame) adds J^-1 tau_ext to the
angular acceleration. Left out (None, the default) the expression is eq. (10) itself: the
plants integrate the model without it.

Motors: a rotor's speed Omega follows its command with a first-order lag of time constant tau
(ESC, motor and propeller inertia), dOmega/dt = (Omega_cmd - Omega) / tau, and its thrust is
f = k Omega^2, so with u = k Omega_cmd^2 the thrust obeys df/dt = 2 (sqrt(f u) - f) / tau: to first
order about a steady f the same as (u - f) / tau, but it rises slower and falls faster on large steps
(the speed a rotor has, not the thrust, is what its inertia keeps). The actuated state (17) appends
the four rotor thrusts f (N) to x; eq. (10) is then driven by f, not by the command. tau = 0 is the
paper's model: thrust follows the command at once. (A thrust lag df/dt = (u - f) / tau, the earlier
model, flew a planned rotor-loss manoeuvre's commands 0.13 m away from RotorPy's speed-lagged rotors
in 0.4 s, 0.82 m in 0.8 s, open loop; this form 2 mm and 10 mm.)

The same functions evaluate numerically (numpy arrays or floats in, numpy array out) and
symbolically (casadi SX/MX in, casadi column out): they only use scalar arithmetic on the
elements, so the plant, the NMPC and the equilibrium analysis share one expression.

Rotational dynamics follow Euler's equation,
    J omega_dot = T (m * u) - D omega - omega x (J omega),
which is what eq. (8) of the paper requires; eq. (2) prints the gyroscopic term with a
plus sign, a typo that would make a free tumble gain energy.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from firmware_bridge.rotations import rotation_rows

from .config import Aerodynamics, Vehicle

__all__ = [
    "STATE_SIZE",
    "INPUT_SIZE",
    "POSITION",
    "VELOCITY",
    "RATE",
    "QUATERNION",
    "ACTUATED_STATE_SIZE",
    "THRUST",
    "state_derivative",
    "aerodynamic_wrench",
    "specific_force_body",
    "angular_acceleration",
    "body_torque",
    "tilt_measure",
    "rk4_step",
    "actuated_rk4_step",
    "actuated_state_derivative",
    "lagged_thrust",
    "mean_lagged_thrust",
    "mean_delayed_thrust",
    "casadi_functions",
    "hover_state",
]

STATE_SIZE = 13
INPUT_SIZE = 4
POSITION = slice(0, 3)
VELOCITY = slice(3, 6)
RATE = slice(6, 9)
QUATERNION = slice(9, 13)
ACTUATED_STATE_SIZE = STATE_SIZE + INPUT_SIZE
THRUST = slice(13, 17)  # rotor thrusts f (N) in the actuated state


def _is_symbolic(*args) -> bool:
    return any(isinstance(a, (ca.SX, ca.MX, ca.DM)) for a in args)


def _stack(items, symbolic):
    return ca.vertcat(*items) if symbolic else np.array(items, dtype=float)


def _effective_thrusts(thrust_n, effectiveness):
    return [effectiveness[i] * thrust_n[i] for i in range(4)]


def body_torque(thrust_n, effectiveness, vehicle: Vehicle):
    """Rotor torque T (m * u) about body x, y, z (N m), as a list of three scalars."""
    f = _effective_thrusts(thrust_n, effectiveness)
    return [sum(row[i] * f[i] for i in range(4)) for row in vehicle.torque_map()]


def _rate_derivative(omega, torque, vehicle: Vehicle, torque_ext_nm=None):
    jx, jy, jz = vehicle.inertia_diag
    if torque_ext_nm is not None:
        torque = [torque[i] + torque_ext_nm[i] for i in range(3)]
    d1, d2, d3 = vehicle.drag_diag
    w1, w2, w3 = omega
    # omega x (J omega) for diagonal J
    gyro = ((jz - jy) * w2 * w3, (jx - jz) * w3 * w1, (jy - jx) * w1 * w2)
    return [
        (torque[0] - d1 * w1 - gyro[0]) / jx,
        (torque[1] - d2 * w2 - gyro[1]) / jy,
        (torque[2] - d3 * w3 - gyro[2]) / jz,
    ]


#: the airspeed (m/s) below which the frame drag's |v| is rounded (sqrt(v.v + eps^2)): |v| v is smooth,
#: its symbolic derivative through |v| at v = 0 is not (0 * inf)
_AIRSPEED_ROUNDING_MPS = 1e-3


def aerodynamic_wrench(x, thrust_n, effectiveness, vehicle: Vehicle, aerodynamics: Aerodynamics):
    """The force and torque of still air beyond eq. (10): (force (3, N), torque (3, N m)), both body frame.

    The terms of :class:`companion.config.Aerodynamics` (RotorPy's multirotor's, after Faessler et al.'s
    rotor drag): with b the airspeed in the body frame (still air: R(q)^T v) and each rotor's hub airspeed
    b_i = b + omega x r_i (hubs r_i = (x_i, y_i, 0)), rotor i at speed Omega_i = sqrt(m_i f_i / k_eta)
    (k_eta = thrust_max_n / Omega_max^2; a lost rotor stands still) adds -Omega_i (k_d b_ix, k_d b_iy, k_z b_iz)
    (H force and induced inflow) and k_h (b_ix^2 + b_iy^2) along z (translational lift) at its hub, and the
    flapping moment -k_flap Omega_i (b_i x e_z); the frame adds -|b| diag(c_D) b at the centre of mass.
    The torque is that of the hub forces, r_i x F_i, with the flapping moments. Rotor thrusts ``thrust_n``
    (N, before ``effectiveness``) must be > 0 where the effectiveness is."""
    a = aerodynamics
    k_eta = vehicle.thrust_max_n / a.rotor_speed_max_radps ** 2
    q = (x[9], x[10], x[11], x[12])
    rows = rotation_rows(q)
    v = (x[3], x[4], x[5])
    body = [rows[0][j] * v[0] + rows[1][j] * v[1] + rows[2][j] * v[2] for j in range(3)]  # R^T v
    w1, w2, w3 = x[6], x[7], x[8]
    speed = ca.sqrt if _is_symbolic(x, thrust_n) else math.sqrt
    norm = speed(body[0] * body[0] + body[1] * body[1] + body[2] * body[2] + _AIRSPEED_ROUNDING_MPS ** 2)
    force = [-norm * a.parasitic_drag_ns2pm2[j] * body[j] for j in range(3)]
    torque = [0.0 * norm, 0.0 * norm, 0.0 * norm]
    symbolic_m = _is_symbolic(effectiveness)
    for i, rotor in enumerate(vehicle.rotors):
        if not symbolic_m and float(effectiveness[i]) == 0.0:
            continue  # a lost rotor stands still: none of its terms (and no sqrt(0) to differentiate)
        omega = speed(effectiveness[i] * thrust_n[i] / k_eta)
        rx, ry = rotor.position_m
        hub = (body[0] - w3 * ry, body[1] + w3 * rx, body[2] + w1 * ry - w2 * rx)  # b + omega x r_i
        f = (-omega * a.rotor_drag_ns2pm * hub[0], -omega * a.rotor_drag_ns2pm * hub[1],
             -omega * a.induced_inflow_ns2pm * hub[2] + a.translational_lift_ns2pm2 * (hub[0] * hub[0] + hub[1] * hub[1]))
        for j in range(3):
            force[j] = force[j] + f[j]
        flap = (-a.flapping_nms2pm * omega * hub[1], a.flapping_nms2pm * omega * hub[0])  # -k Omega (b_i x e_z)
        torque[0] = torque[0] + ry * f[2] + flap[0]
        torque[1] = torque[1] - rx * f[2] + flap[1]
        torque[2] = torque[2] + rx * f[1] - ry * f[0]
    return force, torque


def state_derivative(x, thrust_n, effectiveness, vehicle: Vehicle, mass_kg=None, force_ext_n=None, torque_ext_nm=None,
                     aerodynamics: Aerodynamics | None = None):
    """dx/dt of eq. (10) with the Euler-equation sign; see the module docstring for units.

    ``mass_kg`` (default: the vehicle's) may be symbolic: the NMPC takes the mass that the
    diagnosis estimates in flight as a runtime parameter. ``force_ext_n`` (3, N, inertial z up)
    and ``torque_ext_nm`` (3, N m, body) are an external force and torque (default: none).
    ``aerodynamics``: the still air's :func:`aerodynamic_wrench` added (default: none, eq. 10).
    """
    symbolic = _is_symbolic(x, thrust_n, effectiveness, mass_kg, force_ext_n, torque_ext_nm)
    if aerodynamics is not None:
        air_force, air_torque = aerodynamic_wrench(x, thrust_n, effectiveness, vehicle, aerodynamics)
        rows = rotation_rows((x[9], x[10], x[11], x[12]))
        air = [sum(rows[j][k] * air_force[k] for k in range(3)) for j in range(3)]  # R b, inertial
        force_ext_n = air if force_ext_n is None else [force_ext_n[j] + air[j] for j in range(3)]
        torque_ext_nm = air_torque if torque_ext_nm is None else [torque_ext_nm[j] + air_torque[j] for j in range(3)]
    vx, vy, vz = x[3], x[4], x[5]
    w = (x[6], x[7], x[8])
    q0, q1, q2, q3 = x[9], x[10], x[11], x[12]
    total = sum(_effective_thrusts(thrust_n, effectiveness))
    mass = vehicle.mass_kg if mass_kg is None else mass_kg
    a = total / mass
    r = rotation_rows((q0, q1, q2, q3))  # the thrust is along the body z axis: the third column of Q(q)
    acc = (r[0][2] * a, r[1][2] * a, r[2][2] * a - vehicle.gravity_mps2)
    if force_ext_n is not None:
        acc = tuple(acc[i] + force_ext_n[i] / mass for i in range(3))
    wdot = _rate_derivative(w, body_torque(thrust_n, effectiveness, vehicle), vehicle, torque_ext_nm)
    w1, w2, w3 = w
    qdot = (
        0.5 * (-q1 * w1 - q2 * w2 - q3 * w3),
        0.5 * (q0 * w1 + q2 * w3 - q3 * w2),
        0.5 * (q0 * w2 - q1 * w3 + q3 * w1),
        0.5 * (q0 * w3 + q1 * w2 - q2 * w1),
    )
    return _stack([vx, vy, vz, *acc, *wdot, *qdot], symbolic)


def specific_force_body(thrust_n, effectiveness, vehicle: Vehicle):
    """What an ideal accelerometer at the centre of gravity reads, body frame, m/s^2.

    Only rotor thrust acts besides gravity in this model, so it is (0, 0, sum(m u) / mass):
    +g on the z (up) axis at hover. (MAVLink FRD reports the same force as zacc = -g.)
    """
    symbolic = _is_symbolic(thrust_n, effectiveness)
    total = sum(_effective_thrusts(thrust_n, effectiveness))
    return _stack([0.0 * total, 0.0 * total, total / vehicle.mass_kg], symbolic)


def angular_acceleration(omega, thrust_n, effectiveness, vehicle: Vehicle):
    """Body angular acceleration (rad/s^2) from Euler's equation with drag."""
    symbolic = _is_symbolic(omega, thrust_n, effectiveness)
    return _stack(_rate_derivative((omega[0], omega[1], omega[2]), body_torque(thrust_n, effectiveness, vehicle), vehicle), symbolic)


def tilt_measure(q):
    """q1^2 + q2^2 = (1 - cos(tilt)) / 2, the attitude term of the NMPC cost (eq. 12)."""
    return q[1] * q[1] + q[2] * q[2]


def _rk4(derivative, x, dt_s: float):
    """One classical Runge-Kutta step of dx/dt = derivative(x)."""
    k1 = derivative(x)
    k2 = derivative(x + 0.5 * dt_s * k1)
    k3 = derivative(x + 0.5 * dt_s * k2)
    k4 = derivative(x + dt_s * k3)
    return x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_step(x, thrust_n, effectiveness, dt_s: float, vehicle: Vehicle, mass_kg=None, force_ext_n=None, torque_ext_nm=None,
             aerodynamics: Aerodynamics | None = None):
    """One classical Runge-Kutta step of length dt_s with the input held (zero-order hold);
    ``mass_kg``, ``force_ext_n``, ``torque_ext_nm`` and ``aerodynamics`` as in :func:`state_derivative`."""
    return _rk4(lambda s: state_derivative(s, thrust_n, effectiveness, vehicle, mass_kg, force_ext_n, torque_ext_nm, aerodynamics),
                x, dt_s)


def actuated_rk4_step(x, command_n, effectiveness, dt_s: float, vehicle: Vehicle, mass_kg=None,
                      aerodynamics: Aerodynamics | None = None):
    """:func:`rk4_step` of the actuated state (17, the motor lag's thrusts last), the commands held."""
    return _rk4(lambda s: actuated_state_derivative(s, command_n, effectiveness, vehicle, mass_kg, aerodynamics=aerodynamics),
                x, dt_s)


def actuated_state_derivative(x, command_n, effectiveness, vehicle: Vehicle, mass_kg=None, force_ext_n=None, torque_ext_nm=None,
                              aerodynamics: Aerodynamics | None = None, linearised_lag: bool = False):
    """d/dt of the actuated state (17): eq. (10) driven by the rotor thrusts x[THRUST], and the
    rotor-speed lag d f / dt = 2 (sqrt(f u_cmd) - f) / tau (N/s), tau > 0 (module docstring), or with
    ``linearised_lag`` its first order (u_cmd - f) / tau (the NMPC's prediction); the external force,
    torque and air as in :func:`state_derivative`."""
    tau = vehicle.motor_time_constant_s
    if not tau > 0.0:
        raise ValueError("actuated_state_derivative needs motor_time_constant_s > 0 (tau = 0: use state_derivative)")
    symbolic = _is_symbolic(x, command_n, effectiveness, mass_kg, force_ext_n, torque_ext_nm)
    f = [x[13 + i] for i in range(4)]
    body = state_derivative(x, f, effectiveness, vehicle, mass_kg, force_ext_n, torque_ext_nm, aerodynamics)
    if linearised_lag:  # the lag's first order about a steady thrust: (u - f) / tau
        fdot = [(command_n[i] - f[i]) / tau for i in range(4)]
    else:
        fdot = [2.0 * (_speed_product(f[i], command_n[i], symbolic) - f[i]) / tau for i in range(4)]
    if symbolic:
        return ca.vertcat(body, *fdot)
    return np.concatenate([body, fdot])


#: the floor (N^2) of f u under the square root of the lag's sqrt(f u): 0 at a stopped rotor, where the
#: square root's derivative is not finite (a solver's iterate may also pass through it)
_SPEED_PRODUCT_FLOOR_N2 = 1e-9


def _speed_product(f, u, symbolic: bool):
    """sqrt(f u) (N): k Omega Omega_cmd, the lag's coupling of the rotor's speed and its command."""
    if symbolic:
        return ca.sqrt(ca.fmax(f * u, _SPEED_PRODUCT_FLOOR_N2))
    return math.sqrt(max(f * u, _SPEED_PRODUCT_FLOOR_N2))


def _speeds(thrust_n, command_n):
    """sqrt of the thrusts and of the commands (sqrt(N)): the rotor speeds, in units of 1 / sqrt(k)."""
    return np.sqrt(np.maximum(np.asarray(thrust_n, dtype=float), 0.0)), np.sqrt(np.maximum(np.asarray(command_n, dtype=float), 0.0))


def lagged_thrust(thrust_n, command_n, dt_s: float, time_constant_s: float):
    """Rotor thrusts (N) after ``dt_s`` with ``command_n`` held: the exact solution of the rotor-speed
    lag (module docstring), f = (s_u + (s_0 - s_u) e^(-dt / tau))^2 with s = sqrt(thrust). tau = 0: the command itself."""
    if time_constant_s <= 0.0:
        return np.array(command_n, dtype=float)
    s0, su = _speeds(thrust_n, command_n)
    return (su + (s0 - su) * math.exp(-dt_s / time_constant_s)) ** 2


def mean_lagged_thrust(thrust_n, command_n, dt_s: float, time_constant_s: float):
    """Mean rotor thrusts (N) over the ``dt_s`` that start at ``thrust_n`` with ``command_n`` held: the
    mean of (s_u + b e^(-t / tau))^2, b = s_0 - s_u, = s_u^2 + 2 s_u b r_1 + b^2 r_2 with
    r_n = tau / (n dt) (1 - e^(-n dt / tau)). What a difference quotient of the gyro over that interval
    sees. tau = 0: the command itself."""
    u = np.asarray(command_n, dtype=float)
    if time_constant_s <= 0.0 or not dt_s > 0.0:
        return u.copy()
    s0, su = _speeds(thrust_n, command_n)
    b = s0 - su
    ratio = dt_s / time_constant_s
    r1 = (1.0 - math.exp(-ratio)) / ratio
    r2 = (1.0 - math.exp(-2.0 * ratio)) / (2.0 * ratio)
    return su * su + 2.0 * su * b * r1 + b * b * r2


def mean_delayed_thrust(thrust_n, previous_n, command_n, dt_s: float, delay_s: float, time_constant_s: float):
    """Mean rotor thrusts (N) over the ``dt_s`` that start at ``thrust_n`` when ``command_n`` reaches
    the motors ``delay_s`` into it (clipped to [0, dt]) and ``previous_n`` acts until then; and the
    thrusts at its end. What a difference quotient of the gyro over that interval sees when the
    command answering its first sample took ``delay_s`` to arrive. delay 0: :func:`mean_lagged_thrust`."""
    d = min(max(float(delay_s), 0.0), dt_s) if dt_s > 0.0 else 0.0
    if d <= 0.0:
        return mean_lagged_thrust(thrust_n, command_n, dt_s, time_constant_s), lagged_thrust(thrust_n, command_n, dt_s, time_constant_s)
    at_arrival = lagged_thrust(thrust_n, previous_n, d, time_constant_s)
    rest = dt_s - d
    mean = (d * mean_lagged_thrust(thrust_n, previous_n, d, time_constant_s)
            + rest * mean_lagged_thrust(at_arrival, command_n, rest, time_constant_s)) / dt_s
    return mean, lagged_thrust(at_arrival, command_n, rest, time_constant_s)


def casadi_functions(vehicle: Vehicle) -> dict[str, ca.Function]:
    """casadi Functions of the model: 'f'(x, u, m) -> xdot and 'rk4'(x, u, m, dt) -> x_next.

    Built from :func:`state_derivative` itself, so they are the same expression.
    """
    x = ca.SX.sym("x", STATE_SIZE)
    u = ca.SX.sym("u", INPUT_SIZE)
    m = ca.SX.sym("m", INPUT_SIZE)
    dt = ca.SX.sym("dt")
    f = ca.Function("f", [x, u, m], [state_derivative(x, u, m, vehicle)], ["x", "u", "m"], ["xdot"])
    step = rk4_step(x, u, m, dt, vehicle)
    rk4 = ca.Function("rk4", [x, u, m, dt], [step], ["x", "u", "m", "dt"], ["x_next"])
    return {"f": f, "rk4": rk4}


def hover_state(position_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Level, motionless state at ``position_m`` (inertial, z up), yaw 0."""
    x = np.zeros(STATE_SIZE)
    x[POSITION] = position_m
    x[9] = 1.0
    return x
