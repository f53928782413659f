"""The ``rotorpy`` plant backend: RotorPy's ``Multirotor`` flies the scenario, not the controller's model.

RotorPy (the ``rotorpy`` extra, pinned at 3.0.0) is a multirotor simulator written and maintained
independently of this project: its rigid body, rotor model, quaternion kinematics and integrator
(scipy's RK45) are not :mod:`companion.model`. With ``plant.aerodynamics`` off (the default) it
models the paper's physics, so a flight on it checks the controller, and this mapping, against
dynamics the controller did not write; with it on, RotorPy's rotor aerodynamics act as well, which
the controller's model does not have. RotorPy is imported on first use; without it the backend
raises ImportError saying how to install it.

How :class:`companion.config.Vehicle` (e.g. ``companion/defaults/clover42.yaml``) maps onto RotorPy's
``quad_params`` (:func:`rotorpy_params`), item by item:

- Frames. Both use an inertial frame with z up (RotorPy's weight is (0, 0, -m g)) and a body frame
  with z along the rotor thrust; RotorPy's body x and y are those its rotor positions are given in,
  here the paper's (x forward, y left). Both quaternions rotate body vectors into the inertial frame
  (RotorPy: F = R(q) F_body). The paper's state (13) is [position, velocity, body rate, quaternion
  (w, x, y, z), scalar first]; RotorPy's is a dict {x, v, q, w, wind, rotor_speeds} with q scalar
  last (x, y, z, w). The quaternion is reordered in this module only (:func:`to_rotorpy_quaternion`,
  :func:`from_rotorpy_quaternion`); position, velocity and body rate carry over unchanged.
- ``mass_kg`` -> ``mass``. ``gravity_mps2`` -> the subclass's ``g`` and ``weight`` (RotorPy fixes 9.81 m/s^2).
- ``inertia_kgm2`` (xx, yy, zz) -> ``Ixx``, ``Iyy``, ``Izz``; ``Ixy`` = ``Ixz`` = ``Iyz`` = 0 (the paper's J is diagonal).
- ``rotors[i].position_m`` (x, y) -> ``rotor_pos['r<i+1>']`` = (x, y, 0). Rotor i of the paper is PX4 motor i
  (1 front-right, 2 rear-left, 3 front-left, 4 rear-right), kept in that order; hubs in the plane of the
  centre of mass, as the paper's T (eq. 3): RotorPy's moment r x (0, 0, f) = (y f, -x f, 0) is T's roll
  and pitch rows.
- ``rotors[i].spin`` -> ``rotor_directions[i]`` = the rotor's yaw sign. RotorPy's yaw moment of rotor i is
  ``rotor_directions[i] * k_m * Omega_i^2`` about body +z; the paper's is -k per newton for the ccw rotors
  1 and 2, +k for the cw rotors 3 and 4. So ``rotor_directions`` = (-1, -1, +1, +1), the signs of RotorPy's
  own PX4 SIH quad-x preset ("+ CW, - CCW").
- Thrust. RotorPy's rotor thrust is ``k_eta * Omega^2``. Omega_max = ``rotor_speed_max_radps`` of the
  aerodynamics flown, else of the vehicle's ``aerodynamics`` section, else 3000 rad/s (a placeholder
  scale); ``k_eta`` = ``thrust_max_n`` / Omega_max^2; ``rotor_speed_max`` =
  Omega_max and ``rotor_speed_min`` = sqrt(``thrust_min_n`` / ``k_eta``): RotorPy's own speed clip is the
  thrust range [thrust_min_n, thrust_max_n]. Without aerodynamics Omega_max is only a scale: thrusts,
  and so flights, do not depend on it.
- ``torque_coefficient_m`` k -> ``k_m`` = k * ``k_eta``: the reaction torque k_m Omega^2 is k times the thrust.
- ``rotational_drag_nms`` D -> -D omega added to RotorPy's body moment by a subclass of ``Multirotor``
  (RotorPy has no body-rate damping and no external-torque input), so that its Euler equation reads
  J omega_dot = M - D omega - omega x (J omega), as :mod:`companion.model`'s.
- Commands are rotor thrusts u (N), limited as the paper backend limits them
  (:func:`sim.plant.limited_thrust`), converted here to rotor-speed commands sqrt(m_i) sqrt(u_i / k_eta)
  (``control_abstraction`` ``cmd_motor_speeds``; RotorPy's own thrust abstraction would leave no room
  for the fault below).
- Rotor faults (:class:`sim.plant.Fault`, effectiveness m_i): the rotor spins at sqrt(m_i) times the speed
  its command asks for, a motor that cannot reach its speed; it then produces m_i times its thrust and
  reaction torque, as the paper's m_i u_i. A lost rotor (m_i = 0) stands still: no thrust, no torque and,
  with aerodynamics on, no rotor drag, inflow or flapping (they scale with Omega); RotorPy's translational
  lift k_h (b_x^2 + b_y^2) does not, so a stopped rotor keeps it (0.04 N at 2.5 m/s of airspeed at its hub,
  compared with RotorPy's own wrench at the same state). Realised as the
  rotor's RotorPy speed limits sqrt(m_i) [rotor_speed_min, rotor_speed_max] (RotorPy clips per rotor)
  and, at the sub-step a fault starts, the rotor's speed scaled by sqrt(m_new / m_old) at once: the
  paper's fault, too, acts on the thrust at once. (A rotor brought back from m = 0 spins up from
  standstill through the motor lag, where the paper's thrust would jump.)
- ``motor_time_constant_s`` tau -> ``tau_m``. RotorPy lags the rotor speed, dOmega/dt = (Omega_cmd - Omega) / tau,
  as :mod:`companion.model` does (thrust k Omega^2: after a +1 N step from hover it has risen by 60.9 % of
  the step after one tau). tau = 0 (the
  paper's model): the rotor speeds are set to their commands at each sub-step, so RotorPy's
  (Omega_cmd - Omega) / tau_m is zero (``tau_m`` = 1 s, a placeholder that never acts) and the thrust is
  the command at once, exactly; a tiny tau_m would be stiff and still lag.
- ``motor_noise_std`` = 0, RotorPy's ground (``enable_ground``) off: ground contact is
  :func:`sim.plant.touch_down`, shared with the paper backend.
- The aerodynamics flown (``Scenario.plant_aerodynamics``, a :class:`companion.config.Aerodynamics`;
  ``plant.aerodynamics`` of the scenario): None -> ``aero`` off, the paper's physics; given -> ``aero`` on
  with ``c_Dx``, ``c_Dy``, ``c_Dz`` = ``parasitic_drag_ns2pm2``, ``k_d`` = ``rotor_drag_ns2pm``, ``k_z`` =
  ``induced_inflow_ns2pm``, ``k_h`` = ``translational_lift_ns2pm2``, ``k_flap`` = ``flapping_nms2pm``.
- Wind (``wind``, a :class:`sim.wind.WindProcess`; the scenario's ``wind:``): RotorPy's state ``wind``
  (inertial, z up, the air's velocity, m/s) is set to the wind at the start of each sub-step and held
  over it. RotorPy's airspeed is R(q)^T (v - wind), read by its aerodynamic terms only: with
  aerodynamics on, the frame drag, H forces, inflow and lift feel the wind (and the accelerometer
  with them); with aerodynamics off the wind has no effect. None: still air, ``wind`` = 0.

Integration: RotorPy's own ``Multirotor.step`` (scipy's ``solve_ivp``, RotorPy's default RK45 with its
default tolerances, first step the whole sub-step) once per sub-step of 1 / ``rate_hz``; RotorPy
renormalises the quaternion after each. Readings: :attr:`RotorpyPlant.specific_force_mps2` =
R(q)^T (v_dot + g e_z) and :attr:`RotorpyPlant.angular_acceleration_radps2` = omega_dot, both from
RotorPy's ``statedot`` at the current state and command, so the sensor model (:mod:`sim.sensors`)
reads RotorPy's physics, drag included.

Cost: RK45 evaluates RotorPy's dynamics 7 times per sub-step, about 1 ms of one core per sub-step at
1 kHz: a 20 s flight spends ~20 s in the plant (the paper backend's compiled RK4: under 1 s). Fine in
one process and in lockstep; too slow for the mock autopilot's real-time mode on a slow machine.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from companion import model
from companion.config import Aerodynamics, Vehicle

from .plant import effectiveness_at, limited_thrust, touch_down
from .wind import WindProcess

__all__ = ["INSTALL_HINT", "RotorpyPlant", "require_rotorpy", "rotorpy_params", "to_rotorpy_quaternion", "from_rotorpy_quaternion"]

INSTALL_HINT = "pip install 'ftc-companion[rotorpy]'"
LAG_PLACEHOLDER_S = 1.0  # RotorPy's tau_m when the motors have no lag (never acts: see the module docstring)
SPEED_SCALE_RADPS = 3000.0  # Omega_max without any aerodynamics, a scale only (see the module docstring)


def to_rotorpy_quaternion(q) -> np.ndarray:
    """The paper's quaternion (w, x, y, z), scalar first, as RotorPy's (x, y, z, w), scalar last; both body -> inertial."""
    q = np.asarray(q, dtype=float)
    return np.array([q[1], q[2], q[3], q[0]])


def from_rotorpy_quaternion(q) -> np.ndarray:
    """RotorPy's quaternion (x, y, z, w) as the paper's (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    return np.array([q[3], q[0], q[1], q[2]])


def rotorpy_params(vehicle: Vehicle, aerodynamics: Aerodynamics | None = None, motor_time_constant_s: float = 0.0) -> dict:
    """RotorPy's ``quad_params`` of ``vehicle`` flown with ``aerodynamics`` (None: off; see the module docstring for each entry)."""
    scale = aerodynamics or vehicle.aerodynamics
    aero = aerodynamics or Aerodynamics(scale.rotor_speed_max_radps if scale is not None else SPEED_SCALE_RADPS)
    speed_max = aero.rotor_speed_max_radps
    k_eta = vehicle.thrust_max_n / speed_max**2
    c_dx, c_dy, c_dz = aero.parasitic_drag_ns2pm2
    jxx, jyy, jzz = vehicle.inertia_diag
    return {
        "mass": vehicle.mass_kg,
        "Ixx": jxx, "Iyy": jyy, "Izz": jzz, "Ixy": 0.0, "Ixz": 0.0, "Iyz": 0.0,
        "num_rotors": 4,
        "rotor_pos": {f"r{i + 1}": np.array([r.position_m[0], r.position_m[1], 0.0]) for i, r in enumerate(vehicle.rotors)},
        "rotor_directions": np.array([r.yaw_sign for r in vehicle.rotors]),
        "k_eta": k_eta,
        "k_m": vehicle.torque_coefficient_m * k_eta,
        "rotor_speed_min": math.sqrt(vehicle.thrust_min_n / k_eta),
        "rotor_speed_max": speed_max,
        "tau_m": motor_time_constant_s if motor_time_constant_s > 0.0 else LAG_PLACEHOLDER_S,
        "motor_noise_std": 0.0,
        "c_Dx": c_dx, "c_Dy": c_dy, "c_Dz": c_dz,
        "k_d": aero.rotor_drag_ns2pm,
        "k_z": aero.induced_inflow_ns2pm,
        "k_h": aero.translational_lift_ns2pm2,
        "k_flap": aero.flapping_nms2pm,
    }


def require_rotorpy() -> None:
    """Raise ImportError, saying how to install it, when RotorPy is missing."""
    _multirotor_class()


def _multirotor_class():
    try:
        from rotorpy.vehicles.multirotor import Multirotor
    except ImportError as exc:
        raise ImportError(f"the rotorpy plant backend needs RotorPy 3.0.0, which is not installed: {INSTALL_HINT}") from exc
    return _with_rotational_drag(Multirotor)


@functools.lru_cache(maxsize=1)
def _with_rotational_drag(multirotor):
    class DampedMultirotor(multirotor):
        """RotorPy's Multirotor with the paper's rotational drag -D omega (N m, body frame), the vehicle's gravity
        and a centre of mass ``centre_of_mass_offset_m`` (body frame, m) from the rotors' centre, about which the
        rotors' force F has the moment (-r) x F."""

        def __init__(self, quad_params, rotational_drag_nms, gravity_mps2, centre_of_mass_offset_m=(0.0, 0.0, 0.0), **kwargs):
            super().__init__(quad_params, **kwargs)
            self.rotational_drag_nms = np.asarray(rotational_drag_nms, dtype=float)
            self.g = float(gravity_mps2)
            self.weight = np.array([0.0, 0.0, -self.mass * self.g])
            self.lever_m = -np.asarray(centre_of_mass_offset_m, dtype=float)

        def compute_body_wrench(self, body_rates, rotor_speeds, body_airspeed_vector):
            force, moment = super().compute_body_wrench(body_rates, rotor_speeds, body_airspeed_vector)
            return force, moment - self.rotational_drag_nms * body_rates + np.cross(self.lever_m, force)

    return DampedMultirotor


class RotorpyPlant:
    """RotorPy's multirotor behind :class:`sim.plant.PlantBackend`: faults, motor limits and lag, ground.

    Args as :class:`sim.plant.Plant` (``rate_hz``: sub-steps per second, each one RotorPy ``step``;
    ``motor_time_constant_s``: RotorPy's rotor-speed lag; ``faults``; ``ground_z_m``; ``wind``, felt
    only with aerodynamics), plus ``aerodynamics``: RotorPy's aerodynamic terms, None for none (the
    paper's physics), and ``centre_of_mass_offset_m`` as :class:`sim.plant.Plant`'s.
    """

    def __init__(self, vehicle: Vehicle, rate_hz: float = 1000.0, motor_time_constant_s: float = 0.0, faults=(),
                 ground_z_m: float | None = None, aerodynamics: Aerodynamics | None = None, wind: WindProcess | None = None,
                 centre_of_mass_offset_m=(0.0, 0.0, 0.0)):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if motor_time_constant_s < 0:
            raise ValueError(f"motor_time_constant_s must be >= 0, got {motor_time_constant_s}")
        self.vehicle = vehicle
        self.rate_hz = float(rate_hz)
        self.motor_time_constant_s = float(motor_time_constant_s)
        self.faults = tuple(sorted(faults, key=lambda f: f.time_s))
        self.ground_z_m = None if ground_z_m is None else float(ground_z_m)
        self.aerodynamics = aerodynamics
        self.wind = wind
        self.params = rotorpy_params(vehicle, aerodynamics, self.motor_time_constant_s)
        self.multirotor = _multirotor_class()(
            self.params, vehicle.drag_diag, vehicle.gravity_mps2, centre_of_mass_offset_m,
            control_abstraction="cmd_motor_speeds", aero=aerodynamics is not None, enable_ground=False,
        )
        self._k_eta = self.params["k_eta"]
        self._speed_limits = (self.params["rotor_speed_min"], self.params["rotor_speed_max"])
        self.reset(0.0, model.hover_state())

    # ------------------------------------------------------------------ state
    def reset(self, t0: float, x0) -> None:
        """Start at time ``t0`` (s) from state ``x0`` (13, paper frames); rotors at hover speed (under the faults at t0)."""
        x0 = np.array(x0, dtype=float)
        if x0.shape != (model.STATE_SIZE,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"initial state must be 13 finite numbers, got {x0}")
        self._t = float(t0)
        self._m = None
        self._set_state(x0, np.zeros(4))
        self._set_wind()
        self._apply_effectiveness(effectiveness_at(self.faults, self._t))
        self._command = np.full(4, self.vehicle.hover_thrust_n)
        self._control = {"cmd_motor_speeds": self._speed_command(self._command)}
        self._rp["rotor_speeds"] = self._control["cmd_motor_speeds"].copy()
        self.touchdown: dict | None = None  # as sim.plant.Plant's

    def _set_state(self, x, rotor_speeds) -> None:
        x = np.array(x, dtype=float)
        q = x[model.QUATERNION] / np.linalg.norm(x[model.QUATERNION])
        self._rp = {
            "x": x[model.POSITION].copy(), "v": x[model.VELOCITY].copy(), "q": to_rotorpy_quaternion(q),
            "w": x[model.RATE].copy(), "wind": np.zeros(3), "rotor_speeds": np.array(rotor_speeds, dtype=float),
        }

    def _set_wind(self) -> None:
        """RotorPy's ``wind`` (inertial, m/s) to the wind now; held over the sub-step that starts now."""
        if self.wind is not None:
            self._rp["wind"] = self.wind.velocity_mps(self._t)

    @property
    def wind_mps(self) -> np.ndarray:
        """The air's velocity at the plant now (m/s, inertial, z up), held over the last sub-step; zero in still air."""
        return np.array(self._rp["wind"], dtype=float)

    @property
    def state(self) -> np.ndarray:
        """Copy of the state (13): position, velocity, body rates, quaternion (paper frames, scalar first)."""
        s = self._rp
        return np.concatenate([s["x"], s["v"], s["w"], from_rotorpy_quaternion(s["q"])])

    @property
    def rotor_speeds_radps(self) -> np.ndarray:
        """RotorPy's rotor speeds now, rad/s (a faulty rotor's: sqrt(m) times a healthy one's)."""
        return self._rp["rotor_speeds"].copy()

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def effectiveness(self) -> np.ndarray:
        """True rotor effectiveness now (unknown to the controller)."""
        return effectiveness_at(self.faults, self._t)

    @property
    def thrust_n(self) -> np.ndarray:
        """Rotor thrusts (N) before faults at the end of the last step: k_eta (Omega_i / sqrt(m_i))^2, what the
        rotor's speed makes on a healthy motor (the limited command itself without lag); a lost rotor's command."""
        root = np.sqrt(self._m)
        healthy = np.divide(self._rp["rotor_speeds"], root, out=np.zeros(4), where=root > 0)
        return np.where(root > 0, self._k_eta * healthy**2, self._command)

    def _derivative(self) -> dict:
        return self.multirotor.statedot(self._rp, self._control, 0.0)

    @property
    def specific_force_mps2(self) -> np.ndarray:
        """Specific force in the body frame (m/s^2) now: R(q)^T (v_dot + g e_z) from RotorPy's state derivative."""
        from scipy.spatial.transform import Rotation

        vdot = self._derivative()["vdot"]
        rotation = Rotation.from_quat(self._rp["q"]).as_matrix()  # body -> inertial, RotorPy's own convention
        return rotation.T @ (vdot + np.array([0.0, 0.0, self.vehicle.gravity_mps2]))

    @property
    def angular_acceleration_radps2(self) -> np.ndarray:
        """Body angular acceleration now (rad/s^2): RotorPy's omega_dot, with the added -D omega."""
        return np.array(self._derivative()["wdot"], dtype=float)

    # ------------------------------------------------------------------ integration
    def _speed_command(self, thrust_n) -> np.ndarray:
        """Rotor-speed commands (rad/s) of limited thrusts under the effectiveness applied now."""
        return np.sqrt(self._m) * np.sqrt(np.asarray(thrust_n) / self._k_eta)

    def _apply_effectiveness(self, m) -> None:
        """Motors of effectiveness ``m``: speed limits sqrt(m) x a healthy motor's; a change scales the speeds at once."""
        m = np.asarray(m, dtype=float)
        if self._m is not None and np.array_equal(m, self._m):
            return
        root = np.sqrt(m)
        if self._m is not None:
            before = np.sqrt(self._m)
            self._rp["rotor_speeds"] = self._rp["rotor_speeds"] * np.divide(root, before, out=np.zeros(4), where=before > 0)
        low, high = self._speed_limits
        self.multirotor.rotor_speed_min = root * low
        self.multirotor.rotor_speed_max = root * high
        self._m = m

    def step(self, thrust_cmd_n, duration_s: float) -> np.ndarray:
        """Hold ``thrust_cmd_n`` (4, N) for ``duration_s``, in sub-steps of 1 / rate_hz; returns the new state.

        Non-finite commands are rejected: a real ESC would not receive them either.
        """
        cmd = limited_thrust(thrust_cmd_n, self.vehicle)
        self._command = cmd
        if self.touchdown is not None:  # on the ground: it stays there
            self._t += duration_s
            return self.state
        x_before, t_before = self.state, self._t
        n = max(1, int(round(duration_s * self.rate_hz)))
        dt = duration_s / n
        t_end = self._t + duration_s
        self.multirotor.integrator_kwargs = {"method": "RK45", "first_step": dt}
        for _ in range(n):
            self._apply_effectiveness(effectiveness_at(self.faults, self._t))
            self._control = {"cmd_motor_speeds": self._speed_command(cmd)}
            if self.motor_time_constant_s == 0.0:
                self._rp["rotor_speeds"] = self._control["cmd_motor_speeds"].copy()
            self._set_wind()
            self._rp = self.multirotor.step(self._rp, self._control, dt)
            self._t += dt
        self._t = t_end
        if self.ground_z_m is not None and self._rp["x"][2] <= self.ground_z_m:
            self.touchdown, x = touch_down(x_before, t_before, self.state, self._t, self.ground_z_m)
            self._set_state(x, self._rp["rotor_speeds"])
            self._set_wind()
        return self.state
