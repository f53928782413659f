"""The simulated quadcopter: the shared model integrated by RK4, with rotor faults.

The plant is more exact than the controller's prediction model: it integrates at
``rate_hz`` (default 1 kHz, 5 sub-steps per 5 ms control period), clips commands to what
motors can do ([u_min, u_max]; they cannot reverse), optionally lags them through a
first-order motor model, and applies a fault schedule the controller does not know.

:class:`Plant` is the ``paper`` backend of :class:`PlantBackend`, the interface the runner and
the mock autopilot fly (``sim.plants.make_plant`` picks the backend a scenario names); the
``rotorpy`` backend (``sim.rotorpy_plant``) integrates RotorPy's multirotor instead. Both limit
commands with :func:`limited_thrust` and record ground contact with :func:`touch_down`.

Wind (a scenario's ``wind:``, :class:`sim.wind.WindProcess`). The paper's model has no translational
drag, so this backend has no air of its own for a wind to act through. With a wind it adds one
term: the frame (parasitic) drag of the vehicle's ``aerodynamics.parasitic_drag_ns2pm2`` c, in the
airspeed v_air = R(q)^T (v - w) (body frame; v the vehicle's and w the air's velocity, inertial),

    F_body = -|v_air| diag(c) v_air  (N),  i.e.  F = c |w - v| (w - v) per body axis,

at the centre of mass, pushing the vehicle along the air's motion relative to it (RotorPy's frame
drag, the same formula). Nothing else: no rotor drag, inflow or lift, which on a small quadcopter
are most of what a wind does (sim/rotorpy_plant.py has them), so the wind pushes this plant much
less than the rotorpy backend's with aerodynamics. A vehicle without an ``aerodynamics`` section, or
with zero frame drag, feels no wind at all here. The drag also acts on the vehicle's own motion in
still air once a wind is given, which is why a calm wind (no mean, no gusts) is no wind
(``sim.plants.make_plant``). The accelerometer (:attr:`Plant.specific_force_mps2`) reads the drag.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from companion import model
from companion.compiled import load_compiled
from companion.config import Vehicle
from firmware_bridge.rotations import rotation_matrix, rotation_rows

from .wind import WindProcess

__all__ = ["Fault", "Plant", "PlantBackend", "effectiveness_at", "frame_drag_acceleration", "limited_thrust", "offset_thrust_torque",
           "touch_down"]

_CHUNK = 5  # RK4 steps per compiled call (one 5 ms control period at 1 kHz)


@dataclass(frozen=True)
class Fault:
    """From ``time_s`` on, rotor ``rotor`` (1..4, PX4 motor number) produces ``effectiveness`` x its thrust."""

    time_s: float
    rotor: int
    effectiveness: float

    def _check(self, err):
        if self.rotor not in (1, 2, 3, 4):
            raise err("rotor", f"must be 1, 2, 3 or 4 (PX4 motor number), got {self.rotor}")
        if self.effectiveness < 0:
            raise err("effectiveness", f"must be >= 0, got {self.effectiveness}")
        if self.time_s < 0:
            raise err("time_s", f"must be >= 0, got {self.time_s}")


def effectiveness_at(faults, time_s: float) -> np.ndarray:
    """Effectiveness of the four rotors at ``time_s`` under a fault schedule (later entries win)."""
    m = np.ones(4)
    for f in sorted(faults, key=lambda f: f.time_s):
        if f.time_s <= time_s + 1e-12:
            m[f.rotor - 1] = f.effectiveness
    return m


def limited_thrust(thrust_cmd_n, vehicle: Vehicle) -> np.ndarray:
    """A thrust command (4, N) clipped to what the motors can do, [thrust_min_n, thrust_max_n] (they cannot reverse).

    Non-finite commands are rejected (ValueError): a real ESC would not receive them either.
    """
    cmd = np.asarray(thrust_cmd_n, dtype=float)
    if cmd.shape != (4,) or not np.all(np.isfinite(cmd)):
        raise ValueError(f"thrust command must be 4 finite numbers (N), got {cmd}")
    return np.clip(cmd, vehicle.thrust_min_n, vehicle.thrust_max_n)


def touch_down(x_before, t_before: float, x_after, t_after: float, ground_z_m: float) -> tuple[dict, np.ndarray]:
    """The first ground contact inside a step that ended at or below ``ground_z_m`` (m, inertial z up).

    ``x_before`` at ``t_before`` and ``x_after`` at ``t_after`` (s) are the states (13, paper frames) at the
    ends of the step. Returns the record (time_s of the contact, interpolated linearly in height inside
    the step; vertical speed (m/s, positive down) and horizontal speed (m/s) there; tilt (rad) and
    |body rate| (rad/s) at the end of the step) and the state left on the ground: at the ground's
    height, at rest (velocity and body rates zero), attitude kept.
    """
    x = np.array(x_after, dtype=float)
    z0, z1 = x_before[2], x[2]
    w = (z0 - ground_z_m) / (z0 - z1) if z0 > z1 else 1.0
    v = x_before[model.VELOCITY] + w * (x[model.VELOCITY] - x_before[model.VELOCITY])
    q = x[model.QUATERNION]
    record = {
        "time_s": float(t_before + w * (t_after - t_before)),
        "vertical_speed_mps": float(-v[2]),
        "horizontal_speed_mps": float(np.hypot(v[0], v[1])),
        "tilt_rad": float(np.arccos(np.clip(1.0 - 2.0 * model.tilt_measure(q), -1.0, 1.0))),
        "body_rate_radps": float(np.linalg.norm(x[model.RATE])),
    }
    x[2] = ground_z_m
    x[model.VELOCITY] = 0.0
    x[model.RATE] = 0.0
    return record, x


@runtime_checkable
class PlantBackend(Protocol):
    """The simulated vehicle as :mod:`sim.runner` and :mod:`sim.autopilot` fly it (paper frames, SI units).

    State (13): position (m, inertial, z up), velocity (m/s, inertial), body rates (rad/s; body x
    forward, y left, z up), quaternion (scalar first, body -> inertial). Commands are rotor thrusts
    (4, N, PX4 motor order) held for a step (zero-order hold). ``faults`` is the true fault schedule
    (unknown to the controller); ``touchdown`` the record of the first ground contact
    (:func:`touch_down`), None before it or without a ground; ``vehicle`` what flies.
    """

    vehicle: Vehicle
    faults: tuple[Fault, ...]
    touchdown: dict | None

    def reset(self, t0: float, x0) -> None:
        """Start at time ``t0`` (s) from state ``x0`` (13), motors at hover thrust, no touchdown."""

    @property
    def state(self) -> np.ndarray:
        """Copy of the true state (13)."""

    @property
    def time_s(self) -> float:
        """Plant time, s."""

    @property
    def effectiveness(self) -> np.ndarray:
        """True rotor effectiveness m (4) now."""

    @property
    def thrust_n(self) -> np.ndarray:
        """Rotor thrusts (4, N, before faults) at the end of the last step."""

    @property
    def specific_force_mps2(self) -> np.ndarray:
        """What an ideal accelerometer at the centre of gravity reads now: non-gravitational force / mass, body frame, m/s^2."""

    @property
    def angular_acceleration_radps2(self) -> np.ndarray:
        """Body angular acceleration now, rad/s^2."""

    @property
    def wind_mps(self) -> np.ndarray:
        """The air's velocity at the plant now (3, m/s, inertial, z up; :mod:`sim.wind`); zero in still air."""

    def step(self, thrust_cmd_n, duration_s: float) -> np.ndarray:
        """Hold ``thrust_cmd_n`` (4, N) for ``duration_s`` (s); returns the new state."""


