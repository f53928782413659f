"""YAML validation: every error names the file and the key."""

import dataclasses
import re

import pytest
import yaml

from companion.config import Aerodynamics, ConfigError, config_hash, default_path, load_controller, load_solver, load_vehicle
from sim.scenario import load_scenario, packaged_scenarios


def vehicle_data():
    return yaml.safe_load(default_path("vehicle").read_text())


def write(tmp_path, data, name="my_quad.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_packaged_configs_load_with_paper_values():
    v = load_vehicle()
    assert (v.mass_kg, v.thrust_max_n, v.thrust_min_n, v.gyro_limit_radps) == (0.817, 10.1, 0.141, 4.36)
    assert v.inertia_diag == (0.0043, 0.0045, 0.0069)
    assert v.torque_map()[2] == (-0.0088, -0.0088, 0.0088, 0.0088)
    c = load_controller()
    assert c.weights.position == (8.35e4, 8.35e4, 7.51e4) and c.weights.tilt == 1.93
    assert (c.rate_penalty.gain, c.rate_penalty.slope_s_per_rad, c.sampling_period_s) == (1000.0, 50.0, 0.005)
    s = load_solver()
    assert (s.horizon_final_s, s.horizon_growth_per_s, s.gmres_max_iterations, s.grid_points, s.stabilization_per_s) == (
        0.167, 2.0, 20, 50, 200.0)


def test_config_objects_are_immutable():
    v = load_vehicle()
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.mass_kg = 1.0


def mutate(data, dotted, value):
    *parents, last = dotted.split(".")
    node = data
    for p in parents:
        node = node[int(p)] if isinstance(node, list) else node[p]
    if value is DELETE:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value


DELETE = object()


@pytest.mark.parametrize(
    "dotted, value, key, message",
    [
        ("mass_kg", DELETE, "mass_kg", "missing"),
        ("mass_kgs", 1.0, "mass_kgs", "unknown key"),
        ("mass_kg", "heavy", "mass_kg", "must be a number"),
        ("mass_kg", True, "mass_kg", "must be a number"),
        ("mass_kg", -0.8, "mass_kg", "must be > 0"),
        ("inertia_kgm2.zz", 0.0, "inertia_kgm2.zz", "must be > 0"),
        ("inertia_kgm2.xx", -0.0043, "inertia_kgm2.xx", "must be > 0"),
        ("inertia_kgm2.ixy", 0.0, "inertia_kgm2.ixy", "unknown key"),
        ("thrust_min_n", 10.1, "thrust_max_n", "must exceed thrust_min_n"),
        ("thrust_min_n", 11.0, "thrust_max_n", "must exceed thrust_min_n"),
        ("thrust_model_factor", 1.5, "thrust_model_factor", "must be in [0, 1]"),
        ("rotors.0.spin", "sideways", "rotors[0].spin", "must be 'ccw' or 'cw'"),
        ("rotors.0.position_m", [0.1], "rotors[0].position_m", "must have 2 elements"),
        ("rotational_drag_nms.z", -1.0, "rotational_drag_nms.z", "must be >= 0"),
        ("gyro_limit_radps", ".nan", "gyro_limit_radps", "must be a number"),
    ],
)
def test_vehicle_validation_names_file_and_key(tmp_path, dotted, value, key, message):
    data = vehicle_data()
    mutate(data, dotted, value)
    with pytest.raises(ConfigError) as exc:
        load_vehicle(write(tmp_path, data))
    text = str(exc.value)
    assert text.startswith("my_quad.yaml: key '" + key + "'"), text
    assert message in text


def test_rotor_list_must_have_four_rotors(tmp_path):
    data = vehicle_data()
    data["rotors"] = data["rotors"][:3]
    with pytest.raises(ConfigError, match=re.escape("my_quad.yaml: key 'rotors': must list exactly 4 rotors")):
        load_vehicle(write(tmp_path, data))
    data["rotors"] = "four"
    with pytest.raises(ConfigError, match="key 'rotors': must be a list"):
        load_vehicle(write(tmp_path, data))


def test_non_finite_yaml_number_rejected(tmp_path):
    path = tmp_path / "nan.yaml"
    path.write_text(default_path("vehicle").read_text().replace("mass_kg: 0.817", "mass_kg: .nan"))
    with pytest.raises(ConfigError, match="nan.yaml: key 'mass_kg': must be finite"):
        load_vehicle(path)


def test_schema_version_and_syntax_errors(tmp_path):
    data = vehicle_data()
    data["version"] = 2
    with pytest.raises(ConfigError, match="key 'version': expected 1"):
        load_vehicle(write(tmp_path, data))
    data["version"], data["schema"] = 1, "controller"
    with pytest.raises(ConfigError, match="key 'schema': expected 'vehicle'"):
        load_vehicle(write(tmp_path, data))
    bad = tmp_path / "broken.yaml"
    bad.write_text("mass_kg: [1, 2\n")
    with pytest.raises(ConfigError, match="broken.yaml: not valid YAML"):
        load_vehicle(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_vehicle(tmp_path / "absent.yaml")


def test_controller_and_solver_validation(tmp_path):
    data = yaml.safe_load(default_path("controller").read_text())
    data["weights"]["dummy"][2] = 0.0
    with pytest.raises(ConfigError, match=re.escape("ctl.yaml: key 'weights.dummy[2]': must be > 0")):
        load_controller(write(tmp_path, data, "ctl.yaml"))
    data["weights"]["dummy"][2] = 0.1
    data["diagnosis"]["informative_thrust_fraction"] = -0.5
    with pytest.raises(ConfigError, match=re.escape("ctl.yaml: key 'diagnosis.informative_thrust_fraction': must be > 0")):
        load_controller(write(tmp_path, data, "ctl.yaml"))
    data = yaml.safe_load(default_path("nmpc_solver").read_text())
    data["grid_points"] = 50.5
    with pytest.raises(ConfigError, match="sol.yaml: key 'grid_points': must be an integer"):
        load_solver(write(tmp_path, data, "sol.yaml"))
    data["grid_points"] = 50
    data["cycle_budget_fraction"] = 1.2
    with pytest.raises(ConfigError, match=re.escape("sol.yaml: key 'cycle_budget_fraction': must be in [0, 1]")):
        load_solver(write(tmp_path, data, "sol.yaml"))
    data["cycle_budget_fraction"] = 0.6
    for factor in (0.5, 6.0):  # below 1, and a second horizon of 0.18 s past T_f = 0.167 s
        data["horizon_restart_factor"] = factor
        with pytest.raises(ConfigError, match=re.escape("sol.yaml: key 'horizon_restart_factor': must be >= 1")):
            load_solver(write(tmp_path, data, "sol.yaml"))


def test_another_vehicle_from_user_yaml_changes_the_hash(tmp_path):
    data = vehicle_data()
    data["mass_kg"] = 1.2
    other = load_vehicle(write(tmp_path, data))
    assert other.mass_kg == 1.2 and other.hover_thrust_n == pytest.approx(1.2 * 9.81 / 4)
    assert config_hash(other) != config_hash(load_vehicle())
    assert config_hash(load_vehicle()) == config_hash(load_vehicle())


def test_every_packaged_scenario_loads():
    names = set(packaged_scenarios())
    assert {"fig4", "fig4_noisy", "hover_healthy_noisy", "single_fault"} <= names
    fig4 = load_scenario("fig4")
    assert [(f.time_s, f.rotor, f.effectiveness) for f in fig4.faults] == [(3.0, 1, 0.6), (10.0, 3, 0.1)]
    assert fig4.duration_s == 20.0 and not fig4.sensors.enabled


@pytest.mark.parametrize(
    "patch, message",
    [
        ({"faults": [{"time_s": 3.0, "rotor": 5, "effectiveness": 0.5}]}, "key 'faults[0].rotor': must be 1, 2, 3 or 4"),
        ({"faults": [{"time_s": 3.0, "rotor": 1, "effectiveness": -0.5}]}, "key 'faults[0].effectiveness': must be >= 0"),
        ({"faults": [{"time_s": 30.0, "rotor": 1, "effectiveness": 0.5}]}, "key 'faults[0].time_s': is after the end"),
        ({"plant": {"rate_hz": 100.0}}, "key 'plant.rate_hz': must be >= 200 Hz"),
        ({"sensors": {"gyro_noise": 1.0}}, "key 'sensors.gyro_noise': unknown key"),
        ({"duration_s": -1.0}, "key 'duration_s': must be > 0"),
    ],
)
def test_scenario_validation(tmp_path, patch, message):
    data = yaml.safe_load(packaged_scenarios()["fig4"].read_text())
    data.update(patch)
    with pytest.raises(ConfigError, match=re.escape("scn.yaml: " + message)):
        load_scenario(write(tmp_path, data, "scn.yaml"))


def test_the_2000dps_clover_differs_from_the_paper_s_only_in_its_gyro_range():
    import dataclasses

    paper = load_vehicle()
    wide = load_vehicle(default_path("vehicle").parent / "clover42_2000dps.yaml")
    assert wide.gyro_limit_radps == pytest.approx(34.9)
    assert dataclasses.replace(wide, name=paper.name, gyro_limit_radps=paper.gyro_limit_radps) == paper


def test_a_ground_must_be_below_the_start(tmp_path):
    text = (packaged_scenarios()["fig4"]).read_text()
    path = tmp_path / "ground.yaml"
    path.write_text(text + "ground_z_m: 2.0\n")
    with pytest.raises(ConfigError, match="ground.yaml: key 'ground_z_m': must be below the initial position"):
        load_scenario(path)
    path.write_text(text + "ground_z_m: 0.0\n")
    assert load_scenario(path).ground_z_m == 0.0


def test_scaled_air_multiplies_every_coefficient_and_keeps_the_rotor_speed():
    air = Aerodynamics(3000.0, (1e-3, 2e-3, 3e-3), 4e-5, 5e-5, 6e-5, 7e-5)
    thick = air.scaled(2.0)
    assert thick == Aerodynamics(3000.0, (2e-3, 4e-3, 6e-3), 8e-5, 1e-4, 1.2e-4, 1.4e-4)
    assert air.scaled(0.0) == Aerodynamics(3000.0)  # every term off
