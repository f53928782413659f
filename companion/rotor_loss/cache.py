"""Which rotor losses are planned, and the plans' cache (:func:`load_transitions`).

A plan's key (:func:`_plan_key`) is what shapes it: the source of :mod:`.plan` and of the project
modules it builds on (the model, the rotations), the vehicle's physics (its air included) and :data:`PLAN_SETTINGS`.
The tracker (:mod:`.tracker`) is designed from the plan at start-up and is not cached.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from firmware_bridge import rotations

from .. import model
from ..cache import building, cache_dir, content_hash
from ..config import EquilibriumObjective, Vehicle, config_hash
from . import plan as plan_module
from .plan import Transition, plan_transition

__all__ = ["PLAN_SETTINGS", "half_turned", "load_transitions", "lost_rotors_with_hover"]

log = logging.getLogger(__name__)

#: what the plans are solved with (changing any of it plans afresh)
PLAN_SETTINGS = {"delay_s": 0.02, "tilt_limit_rad": 1.0, "rate_fraction": 0.9, "horizon_s": 2.5, "intervals": 125}


def _plan_key(vehicle: Vehicle, rotor: int) -> str:
    # the plan depends on the physics alone, not on the name or the table's equilibrium objective
    physics = dataclasses.replace(vehicle, name="", source="", equilibrium=EquilibriumObjective())
    sources = [Path(m.__file__).read_bytes() for m in (plan_module, model, rotations)]
    air = dataclasses.asdict(vehicle.aerodynamics) if vehicle.aerodynamics is not None else None  # not in config_hash
    return content_hash("rotor-loss-plan", config_hash(physics), air, rotor, PLAN_SETTINGS, *sources)


def _plan_rotor(args) -> Transition | str:
    """The plan, or why there is none (IPOPT's message)."""
    vehicle, rotor, guess = args
    try:
        return plan_transition(vehicle, rotor, guess=guess, **PLAN_SETTINGS)
    except RuntimeError as exc:
        return str(exc).splitlines()[-1]


def lost_rotors_with_hover(vehicle: Vehicle) -> list[int]:
    """The rotors (1..4) whose complete loss leaves a hover equilibrium within the gyro range."""
    from ..equilibrium.solver import solve_equilibrium

    out = []
    for rotor in range(1, 5):
        m = [1.0] * 4
        m[rotor - 1] = 0.0
        if solve_equilibrium(m, vehicle).class_letter in ("a", "b"):
            out.append(rotor)
    return out


def _half_turn_partners(vehicle: Vehicle) -> dict[int, int] | None:
    """Rotor i -> the rotor at -position_i spinning the same way, for every rotor; None if the
    vehicle is not symmetric under a half turn about body z (then each loss is planned)."""
    out = {}
    for i, a in enumerate(vehicle.rotors):
        for j, b in enumerate(vehicle.rotors):
            if a.spin == b.spin and np.allclose(np.asarray(b.position_m), -np.asarray(a.position_m), atol=1e-9):
                out[i + 1] = j + 1
    return out if len(out) == len(vehicle.rotors) else None


def half_turned(plan: Transition, partners: dict[int, int]) -> Transition:
    """The plan of the partner rotor's loss: everything turned by pi about the vertical (world
    and body alike: positions, velocities and body rates (-x, -y, z), q -> (q0, -q1, -q2, q3)),
    each rotor's thrust given to its partner. Exact for a vehicle that is symmetric under that
    turn (diagonal inertia and drag, :func:`_half_turn_partners`)."""
    flip = np.array([-1.0, -1.0, 1.0])
    x = plan.states.copy()
    for part in (model.POSITION, model.VELOCITY, model.RATE):
        x[:, part] *= flip
    x[:, 10:12] *= -1.0
    order = [partners[k + 1] - 1 for k in range(4)]  # the new rotor k sits where old partner(k) sat
    if x.shape[1] > model.STATE_SIZE:  # the rotors' thrusts of a motor lag
        x[:, model.THRUST] = x[:, [model.STATE_SIZE + i for i in order]]
    return Transition(partners[plan.rotor], plan.dt_s, plan.hold_intervals, x, plan.thrust_n[:, order].copy(),
                      plan.spin_radps, plan.peak_m)


def load_transitions(vehicle: Vehicle, *, workers: int = 2) -> dict[int, Transition]:
    """The planned manoeuvre of each rotor whose loss the vehicle can hover through, from the
    cache, planned first (IPOPT, ~20 s each; one of each half-turn-symmetric pair) if missing or
    stale. With a motor lag each plan starts from the lag-free one. A loss that IPOPT finds no plan
    for is left to the NMPC (logged; the failure is cached too)."""
    rotors = lost_rotors_with_hover(vehicle)
    partners = _half_turn_partners(vehicle) or {}
    solve = [r for r in rotors if not (partners.get(r, r) < r and partners[r] in rotors)]
    folder = cache_dir("rotor_loss")
    paths = {r: folder / f"plan-{_plan_key(vehicle, r)[:20]}.npz" for r in solve}
    if any(not paths[r].exists() for r in solve):
        with building(paths[solve[0]]):
            _plan_missing(vehicle, [r for r in solve if not paths[r].exists()], paths, workers)  # others' plans kept
    out = {}
    for rotor in solve:
        with np.load(paths[rotor], allow_pickle=False) as data:
            if "failed" in data:
                log.warning("no planned manoeuvre for the loss of rotor %d (%s): the NMPC flies it", rotor, data["failed"])
                continue
            out[rotor] = Transition.from_arrays(data)
        if partners.get(rotor, rotor) != rotor and partners[rotor] in rotors:
            out[partners[rotor]] = half_turned(out[rotor], partners)
    return dict(sorted(out.items()))


def _plan_missing(vehicle: Vehicle, missing: list[int], paths: dict, workers: int) -> None:
    """Plan the manoeuvres of the ``missing`` rotors and save each at ``paths[rotor]``."""
    if not missing:
        return
    guesses = {}
    if vehicle.motor_time_constant_s > 0.0:
        guesses = load_transitions(dataclasses.replace(vehicle, motor_time_constant_s=0.0), workers=workers)
    log.info("planning the rotor-loss manoeuvres of rotors %s (IPOPT, ~20 s each)", missing)
    with ProcessPoolExecutor(max_workers=max(1, min(workers, len(missing)))) as pool:
        for rotor, plan in zip(missing, pool.map(_plan_rotor, [(vehicle, r, guesses.get(r)) for r in missing])):
            tmp = paths[rotor].with_name(paths[rotor].name + f".{os.getpid()}.tmp.npz")
            np.savez(tmp, **(plan.as_arrays() if isinstance(plan, Transition) else {"failed": np.array(plan)}))
            os.replace(tmp, paths[rotor])