class Plant:
    """RK4 integration of :func:`companion.model.state_derivative` with faults and motor limits.

    Args:
        vehicle: physical parameters.
        rate_hz: integration rate (>= 1 kHz recommended).
        motor_time_constant_s: first-order motor lag; 0 means thrust follows the command at once.
        faults: schedule of :class:`Fault`.
        ground_z_m: height (m, inertial z up) of a ground plane, None for none. At the first
            contact :attr:`touchdown` records the impact and the vehicle stays where it hit.
        wind: the air's velocity over time, None for still air; felt through the vehicle's frame
            drag only (module docstring), held over each sub-step of 1 / ``rate_hz``.
        centre_of_mass_offset_m: the centre of mass from the rotors' centre (3, m, body frame): the
            rotors' thrust F e_z has the moment (-r) x F e_z about it (:func:`offset_thrust_torque`).
    """

    def __init__(self, vehicle: Vehicle, rate_hz: float = 1000.0, motor_time_constant_s: float = 0.0, faults=(),
                 ground_z_m: float | None = None, wind: WindProcess | None = None, centre_of_mass_offset_m=(0.0, 0.0, 0.0)):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if motor_time_constant_s < 0:
            raise ValueError(f"motor_time_constant_s must be >= 0, got {motor_time_constant_s}")
        self.vehicle = vehicle
        self.rate_hz = float(rate_hz)
        self.motor_time_constant_s = float(motor_time_constant_s)
        self.faults = tuple(sorted(faults, key=lambda f: f.time_s))
        self.ground_z_m = None if ground_z_m is None else float(ground_z_m)
        self.wind = wind
        drag = vehicle.aerodynamics.parasitic_drag_ns2pm2 if vehicle.aerodynamics is not None else (0.0, 0.0, 0.0)
        # c (3, N s^2/m^2, body axes) of the wind's frame drag; None: the wind has nothing to act through
        self.frame_drag_ns2pm2 = np.array(drag) if wind is not None and any(drag) else None
        offset = np.array(centre_of_mass_offset_m, dtype=float)
        self.centre_of_mass_offset_m = offset if np.any(offset) else None
        # the air stepper's drag and offset, when either acts (None: the plain model's steppers)
        self._air = (None if self.frame_drag_ns2pm2 is None and self.centre_of_mass_offset_m is None
                     else (np.zeros(3) if self.frame_drag_ns2pm2 is None else self.frame_drag_ns2pm2, offset))
        self._steppers = {}  # n sub-steps -> compiled n chained RK4 steps, built on first step
        self.reset(0.0, model.hover_state())

    # ------------------------------------------------------------------ state
    def reset(self, t0: float, x0) -> None:
        """Start at time ``t0`` (s) from state ``x0`` (13); motors at hover thrust."""
        x0 = np.array(x0, dtype=float)
        if x0.shape != (model.STATE_SIZE,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"initial state must be 13 finite numbers, got {x0}")
        x0[model.QUATERNION] /= np.linalg.norm(x0[model.QUATERNION])
        self._x = x0
        self._t = float(t0)
        self._thrust = np.full(4, self.vehicle.hover_thrust_n)
        self._last_thrust = self._thrust.copy()
        self._wind_now = self._wind_at(self._t)
        self.touchdown: dict | None = None  # time_s, vertical/horizontal speed (m/s), tilt (rad), |body rate| (rad/s) at contact

    @property
    def state(self) -> np.ndarray:
        """Copy of the state (13): position, velocity, body rates, quaternion (paper frames)."""
        return self._x.copy()

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def effectiveness(self) -> np.ndarray:
        """True rotor effectiveness now (unknown to the controller)."""
        return effectiveness_at(self.faults, self._t)

    @property
    def thrust_n(self) -> np.ndarray:
        """Commanded-and-limited thrust of each motor at the end of the last step, N (before faults)."""
        return self._last_thrust.copy()

    @property
    def wind_mps(self) -> np.ndarray:
        """The air's velocity at the plant now (m/s, inertial, z up), held over the last sub-step; zero in still air."""
        return self._wind_now.copy()

    @property
    def specific_force_mps2(self) -> np.ndarray:
        """Specific force in the body frame (m/s^2) of the rotor thrust acting over the last step, and of the wind's frame drag."""
        force = model.specific_force_body(self._last_thrust, effectiveness_at(self.faults, self._t - 1e-9), self.vehicle)
        if self.frame_drag_ns2pm2 is None:
            return force
        airspeed = rotation_matrix(self._x[model.QUATERNION]).T @ (self._x[model.VELOCITY] - self._wind_now)
        return force - np.linalg.norm(airspeed) * self.frame_drag_ns2pm2 * airspeed / self.vehicle.mass_kg

    @property
    def angular_acceleration_radps2(self) -> np.ndarray:
        """Body angular acceleration at the current state under the last acting thrust, rad/s^2."""
        m = effectiveness_at(self.faults, self._t - 1e-9)
        if self.centre_of_mass_offset_m is None:
            return model.angular_acceleration(self._x[model.RATE], self._last_thrust, m, self.vehicle)
        torque = np.array(offset_thrust_torque(self._last_thrust, m, self.centre_of_mass_offset_m))
        return model.state_derivative(self._x, self._last_thrust, m, self.vehicle, None, None, torque)[model.RATE]

    # ------------------------------------------------------------------ integration
    def step(self, thrust_cmd_n, duration_s: float) -> np.ndarray:
        """Hold ``thrust_cmd_n`` (4, N) for ``duration_s``; returns the new state.

        Non-finite commands are rejected: a real ESC would not receive them either.
        """
        cmd = limited_thrust(thrust_cmd_n, self.vehicle)
        if self.touchdown is not None:  # on the ground: it stays there
            self._t += duration_s
            return self.state
        x_before, t_before = self._x.copy(), self._t
        n = max(1, int(round(duration_s * self.rate_hz)))
        dt = duration_s / n
        t_end = self._t + duration_s
        fault_inside = any(self._t + 1e-12 < f.time_s < t_end - 1e-12 for f in self.faults)
        if self._air is not None:
            drag, offset = self._air
            for _ in range(n):
                self._thrust = model.lagged_thrust(self._thrust, cmd, dt, self.motor_time_constant_s) if self.motor_time_constant_s > 0 else cmd
                m = effectiveness_at(self.faults, self._t)
                self._wind_now = self._wind_at(self._t)
                (self._x,) = _compiled_air_stepper(self.vehicle)(self._x, self._thrust, m, dt, self._wind_now, drag, offset)
                self._x[model.QUATERNION] /= np.linalg.norm(self._x[model.QUATERNION])
                self._t += dt
            self._t = t_end
        elif self.motor_time_constant_s == 0.0 and not fault_inside:
            self._thrust = cmd
            m = effectiveness_at(self.faults, self._t)
            self._x = self._integrate(self._x, cmd, m, dt, n)
            self._t = t_end
        else:
            for _ in range(n):
                self._thrust = model.lagged_thrust(self._thrust, cmd, dt, self.motor_time_constant_s)
                m = effectiveness_at(self.faults, self._t)
                self._x = self._integrate(self._x, self._thrust, m, dt, 1)
                self._t += dt
            self._t = t_end
        self._last_thrust = self._thrust.copy()
        if self.ground_z_m is not None and self._x[2] <= self.ground_z_m:
            self._touch_down(x_before, t_before)
        return self.state

    def _wind_at(self, time_s: float) -> np.ndarray:
        return self.wind.velocity_mps(time_s) if self.wind is not None else np.zeros(3)

    def _touch_down(self, x_before, t_before) -> None:
        """Record the contact, interpolated inside the last step, and leave the vehicle on the ground."""
        self.touchdown, self._x = touch_down(x_before, t_before, self._x, self._t, self.ground_z_m)

    def _integrate(self, x, u, m, dt, n):
        if not self._steppers:
            self._steppers = {k: _compiled_stepper(self.vehicle, k) for k in (1, _CHUNK)}
        chunks, rest = divmod(n, _CHUNK)
        for k, count in ((_CHUNK, chunks), (1, rest)):
            for _ in range(count):
                (x,) = self._steppers[k](x, u, m, dt)
        # RK4 does not preserve |q| = 1 exactly; renormalise (a projection, error O(dt^5)).
        x[model.QUATERNION] /= np.linalg.norm(x[model.QUATERNION])
        return x


