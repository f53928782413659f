"""The vehicle file's optional ``aerodynamics:`` section (companion.config.Aerodynamics).

Only the simulated plants read it; the controller's model has no translational drag. The packaged
Clover values are scaled from RotorPy's shipped vehicles (their files cite the measurements):
recomputed here from those files, so the YAML's numbers and the arithmetic in its comments agree.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import pytest
import yaml

from companion.config import Aerodynamics, ConfigError, config_hash, default_path, load_vehicle, override_vehicle, vehicle_yaml

CLOVER = load_vehicle()
WIDE = load_vehicle(default_path("vehicle").parent / "clover42_2000dps.yaml")
PROPELLER_RADIUS_M = 0.0635  # 5-inch (the YAML's assumption)
CRAZYFLIE_BRUSHLESS_RADIUS_M = 0.0275  # 55 mm propellers
HUMMINGBIRD_SPAN_M = 0.17 + 0.10  # arm + rotor radius of RotorPy's hummingbird_params


def written(tmp_path, aerodynamics):
    data = yaml.safe_load(default_path("vehicle").read_text())
    if aerodynamics is None:
        del data["aerodynamics"]
    else:
        data["aerodynamics"] = aerodynamics
    path = tmp_path / "quad.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_the_packaged_clovers_carry_the_same_coefficients_and_the_paper_s_motor_model():
    a = CLOVER.aerodynamics
    assert a is not None and WIDE.aerodynamics == a
    assert a.rotor_speed_max_radps == 3000.0
    assert min(a.parasitic_drag_ns2pm2) > 0 and a.rotor_drag_ns2pm > 0 and a.induced_inflow_ns2pm > 0
    assert a.translational_lift_ns2pm2 > 0 and a.flapping_nms2pm == 0.0
    assert CLOVER.motor_time_constant_s == WIDE.motor_time_constant_s == 0.0  # the paper's, kept


def test_the_clover_values_are_rotorpys_measured_vehicles_scaled():
    from rotorpy.vehicles.crazyfliebrushless_params import quad_params as brushless
    from rotorpy.vehicles.hummingbird_params import quad_params as hummingbird

    a = CLOVER.aerodynamics
    k_eta = CLOVER.thrust_max_n / a.rotor_speed_max_radps**2
    # rotor drag and inflow: k R / k_eta kept (force / thrust a function of the advance ratio)
    for key, theirs in (("rotor_drag_ns2pm", brushless["k_d"]), ("induced_inflow_ns2pm", brushless["k_z"])):
        group = theirs * CRAZYFLIE_BRUSHLESS_RADIUS_M / brushless["k_eta"]
        assert getattr(a, key) == pytest.approx(group * k_eta / PROPELLER_RADIUS_M, rel=5e-3), key
    # translational lift ~ disc area
    assert a.translational_lift_ns2pm2 == pytest.approx(
        brushless["k_h"] * (PROPELLER_RADIUS_M / CRAZYFLIE_BRUSHLESS_RADIUS_M) ** 2, rel=5e-3)
    # frame drag ~ (span)^2
    span = math.hypot(*CLOVER.rotors[0].position_m) + PROPELLER_RADIUS_M
    ratio = (span / HUMMINGBIRD_SPAN_M) ** 2
    expected = [hummingbird["c_Dx"] * ratio, hummingbird["c_Dy"] * ratio, hummingbird["c_Dz"] * ratio]
    assert list(a.parasitic_drag_ns2pm2) == pytest.approx(expected, rel=5e-3)
    assert hummingbird["k_flap"] == brushless["k_flap"] == 0.0 == a.flapping_nms2pm
    # the static thrust coefficient the comment quotes for Omega_max
    n_revps = a.rotor_speed_max_radps / (2 * math.pi)
    assert CLOVER.thrust_max_n / (1.225 * n_revps**2 * (2 * PROPELLER_RADIUS_M) ** 4) == pytest.approx(0.139, abs=5e-4)


def test_the_coefficients_are_not_part_of_the_controller_s_hash():
    """The NMPC code, the equilibrium tables and the rotor-loss plans are keyed by config_hash: the air is not theirs."""
    bare = dataclasses.replace(CLOVER, aerodynamics=None)
    other = dataclasses.replace(CLOVER, aerodynamics=Aerodynamics(2000.0, rotor_drag_ns2pm=1.0))
    assert config_hash(bare) == config_hash(CLOVER) == config_hash(other)
    assert config_hash(dataclasses.replace(CLOVER, mass_kg=0.9)) != config_hash(CLOVER)


def test_only_the_rotor_loss_manoeuvre_of_the_controller_reads_them():
    """Of the companion's modules only its configuration, the model's aerodynamic wrench and the rotor-loss
    manoeuvre's plan, plan cache and relaxed hovers read them (``.aerodynamics`` or ``Aerodynamics``): the
    NMPC, the diagnosis, the disturbance observer and the equilibrium analysis fly eq. (10)."""
    folder = Path(default_path("vehicle")).parents[1]
    reads = re.compile(r"\.aerodynamics\b|\bAerodynamics\b")
    readers = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.py") if reads.search(p.read_text()))
    assert readers == ["config.py", "model.py", "rotor_loss/cache.py", "rotor_loss/plan.py", "rotor_loss/relaxed_hover.py"]


def test_the_section_is_optional_and_round_trips(tmp_path):
    assert load_vehicle(written(tmp_path, None)).aerodynamics is None
    assert load_vehicle(written(tmp_path, {"rotor_speed_max_radps": 2500.0})).aerodynamics == Aerodynamics(2500.0)
    path = tmp_path / "again.yaml"
    path.write_text(vehicle_yaml(CLOVER))
    assert load_vehicle(path) == CLOVER
    assert override_vehicle(CLOVER, {"aerodynamics": None}, "here").aerodynamics is None


@pytest.mark.parametrize(
    "section, error",
    [
        ({"rotor_drag_ns2pm": 1e-4}, "key 'aerodynamics.rotor_speed_max_radps': missing"),
        ({"rotor_speed_max_radps": 0.0}, "key 'aerodynamics.rotor_speed_max_radps': must be > 0"),
        ({"rotor_speed_max_radps": 3000.0, "rotor_drag_ns2pm": -1e-4}, "key 'aerodynamics.rotor_drag_ns2pm': must be >= 0"),
        ({"rotor_speed_max_radps": 3000.0, "parasitic_drag_ns2pm2": [0.1, 0.1]},
         "key 'aerodynamics.parasitic_drag_ns2pm2': must have 3 elements"),
        ({"rotor_speed_max_radps": 3000.0, "parasitic_drag_ns2pm2": [0.1, 0.1, -0.1]},
         r"key 'aerodynamics.parasitic_drag_ns2pm2[2]': must be >= 0"),
        ({"rotor_speed_max_radps": 3000.0, "drag": 0.1}, "key 'aerodynamics.drag': unknown key"),
        ({"rotor_speed_max_radps": "fast"}, "key 'aerodynamics.rotor_speed_max_radps': must be a number"),
        ("on", "key 'aerodynamics': must be a mapping"),
    ],
)
def test_the_section_is_validated_naming_the_key(tmp_path, section, error):
    with pytest.raises(ConfigError, match=re.escape("quad.yaml: " + error)):
        load_vehicle(written(tmp_path, section))
