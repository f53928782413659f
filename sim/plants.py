"""The plant a scenario flies: its ``plant.backend`` picks the implementation of :class:`~sim.plant.PlantBackend`.

- ``paper`` (default): :class:`sim.plant.Plant`, RK4 on the controller's own model (``companion.model``);
- ``rotorpy``: :class:`sim.rotorpy_plant.RotorpyPlant`, RotorPy's multirotor (the ``rotorpy`` extra): the
  same physics written by others (and, with ``plant.aerodynamics``, more of it), to check the
  controller against dynamics it did not write.

Both fly the scenario's ``plant_vehicle`` (its plant overrides and motor lag) at ``plant.rate_hz``, with
its fault schedule and ground, and in its wind (``wind:``, :mod:`sim.wind`, sampled at the plant's
sub-steps and seeded from the scenario's seed). How each backend feels the wind:

- ``rotorpy``: the wind is RotorPy's state ``wind``, so its airspeed, and every aerodynamic term with
  ``plant.aerodynamics`` on (frame drag, rotor drag, inflow, translational lift), feel it. With
  aerodynamics off RotorPy has nothing the wind acts through: no effect (a warning is logged).
- ``paper``: the controller's model has no translational drag; the wind acts through one added term,
  the frame drag F = c |v_air| v_air (v_air the air's velocity relative to the vehicle, body axes) with
  the plant vehicle's ``aerodynamics.parasitic_drag_ns2pm2`` c (:mod:`sim.plant`). A vehicle without
  those coefficients feels no wind on this backend (a warning is logged).

A calm wind (zero mean, no gusts) is no wind: the flight is the one without a ``wind:`` section, bit for bit.
"""

from __future__ import annotations

import dataclasses
import logging

from .plant import Plant, PlantBackend
from .scenario import PLANT_BACKENDS, PlantAerodynamics, Scenario
from .wind import WindProcess

__all__ = ["make_plant", "make_wind", "with_backend"]

log = logging.getLogger(__name__)


def make_wind(scenario: Scenario) -> WindProcess | None:
    """The scenario's wind on the plant's sub-step grid (1 / ``plant.rate_hz``), seeded from its seed; None: still air."""
    if scenario.wind is None or scenario.wind.calm:
        return None
    return WindProcess(scenario.wind, scenario.seed, 1.0 / scenario.plant.rate_hz)


def make_plant(scenario: Scenario) -> PlantBackend:
    """The plant of ``scenario`` (not yet reset to its initial state: call ``reset(0, scenario.initial_state)``)."""
    vehicle, settings = scenario.plant_vehicle, scenario.plant
    wind = make_wind(scenario)
    if settings.backend == "rotorpy":
        from .rotorpy_plant import RotorpyPlant

        aerodynamics = scenario.plant_aerodynamics
        if wind is not None and aerodynamics is None:
            log.warning("%s: the wind has no effect on the rotorpy backend without aerodynamics (plant.aerodynamics: off)",
                        scenario.name)
        return RotorpyPlant(vehicle, settings.rate_hz, vehicle.motor_time_constant_s, scenario.faults, scenario.ground_z_m,
                            aerodynamics=aerodynamics, wind=wind, centre_of_mass_offset_m=settings.centre_of_mass_offset_m)
    if settings.backend != "paper":
        raise ValueError(f"plant.backend must be one of {', '.join(PLANT_BACKENDS)}, got {settings.backend!r}")
    plant = Plant(vehicle, settings.rate_hz, vehicle.motor_time_constant_s, scenario.faults, scenario.ground_z_m, wind=wind,
                  centre_of_mass_offset_m=settings.centre_of_mass_offset_m)
    if wind is not None and plant.frame_drag_ns2pm2 is None:
        log.warning("%s: the wind has no effect on the paper backend: the vehicle has no aerodynamics.parasitic_drag_ns2pm2",
                    scenario.name)
    return plant


def with_backend(scenario: Scenario, backend: str, aerodynamics="off", wind="keep") -> Scenario:
    """``scenario`` flown on another plant ``backend`` (``paper`` or ``rotorpy``), everything else kept.

    ``aerodynamics`` (rotorpy only): ``off`` (or None; the paper's physics), ``vehicle`` (the plant
    vehicle's coefficients), a mapping of coefficient overrides, or a :class:`~sim.scenario.PlantAerodynamics`.
    ``wind``: ``keep`` the scenario's, None for still air, or a :class:`~sim.wind.WindSettings`.
    Raises ValueError (ConfigError) naming the key, as a scenario file with these settings would.
    """
    if aerodynamics is not None and not isinstance(aerodynamics, PlantAerodynamics):
        aerodynamics = PlantAerodynamics._from_config(aerodynamics, lambda msg: ValueError(f"plant.aerodynamics: {msg}"),
                                                      scenario.path.name, "plant.aerodynamics")
    settings = dataclasses.replace(scenario.plant, backend=backend, aerodynamics=aerodynamics)
    settings._check(lambda key, msg: ValueError(f"plant.{key}: {msg}"))
    out = dataclasses.replace(scenario, plant=settings, wind=scenario.wind if wind == "keep" else wind)
    out.plant_aerodynamics  # noqa: B018 (resolved now: raises ConfigError naming the key)
    return out