@functools.lru_cache(maxsize=16)
def _compiled_stepper(vehicle: Vehicle, n: int):
    """n chained RK4 steps of the shared model, compiled to C (cached on disk, and per process)."""
    x = ca.SX.sym("x", model.STATE_SIZE)
    u = ca.SX.sym("u", model.INPUT_SIZE)
    m = ca.SX.sym("m", model.INPUT_SIZE)
    dt = ca.SX.sym("dt")
    y = x
    for _ in range(n):
        y = model.rk4_step(y, u, m, dt, vehicle)
    fn = ca.Function(f"plant_rk4x{n}", [x, u, m, dt], [y])
    return load_compiled([fn], "plant", f"plant_rk4x{n}")[fn.name()]


def frame_drag_acceleration(x, wind_mps, drag_ns2pm2, mass_kg):
    """The wind's frame drag over the mass (3, m/s^2, inertial): R (-|v_air| diag(c) v_air) / m, v_air = R^T (v - w).

    Scalar arithmetic on the elements only, so it evaluates numerically and symbolically (casadi).
    """
    r = rotation_rows((x[9], x[10], x[11], x[12]))  # R(q), body -> inertial
    rel = [x[3 + i] - wind_mps[i] for i in range(3)]
    body = [sum(r[j][i] * rel[j] for j in range(3)) for i in range(3)]  # R^T (v - w)
    speed = (body[0] * body[0] + body[1] * body[1] + body[2] * body[2]) ** 0.5
    force = [-speed * drag_ns2pm2[i] * body[i] for i in range(3)]
    return [sum(r[i][j] * force[j] for j in range(3)) / mass_kg for i in range(3)]


