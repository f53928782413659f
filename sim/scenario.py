"""Scenario files: initial state, duration, fault schedule, sensor noise, telemetry rates, wind, seed.

A scenario is a versioned YAML file (``schema: scenario``, ``version: 1``) validated by
the same loader as the companion's configuration, so errors name the file and the key.
Packaged scenarios live in ``sim/scenarios/``; :func:`load_scenario` accepts either a
path or the name of a packaged one (``fig4``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from companion import model
from companion.config import Aerodynamics, ConfigError, Vehicle, build, load_vehicle, override_vehicle, read_versioned_yaml
from firmware_bridge.rotations import quaternion_from_euler

from .plant import Fault
from .sensors import SensorNoise
from .wind import WindSettings

__all__ = ["PLANT_BACKENDS", "PlantAerodynamics", "PlantSettings", "WindSettings", "TelemetrySettings", "InitialState", "Scenario", "load_scenario", "packaged_scenarios"]


PLANT_BACKENDS = ("paper", "rotorpy")  # sim.plant.Plant; sim.rotorpy_plant.RotorpyPlant


@dataclass(frozen=True)
class PlantAerodynamics:
    """``plant.aerodynamics``: the air the ``rotorpy`` plant flies in (RotorPy's drag, inflow, lift and flapping).

    In the scenario file one of

    - ``off`` (the default): none, the paper's physics (YAML reads an unquoted ``off`` as false; both mean
      off). Read as None: :attr:`PlantSettings.aerodynamics` is None when off;
    - ``vehicle``: the vehicle's own ``aerodynamics:`` section (:class:`companion.config.Aerodynamics`);
    - a mapping of :class:`~companion.config.Aerodynamics` keys: the vehicle's coefficients with these
      replaced (a vehicle without the section: these alone, ``rotor_speed_max_radps`` among them;
      a coefficient not given is 0).

    The plant's vehicle (``plant.vehicle_overrides`` included) is the one whose section is read.
    :meth:`resolve` gives the coefficients flown. Only the rotorpy backend has these terms.
    """

    mode: str  # "vehicle" or "overrides"
    overrides: tuple[tuple[str, object], ...] = ()  # (key, value) pairs, sorted, of mode "overrides"

    @classmethod
    def _from_config(cls, value, err, file, key) -> PlantAerodynamics | None:
        if value is False or value == "off" or value is None:
            return None
        if value == "vehicle":
            return cls("vehicle")
        if isinstance(value, dict):
            # validate names and values now (rotor_speed_max_radps stands in if not given); merged at resolve()
            built = build(Aerodynamics, {"rotor_speed_max_radps": 1.0, **value}, file, key)
            return cls("overrides", tuple(sorted((k, getattr(built, k)) for k in value)))
        raise err(f"must be off, vehicle or a mapping of aerodynamic coefficients, got {value!r}"
                  + (" (YAML reads an unquoted on/yes as true: write vehicle)" if value is True else ""))

    def resolve(self, vehicle_aerodynamics: Aerodynamics | None, file: str = "scenario",
                key: str = "plant.aerodynamics") -> Aerodynamics | None:
        """The coefficients flown on the vehicle whose section is ``vehicle_aerodynamics``; None: off.
        Raises ConfigError naming ``file`` and ``key``."""
        if self.mode == "vehicle":
            if vehicle_aerodynamics is None:
                raise ConfigError(f"{file}: key '{key}': the vehicle has no aerodynamics section to fly "
                                  "(give the coefficients here, rotor_speed_max_radps among them, or off)")
            return vehicle_aerodynamics
        base = dataclasses.asdict(vehicle_aerodynamics) if vehicle_aerodynamics is not None else {}
        return build(Aerodynamics, {**base, **dict(self.overrides)}, file, key)


@dataclass(frozen=True)
class PlantSettings:
    """How the simulated vehicle differs from the controller's model.

    ``rate_hz``: integration rate. ``motor_time_constant_s``: the real motors' first-order
    lag (s); None means the vehicle's own value, i.e. what the controller believes.
    ``vehicle_overrides``: top-level vehicle keys (``mass_kg``, ``torque_coefficient_m``,
    ``thrust_max_n``, ``inertia_kgm2``, ...) of the vehicle that flies, for parameter
    mismatch; the controller keeps the scenario's vehicle.
    ``backend``: what integrates the flight: ``paper`` (default), the controller's own model
    (``sim.plant.Plant``); ``rotorpy``, RotorPy's multirotor (``sim.rotorpy_plant``, the
    ``rotorpy`` extra), an independent implementation of the same physics.
    ``aerodynamics`` (``rotorpy`` only): RotorPy's drag, inflow, lift and flapping terms
    (:class:`PlantAerodynamics`: ``vehicle`` or overrides; None: ``off``, the default, the paper's physics).
    ``centre_of_mass_offset_m`` (body frame, m; both backends): where the centre of mass sits from the
    centre of the rotors, where the controller's model has it (a payload or battery off-centre). The
    rotors' force F then has the moment (-r) x F about it: a steady torque in hover, (-r_y, r_x, 0) x
    the thrust, which no rotor fault makes. The inertia stays the vehicle's.
    """

    rate_hz: float = 1000.0
    motor_time_constant_s: float | None = None
    vehicle_overrides: dict = field(default_factory=dict)
    backend: str = "paper"
    aerodynamics: PlantAerodynamics | None = None
    centre_of_mass_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def _check(self, err):
        if self.rate_hz < 200.0:
            raise err("rate_hz", f"must be >= 200 Hz (the control rate), got {self.rate_hz}")
        if not all(math.isfinite(v) and abs(v) <= 0.1 for v in self.centre_of_mass_offset_m):
            raise err("centre_of_mass_offset_m", f"must be finite (m, body frame), each within 0.1 m, got {list(self.centre_of_mass_offset_m)}")
        if self.motor_time_constant_s is not None and self.motor_time_constant_s < 0:
            raise err("motor_time_constant_s", f"must be >= 0, got {self.motor_time_constant_s}")
        if self.backend not in PLANT_BACKENDS:
            raise err("backend", f"must be one of {', '.join(PLANT_BACKENDS)}, got {self.backend!r}")
        if self.aerodynamics is not None and self.backend != "rotorpy":
            raise err("aerodynamics", f"only the rotorpy backend models aerodynamics (backend: rotorpy), got backend {self.backend!r}")


@dataclass(frozen=True)
class TelemetrySettings:
    """The rates (Hz) at which the autopilot samples and streams each message, as a real link carries them.

    None: one sample per control period (the contract's lockstep; in real time, the rate the
    companion requests). A rate set here is what the link carries: in real time the
    autopilot streams min(requested, this). ``jitter_s``: each sample time is its nominal
    time plus a uniform offset in [-jitter_s, +jitter_s] (seeded from the scenario seed).
    ``send_delay_max_s`` (real time only): each HIGHRES_IMU is sent a uniform random time in
    [0, send_delay_max_s] after it was sampled, its stamp the sample's time, as PX4's telemetry
    thread sends it after the sensor's sampling (seeded; the autopilot's loop waits meanwhile).
    """

    imu_rate_hz: float | None = None
    attitude_rate_hz: float | None = None
    position_rate_hz: float | None = None
    jitter_s: float = 0.0
    send_delay_max_s: float = 0.0

    def _check(self, err):
        for key in ("imu_rate_hz", "attitude_rate_hz", "position_rate_hz"):
            rate = getattr(self, key)
            if rate is not None and not 0.0 < rate <= 1000.0:
                raise err(key, f"must be in (0, 1000] Hz, got {rate}")
        fastest = max((r for r in (self.imu_rate_hz, self.attitude_rate_hz, self.position_rate_hz) if r is not None), default=None)
        if not self.jitter_s >= 0.0:
            raise err("jitter_s", f"must be >= 0, got {self.jitter_s}")
        if fastest is not None and self.jitter_s >= 0.5 / fastest:
            raise err("jitter_s", f"must be below half the shortest interval ({0.5 / fastest:g} s), got {self.jitter_s}")
        if not 0.0 <= self.send_delay_max_s <= 0.05:
            raise err("send_delay_max_s", f"must be in [0, 0.05] s, got {self.send_delay_max_s}")


@dataclass(frozen=True)
class InitialState:
    """Initial position (m), velocity (m/s), ZYX Euler attitude (rad), body rates (rad/s); z up."""

    position_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rate_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def state(self) -> np.ndarray:
        """The 13-element model state."""
        x = model.hover_state(self.position_m)
        x[model.VELOCITY] = self.velocity_mps
        x[model.RATE] = self.rate_radps
        x[model.QUATERNION] = quaternion_from_euler(*self.euler_rad)
        return x


@dataclass(frozen=True)
class _ScenarioFile:
    name: str
    duration_s: float
    description: str = ""
    seed: int = 0
    vehicle: str | None = None  # path of a vehicle YAML, relative to the scenario; None = Clover 4.2
    vehicle_overrides: dict = field(default_factory=dict)  # top-level vehicle keys, for plant and controller
    control_period_s: float = 0.005
    plant: PlantSettings = field(default_factory=PlantSettings)
    initial: InitialState = field(default_factory=InitialState)
    faults: tuple[Fault, ...] = ()
    sensors: SensorNoise = field(default_factory=lambda: SensorNoise(enabled=False))
    telemetry: TelemetrySettings = field(default_factory=TelemetrySettings)
    ground_z_m: float | None = None  # a ground plane at this height (inertial z up, m); None: none
    wind: WindSettings | None = None  # the air's velocity (sim.wind); None: still air

    def _check(self, err):
        if self.ground_z_m is not None and not self.ground_z_m < self.initial.position_m[2]:
            raise err("ground_z_m", f"must be below the initial position ({self.initial.position_m[2]} m), got {self.ground_z_m}")
        if not self.duration_s > 0:
            raise err("duration_s", f"must be > 0, got {self.duration_s}")
        if not self.control_period_s > 0:
            raise err("control_period_s", f"must be > 0, got {self.control_period_s}")
        for i, f in enumerate(self.faults):
            if f.time_s > self.duration_s:
                raise err(f"faults[{i}].time_s", f"is after the end of the run ({self.duration_s} s)")


@dataclass(frozen=True)
class Scenario:
    """A loaded, validated scenario."""

    name: str
    description: str
    duration_s: float
    seed: int
    control_period_s: float
    vehicle: Vehicle  # what the controller believes
    plant_vehicle: Vehicle  # what flies: the vehicle with the plant's overrides and motor lag
    plant: PlantSettings
    initial_state: np.ndarray
    faults: tuple[Fault, ...]
    sensors: SensorNoise
    telemetry: TelemetrySettings
    ground_z_m: float | None  # ground plane height (m, inertial z up); None: no ground
    path: Path
    vehicle_path: Path | None  # None: the packaged Clover 4.2
    wind: WindSettings | None = None  # the air's velocity (sim.wind: inertial, +x north, +y west, +z up); None: still air

    @property
    def plant_aerodynamics(self) -> Aerodynamics | None:
        """The aerodynamic coefficients the plant flies (``plant.aerodynamics`` on the plant's vehicle); None: off."""
        settings = self.plant.aerodynamics
        return None if settings is None else settings.resolve(self.plant_vehicle.aerodynamics, self.path.name)

    @property
    def stream_rates_hz(self) -> dict[str, float]:
        """Message name -> the rate (Hz) it is sampled at in lockstep and in the one-process runner."""
        control_rate_hz = 1.0 / self.control_period_s
        t = self.telemetry
        return {
            "LOCAL_POSITION_NED": t.position_rate_hz or control_rate_hz,
            "ATTITUDE_QUATERNION": t.attitude_rate_hz or control_rate_hz,
            "HIGHRES_IMU": t.imu_rate_hz or control_rate_hz,
        }

    @property
    def link_rates_hz(self) -> dict[str, float]:
        """Message name -> the most the link carries (Hz) in real time; only the streams the scenario limits."""
        t = self.telemetry
        rates = {"LOCAL_POSITION_NED": t.position_rate_hz, "ATTITUDE_QUATERNION": t.attitude_rate_hz, "HIGHRES_IMU": t.imu_rate_hz}
        return {name: rate for name, rate in rates.items() if rate is not None}

    @property
    def imu_period_s(self) -> float:
        """Nominal interval between HIGHRES_IMU samples (s): one control cycle of the companion."""
        return 1.0 / self.stream_rates_hz["HIGHRES_IMU"]


def packaged_scenarios() -> dict[str, Path]:
    """Name -> path of the scenarios shipped with ``sim``."""
    folder = Path(str(resources.files("sim") / "scenarios"))
    return {p.stem: p for p in sorted(folder.glob("*.yaml"))}


def load_scenario(path_or_name) -> Scenario:
    """Load a scenario file, or a packaged scenario by name (e.g. ``'fig4'``)."""
    path = Path(path_or_name)
    if not path.exists() and str(path_or_name) in packaged_scenarios():
        path = packaged_scenarios()[str(path_or_name)]
    data = read_versioned_yaml(path, "scenario", 1)
    spec = build(_ScenarioFile, data, path.name)
    vehicle_path = None if spec.vehicle is None else path.parent / spec.vehicle
    vehicle = override_vehicle(load_vehicle(vehicle_path), spec.vehicle_overrides, f"{path.name}: vehicle_overrides")
    plant_overrides = dict(spec.plant.vehicle_overrides)
    if spec.plant.motor_time_constant_s is not None:
        plant_overrides["motor_time_constant_s"] = spec.plant.motor_time_constant_s
    plant_vehicle = override_vehicle(vehicle, plant_overrides, f"{path.name}: plant.vehicle_overrides")
    sensors = spec.sensors
    if spec.telemetry.imu_rate_hz is not None and "imu_rate_hz" not in (data.get("sensors") or {}):
        # the discrete IMU noise is density * sqrt(rate): one sample per HIGHRES_IMU
        sensors = replace(sensors, imu_rate_hz=spec.telemetry.imu_rate_hz)
    scenario = Scenario(
        name=spec.name,
        description=spec.description,
        duration_s=spec.duration_s,
        seed=spec.seed,
        control_period_s=spec.control_period_s,
        vehicle=vehicle,
        plant_vehicle=plant_vehicle,
        plant=spec.plant,
        initial_state=spec.initial.state(),
        faults=spec.faults,
        sensors=sensors,
        telemetry=spec.telemetry,
        ground_z_m=spec.ground_z_m,
        path=path,
        vehicle_path=vehicle_path,
        wind=spec.wind,
    )
    scenario.plant_aerodynamics  # noqa: B018 (resolved now: raises ConfigError naming the key)
    return scenario
