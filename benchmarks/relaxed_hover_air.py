"""Which spinning hovers RotorPy's physics admits after the loss of one rotor, air by air.

    python benchmarks/relaxed_hover_air.py [--rotor 1] [--aero-scales 0 0.5 1 1.5 2]

A truth the controller did not write: the steady states of RotorPy's own ``Multirotor`` wrench
(``compute_body_wrench``: rotor thrust, H force, inflow, translational lift, flapping, frame drag;
with the paper's rotational drag -D omega, as :mod:`sim.rotorpy_plant` adds it), for the 2000 deg/s
Clover of the ``rotorpy_rotor_loss_*`` scenarios with rotor ROTOR stopped and its aerodynamic
coefficients multiplied by each ``--aero-scales`` entry (0: aerodynamics off, the paper's physics).

A relaxed hover spins at a constant rate Omega about the inertial vertical, every rotor at a
constant speed, the centre of mass on a circle at constant height. In the body frame that is a
constant state: body rate omega = Omega e (e: the inertial vertical in the body frame), velocity
v with v . e = 0 (still air: the airspeed is v), and

    M(omega, speeds, v) - omega x J omega = 0          (Euler, body frame)
    F(omega, speeds, v) - m g e - m omega x v = 0      (Newton, body frame)

seven equations in nine unknowns: the tilt of e (2), Omega, the three running rotors' speeds and v
(3). The least circle radius |v| / |Omega| over them, the speeds within RotorPy's limits, is the
floor of the position error of a vehicle that holds any relaxed hover of that air (its centre of
mass is on the circle; a flight whose rotor speeds vary is not bounded by it). Found by SLSQP on
all nine unknowns from least-squares solutions of the equations with the lost rotor's diagonal
partner at RotorPy's least speed, 72 starts; a point is kept when every equation holds to 1e-9
(N, N m, m/s): the least found, not a certified global minimum. Two branches: near level (the one
the controller's plans end on, the partner at its least speed), and steep, fast-spinning hovers
with a rotor at its greatest speed, which fly smaller circles in air.

Reading it against ``benchmarks/independent_plant.py``, whose rotor-loss flights settle on the near-level
branch at the spin of their air: aerodynamics off, that hover is the controller's own
(companion.rotor_loss: 6.94 rad/s, 27.6 mm); with air, the circle its flights cannot fly inside.
Takes about 9 minutes (RotorPy's wrench in Python, 72 starts per air).
Prints a table; the last line is one JSON object of the figures (units in the keys).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass

import harness
import numpy as np
from scipy.optimize import least_squares, minimize

harness.measure_this_checkout()

from independent_plant import flight_scenario  # noqa: E402  (benchmarks/independent_plant.py)

from companion.rotor_loss.plan import diagonal_partner  # noqa: E402
from sim.rotorpy_plant import RotorpyPlant  # noqa: E402

RESIDUAL_TOLERANCE = 1e-9  # N and N m: the largest equation residual of a solution
NEAR_LEVEL_RAD = 0.5  # a relaxed hover tilted less than this (rad) is of the branch the controller's plans end on


@dataclass(frozen=True)
class SteadySpin:
    """One relaxed hover, in the body frame: ``spin_radps`` Omega (inertial yaw rate, signed), ``tilt_rad``
    (body z from the vertical), ``vertical`` e (3), ``speeds_radps`` (4, the lost rotor's 0),
    ``velocity_mps`` v (3, body frame), ``circle_m`` |v| / |Omega|."""

    spin_radps: float
    tilt_rad: float
    vertical: np.ndarray
    speeds_radps: np.ndarray
    velocity_mps: np.ndarray

    @property
    def circle_m(self) -> float:
        return float(np.linalg.norm(self.velocity_mps) / abs(self.spin_radps))


class RelaxedHovers:
    """The relaxed hovers of RotorPy's physics for ``rotor`` (1..4) lost, air x ``aero_scale``."""

    def __init__(self, rotor: int, aero_scale: float):
        scenario = flight_scenario(f"rotorpy_rotor_loss_{rotor}", None, "rotorpy", "vehicle", aero_scale if aero_scale > 0 else 1.0)
        plant = RotorpyPlant(scenario.plant_vehicle, aerodynamics=scenario.plant_aerodynamics if aero_scale > 0 else None)
        self.multirotor, params, self.vehicle = plant.multirotor, plant.params, scenario.plant_vehicle
        self.speed_min, self.speed_max = params["rotor_speed_min"], params["rotor_speed_max"]
        self.k_eta = params["k_eta"]
        self.inertia = np.array(self.vehicle.inertia_diag)
        self.lost = rotor - 1
        self.partner = diagonal_partner(self.vehicle, rotor) - 1
        self.adjacent = [i for i in range(4) if i not in (self.lost, self.partner)]
        # the lost rotor's reaction torque is missing: the vehicle turns the other way
        self.spin_sign = -float(params["rotor_directions"][self.lost])

    def _hover(self, z) -> SteadySpin:
        """z = (tilt rad, its azimuth rad, Omega rad/s, the speeds of the partner and the two others / the
        speed limit, v m/s)."""
        tilt, azimuth, spin = z[0:3]
        e = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
        speeds = np.zeros(4)
        speeds[[self.partner, *self.adjacent]] = np.asarray(z[3:6]) * self.speed_max
        return SteadySpin(float(spin), float(tilt), e, speeds, np.array(z[6:9]))

    def residual(self, hover: SteadySpin) -> np.ndarray:
        """The seven equations (module docstring): N m, N, m/s."""
        e, v = hover.vertical, hover.velocity_mps
        omega = hover.spin_radps * e
        force, moment = self.multirotor.compute_body_wrench(omega, hover.speeds_radps, v)
        mass, gravity = self.vehicle.mass_kg, self.vehicle.gravity_mps2
        euler = moment - np.cross(omega, self.inertia * omega)
        newton = force - mass * gravity * e - mass * np.cross(omega, v)
        return np.concatenate([euler, newton, [v @ e]])

    def solve_from(self, tilt_rad: float, azimuth_rad: float, spin_radps: float) -> SteadySpin | None:
        """One start (the tilt of e, its azimuth in the body frame, |Omega|): the equations solved with the partner
        at its least speed, then the circle minimised over all nine unknowns from there (module docstring).
        The minimiser's hover if it holds the equations, else the start's; None if neither does."""
        least = self.speed_min / self.speed_max
        spin_range = (0.0, 30.0) if self.spin_sign > 0 else (-30.0, 0.0)
        bounds = [(0.0, 1.5), (-4 * np.pi, 4 * np.pi), spin_range, (least, 1.0), (least, 1.0), (least, 1.0)] + [(-5.0, 5.0)] * 3
        partner_fixed = bounds[:3] + [(least, least + 1e-12)] + bounds[4:]
        hover_speed = np.sqrt(self.vehicle.mass_kg * self.vehicle.gravity_mps2 / 2 / self.k_eta) / self.speed_max
        z0 = [tilt_rad, azimuth_rad, self.spin_sign * spin_radps, least, hover_speed, hover_speed, 0.0, 0.0, 0.0]
        start = least_squares(lambda z: self.residual(self._hover(z)), z0, bounds=tuple(zip(*partner_fixed)),
                              xtol=1e-15, ftol=1e-15, gtol=1e-15).x
        if np.max(np.abs(self.residual(self._hover(start)))) > RESIDUAL_TOLERANCE:
            return None
        fit = minimize(lambda z: (z[6:9] @ z[6:9]) / z[2] ** 2, start, method="SLSQP", bounds=bounds,
                       constraints=[{"type": "eq", "fun": lambda z: self.residual(self._hover(z))}],
                       options={"maxiter": 1000, "ftol": 1e-16})
        for z in (fit.x, start):
            hover = self._hover(z)
            if np.max(np.abs(self.residual(hover))) <= RESIDUAL_TOLERANCE:
                return hover
        return None

    def least_circles(self) -> tuple[SteadySpin | None, SteadySpin | None]:
        """The relaxed hovers of least circle (module docstring) spinning the lost rotor's way, of all found
        and of those tilted less than :data:`NEAR_LEVEL_RAD` (None: none found), over the 72 starts."""
        best = level = None
        for tilt in (0.05, 0.15, 0.4, 1.0):
            for azimuth in np.linspace(0.0, 2 * np.pi, 6, endpoint=False):
                for spin in (4.0, 7.0, 10.0):
                    hover = self.solve_from(tilt, azimuth, spin)
                    if hover is None:
                        continue
                    if best is None or hover.circle_m < best.circle_m:
                        best = hover
                    if hover.tilt_rad < NEAR_LEVEL_RAD and (level is None or hover.circle_m < level.circle_m):
                        level = hover
        return best, level


def _figures(hover: SteadySpin | None) -> dict:
    if hover is None:
        return {"least_circle_m": None, "spin_radps": None, "tilt_rad": None, "rotor_speeds_radps": None}
    return {"least_circle_m": hover.circle_m, "spin_radps": hover.spin_radps, "tilt_rad": hover.tilt_rad,
            "rotor_speeds_radps": [round(float(s), 1) for s in hover.speeds_radps]}


def survey(rotor: int, aero_scale: float) -> dict:
    hovers = RelaxedHovers(rotor, aero_scale)
    best, level = hovers.least_circles()
    return {"aero_scale": aero_scale, "rotor_speed_limits_radps": [hovers.speed_min, hovers.speed_max],
            "any_tilt": _figures(best), "near_level": _figures(level)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rotor", type=int, default=1, choices=(1, 2, 3, 4))
    parser.add_argument("--aero-scales", type=float, nargs="+", default=(0.0, 0.5, 1.0, 1.5, 2.0))
    args = parser.parse_args(argv)
    logging.disable(logging.WARNING)
    start = time.perf_counter()
    results = [survey(args.rotor, scale) for scale in args.aero_scales]
    low, high = results[0]["rotor_speed_limits_radps"]
    print(f"relaxed hovers of least circle of RotorPy's physics, rotor {args.rotor} lost (2000 deg/s Clover; rotor "
          f"speeds {low:.0f}-{high:.0f} rad/s): of all found, and of those tilted less than {NEAR_LEVEL_RAD} rad")
    print(f"{'air':<6} {'hovers':<11} {'least circle (mm)':>18} {'spin (rad/s)':>13} {'tilt (rad)':>11}  rotor speeds (rad/s)")
    for r in results:
        for name, label in (("any_tilt", "any tilt"), ("near_level", "near level")):
            h = r[name]
            if h["least_circle_m"] is None:
                print(f"x{r['aero_scale']:<5g} {label:<11} {'none found':>18}")
                continue
            speeds = " ".join(f"{s:.0f}" for s in h["rotor_speeds_radps"])
            print(f"x{r['aero_scale']:<5g} {label:<11} {1e3 * h['least_circle_m']:>18.1f} {h['spin_radps']:>13.3f} {h['tilt_rad']:>11.3f}  {speeds}")
    print(json.dumps({"rotor": args.rotor, "airs": results, "wall_s": round(time.perf_counter() - start, 1)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