def offset_thrust_torque(thrust_n, effectiveness, offset_m):
    """The moment (3, N m, body frame) of the rotors' thrust F e_z (F = sum m_i u_i) about a centre of mass
    at ``offset_m`` (body frame) from the rotors' centre: (-r) x F e_z = F (-r_y, r_x, 0)."""
    force = sum(thrust_n[i] * effectiveness[i] for i in range(4))
    return [-offset_m[1] * force, offset_m[0] * force, 0.0 * force]  # 0 of force's type (a casadi expression too)


@functools.lru_cache(maxsize=16)
def _compiled_air_stepper(vehicle: Vehicle):
    """One RK4 step of the shared model plus the wind's frame drag and the thrust's moment about an offset
    centre of mass (inputs x, u, m, dt, wind (3), c (3), offset (3)), compiled to C."""
    x = ca.SX.sym("x", model.STATE_SIZE)
    u = ca.SX.sym("u", model.INPUT_SIZE)
    m = ca.SX.sym("m", model.INPUT_SIZE)
    dt = ca.SX.sym("dt")
    w = ca.SX.sym("w", 3)
    c = ca.SX.sym("c", 3)
    r = ca.SX.sym("r", 3)
    torque = ca.vertcat(*offset_thrust_torque(u, m, r))

    def derivative(s):
        d = model.state_derivative(s, u, m, vehicle, None, None, torque)
        drag = frame_drag_acceleration(s, w, c, vehicle.mass_kg)
        return ca.vertcat(d[0:3], d[3] + drag[0], d[4] + drag[1], d[5] + drag[2], d[6:])

    k1 = derivative(x)
    k2 = derivative(x + 0.5 * dt * k1)
    k3 = derivative(x + 0.5 * dt * k2)
    k4 = derivative(x + dt * k3)
    fn = ca.Function("plant_air_rk4", [x, u, m, dt, w, c, r], [x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)])
    return load_compiled([fn], "plant", "plant_air_rk4")[fn.name()]
