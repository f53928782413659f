"""The rotorpy plant backend (sim/rotorpy_plant.py): RotorPy's Multirotor behind the plant interface.

With RotorPy's aerodynamics off the two backends model the same physics, so the mapping of the vehicle
(frames, rotor numbering and spin, thrust and torque coefficients, rotational drag, faults) is checked
against the paper backend flight by flight. Tolerance of those comparisons: 1e-9 in SI units of each
state element (m, m/s, rad/s, quaternion), three orders above what the two integrators differ by and
many below what a mapping error does. Both integrate the same ODE at the same 1 ms sub-steps, the
paper's compiled RK4 and RotorPy's RK45 (one step per sub-step), with local errors of order
(|omega| dt)^5 ~ 1e-13 at the few rad/s flown here: measured differences are 6e-12 (rotor steps) to
1.3e-11 (a lost rotor). A wrong sign gives O(1) differences, a coefficient off by 1e-6 relative ~1e-7.

Then RotorPy's aerodynamics (on, coefficients given) against their closed forms, and the closed-loop
flights of the paper's scenarios on the independent plant.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion import model
from companion.config import Aerodynamics, ConfigError, load_vehicle, override_vehicle
from companion.equilibrium import solve_descent
from companion.ftc import FaultTolerantController
from firmware_bridge.rotations import quaternion_from_euler, rotation_matrix
from sim.metrics import hold_figures, run_metrics
from sim.plant import Fault, Plant, PlantBackend
from sim.plants import make_plant, with_backend
from sim.rotorpy_plant import INSTALL_HINT, RotorpyPlant, from_rotorpy_quaternion, rotorpy_params, to_rotorpy_quaternion
from sim.runner import run_scenario
from sim.scenario import PlantAerodynamics, load_scenario

VEHICLE = load_vehicle()  # the paper's Clover 4.2
HOVER_N = VEHICLE.hover_thrust_n
PERIOD_S = 0.005
SAME = 1e-9  # two integrations of the same physics (module docstring)
MM = 1e-3


def fly(plant_class, thrust_n, duration_s, x0=None, **kwargs):
    """States (n, 13) after each 5 ms period holding ``thrust_n`` (4, N) on a fresh plant, and the plant."""
    plant = plant_class(VEHICLE, **kwargs)
    plant.reset(0.0, model.hover_state((0.0, 0.0, 1.0)) if x0 is None else x0)
    states = [plant.step(thrust_n, PERIOD_S) for _ in range(round(duration_s / PERIOD_S))]
    return np.array(states), plant


def both(thrust_n, duration_s, x0=None, **kwargs):
    paper, p = fly(Plant, thrust_n, duration_s, x0, **kwargs)
    rotorpy, r = fly(RotorpyPlant, thrust_n, duration_s, x0, **kwargs)
    return paper, rotorpy, p, r


# ------------------------------------------------------------------ the mapping


def test_quaternion_convention_round_trips_and_rotates_as_the_papers():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        r = to_rotorpy_quaternion(q)
        assert r[3] == q[0] and tuple(r[:3]) == tuple(q[1:])  # scalar last
        np.testing.assert_array_equal(from_rotorpy_quaternion(r), q)
        # RotorPy reads its quaternion with scipy (scalar last), body -> inertial as the paper's Q(q)
        np.testing.assert_allclose(Rotation.from_quat(r).as_matrix(), rotation_matrix(q), atol=1e-14)
    x = model.hover_state((1.0, -2.0, 3.0))
    x[model.VELOCITY] = (0.1, 0.2, -0.3)
    x[model.RATE] = (0.4, -0.5, 0.6)
    x[model.QUATERNION] = quaternion_from_euler(0.1, -0.2, 0.3)
    plant = RotorpyPlant(VEHICLE)
    plant.reset(0.0, x)
    np.testing.assert_allclose(plant.state, x, atol=1e-15)
    np.testing.assert_allclose(plant._rp["q"], to_rotorpy_quaternion(x[model.QUATERNION]), atol=1e-15)


def test_quad_params_map_the_vehicle():
    p = rotorpy_params(VEHICLE)
    assert p["k_eta"] * p["rotor_speed_max"] ** 2 == pytest.approx(VEHICLE.thrust_max_n, rel=1e-12)
    assert p["k_eta"] * p["rotor_speed_min"] ** 2 == pytest.approx(VEHICLE.thrust_min_n, rel=1e-12)
    assert p["k_m"] / p["k_eta"] == pytest.approx(VEHICLE.torque_coefficient_m, rel=1e-12)
    # PX4 motors 1 FR, 2 RL (ccw: yaw -k per newton), 3 FL, 4 RR (cw: +k); RotorPy's yaw moment is +dir k_m Omega^2
    assert p["rotor_directions"].tolist() == [-1, -1, 1, 1]
    signs = [tuple(np.sign(p["rotor_pos"][f"r{i}"][:2])) for i in (1, 2, 3, 4)]
    assert signs == [(1, -1), (-1, 1), (1, 1), (-1, -1)]
    assert (p["mass"], p["Ixx"], p["Iyy"], p["Izz"]) == (VEHICLE.mass_kg, *VEHICLE.inertia_diag)
    assert p["Ixy"] == p["Ixz"] == p["Iyz"] == 0.0
    assert p["tau_m"] > 0 and p["motor_noise_std"] == 0.0
    assert rotorpy_params(VEHICLE, motor_time_constant_s=0.03)["tau_m"] == 0.03


def test_both_backends_satisfy_the_plant_interface_and_the_scenario_picks_one():
    scenario = load_scenario("fig4")
    assert scenario.plant.backend == "paper" and scenario.plant.aerodynamics is None
    assert scenario.plant_aerodynamics is None
    paper = make_plant(scenario)
    rotorpy = make_plant(with_backend(scenario, "rotorpy"))
    assert type(paper) is Plant and type(rotorpy) is RotorpyPlant
    assert isinstance(paper, PlantBackend) and isinstance(rotorpy, PlantBackend)
    assert rotorpy.faults == paper.faults and rotorpy.rate_hz == paper.rate_hz
    with pytest.raises(ValueError, match="plant.backend"):
        with_backend(scenario, "gazebo")
    with pytest.raises(ValueError, match="plant.aerodynamics"):
        with_backend(scenario, "paper", "vehicle")
    assert with_backend(scenario, "rotorpy", "vehicle").plant.aerodynamics == PlantAerodynamics("vehicle")
    assert with_backend(scenario, "rotorpy", "vehicle").plant_aerodynamics == scenario.plant_vehicle.aerodynamics


def test_the_mock_autopilot_flies_the_scenarios_backend():
    from sim.autopilot import AutopilotCore, AutopilotSettings

    core = AutopilotCore(with_backend(load_scenario("fig4"), "rotorpy"), AutopilotSettings())
    assert isinstance(core.plant, RotorpyPlant)
    core.warm_up()
    np.testing.assert_array_equal(core.plant.state, core.scenario.initial_state)


def test_a_missing_rotorpy_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "rotorpy.vehicles.multirotor", None)
    with pytest.raises(ImportError, match=r"pip install 'ftc-companion\[rotorpy\]'"):
        RotorpyPlant(VEHICLE)
    assert INSTALL_HINT == "pip install 'ftc-companion[rotorpy]'"


@pytest.mark.parametrize(
    "plant, error",
    [
        ({"backend": "gazebo"}, "key 'plant.backend': must be one of paper, rotorpy"),
        ({"aerodynamics": {}}, "key 'plant.aerodynamics': only the rotorpy backend"),
        ({"aerodynamics": "vehicle"}, "key 'plant.aerodynamics': only the rotorpy backend"),
        ({"backend": "rotorpy", "aerodynamics": "on"}, "key 'plant.aerodynamics': must be off, vehicle or a mapping"),
        ({"backend": "rotorpy", "aerodynamics": True}, "key 'plant.aerodynamics': must be off, .* write vehicle"),
        ({"backend": "rotorpy", "aerodynamics": {"rotor_drag_ns2pm": -1.0}}, "key 'plant.aerodynamics.rotor_drag_ns2pm': must be >= 0"),
        ({"backend": "rotorpy", "aerodynamics": {"parasitic_drag_ns2pm2": [0.1, 0.1]}}, "key 'plant.aerodynamics.parasitic_drag_ns2pm2'"),
        ({"backend": "rotorpy", "aerodynamics": {"parasitic_drag_ns2pm2": [0.1, -0.1, 0.1]}},
         r"key 'plant.aerodynamics.parasitic_drag_ns2pm2\[1\]'"),
        ({"backend": "rotorpy", "aerodynamics": {"rotor_speed_max_radps": 0.0}}, "key 'plant.aerodynamics.rotor_speed_max_radps'"),
        ({"backend": "rotorpy", "aerodynamics": {"drag": 0.1}}, "key 'plant.aerodynamics.drag': unknown key"),
        ({"centre_of_mass_offset_m": [0.01, 0.0]}, "key 'plant.centre_of_mass_offset_m': must have 3 elements"),
        ({"centre_of_mass_offset_m": [0.5, 0.0, 0.0]}, "key 'plant.centre_of_mass_offset_m': .* each within 0.1 m"),
    ],
)
def test_scenario_plant_settings_are_validated_naming_the_key(tmp_path, plant, error):
    path = tmp_path / "bad.yaml"
    path.write_text(f"schema: scenario\nversion: 1\nname: bad\nduration_s: 1.0\nplant: {json.dumps(plant)}\n")
    with pytest.raises(ConfigError, match=error):
        load_scenario(path)


def test_a_scenario_file_selects_rotorpy_and_its_aerodynamics(tmp_path):
    """``vehicle``: the vehicle's coefficients; a mapping: the vehicle's with those replaced; ``off`` (YAML false): none."""
    path = tmp_path / "aero.yaml"
    head = "schema: scenario\nversion: 1\nname: aero\nduration_s: 1.0\n"
    path.write_text(head + "plant: {backend: rotorpy, aerodynamics: {parasitic_drag_ns2pm2: [0.01, 0.01, 0.02], rotor_drag_ns2pm: 1.0e-4}}\n")
    scenario = load_scenario(path)
    plant = make_plant(scenario)
    assert isinstance(plant, RotorpyPlant) and plant.multirotor.aero
    assert plant.multirotor.c_Dz == 0.02 and plant.multirotor.k_d == 1.0e-4
    assert plant.multirotor.k_h == VEHICLE.aerodynamics.translational_lift_ns2pm2  # the Clover's, not overridden
    path.write_text(head + "plant: {backend: rotorpy, aerodynamics: vehicle}\n")
    plant = make_plant(load_scenario(path))
    assert plant.aerodynamics == VEHICLE.aerodynamics and plant.multirotor.k_d == VEHICLE.aerodynamics.rotor_drag_ns2pm
    for off in ("off", "'off'"):
        path.write_text(head + f"plant: {{backend: rotorpy, aerodynamics: {off}}}\n")
        assert not make_plant(load_scenario(path)).multirotor.aero


def test_a_vehicle_without_aerodynamics_needs_them_given(tmp_path):
    import yaml

    from companion.config import default_path

    data = yaml.safe_load(default_path("vehicle").read_text())
    del data["aerodynamics"]
    (tmp_path / "bare.yaml").write_text(yaml.safe_dump(data))
    path = tmp_path / "aero.yaml"
    head = "schema: scenario\nversion: 1\nname: aero\nduration_s: 1.0\nvehicle: bare.yaml\n"
    path.write_text(head + "plant: {backend: rotorpy, aerodynamics: vehicle}\n")
    with pytest.raises(ConfigError, match="aero.yaml: key 'plant.aerodynamics': the vehicle has no aerodynamics section"):
        load_scenario(path)
    path.write_text(head + "plant: {backend: rotorpy, aerodynamics: {rotor_drag_ns2pm: 1.0e-4}}\n")
    with pytest.raises(ConfigError, match="aero.yaml: key 'plant.aerodynamics.rotor_speed_max_radps': missing"):
        load_scenario(path)
    path.write_text(head + "plant: {backend: rotorpy, aerodynamics: {rotor_drag_ns2pm: 1.0e-4, rotor_speed_max_radps: 2500}}\n")
    plant = make_plant(load_scenario(path))
    assert plant.multirotor.k_d == 1.0e-4 and plant.multirotor.k_h == 0.0 and plant.params["rotor_speed_max"] == 2500.0
    assert rotorpy_params(load_scenario(path).plant_vehicle)["rotor_speed_max"] == 3000.0  # off: a scale only


def test_hover_at_mg_over_4_stays_put():
    states, plant = fly(RotorpyPlant, np.full(4, HOVER_N), 1.0)
    np.testing.assert_allclose(states[:, model.POSITION], [[0.0, 0.0, 1.0]] * len(states), atol=1e-12)
    np.testing.assert_allclose(states[:, model.RATE], 0.0, atol=1e-12)
    np.testing.assert_allclose(plant.specific_force_mps2, [0.0, 0.0, VEHICLE.gravity_mps2], atol=1e-12)
    np.testing.assert_allclose(plant.thrust_n, HOVER_N, rtol=1e-12)


def test_a_centre_of_mass_off_the_rotors_centre_pitches_both_backends_by_its_thrust_moment():
    """Analytic: at hover thrust, a centre of mass r = (1, 0.5, 0) cm (body frame) from the rotors' centre
    feels the moment (-r) x (m g e_z) = m g (-r_y, r_x, 0); both backends integrate the same."""
    r = (0.01, 0.005, 0.0)
    paper, rotorpy, p, rp = both(np.full(4, HOVER_N), 0.1, centre_of_mass_offset_m=r)
    mg = VEHICLE.mass_kg * VEHICLE.gravity_mps2
    expected = np.array([-r[1] * mg, r[0] * mg, 0.0]) / np.array(VEHICLE.inertia_diag)
    # at the start (the moment at rest; the rates built since add drag and gyroscopic terms)
    for plant_class in (Plant, RotorpyPlant):
        plant = plant_class(VEHICLE, centre_of_mass_offset_m=r)
        plant.reset(0.0, model.hover_state((0.0, 0.0, 1.0)))
        np.testing.assert_allclose(plant.angular_acceleration_radps2, expected, rtol=1e-12, atol=1e-12)
    assert rotorpy[-1, 7] > 0.1 and paper[-1, 6] < -0.01  # nose down (about +y), right side down (about -x)
    np.testing.assert_allclose(rotorpy, paper, rtol=0, atol=SAME)


@pytest.mark.parametrize("rotor", [1, 2, 3, 4])
def test_each_rotors_step_turns_the_vehicle_as_the_paper_backend(rotor):
    u = np.full(4, HOVER_N)
    u[rotor - 1] += 1.0
    paper, rotorpy, p, r = both(u, 0.2)
    # front-right 1: roll -, pitch -, yaw - (ccw); rear-left 2: +, +, -; front-left 3: +, -, +; rear-right 4: -, +, +
    expected = {1: (-1, -1, -1), 2: (1, 1, -1), 3: (1, -1, 1), 4: (-1, 1, 1)}[rotor]
    assert tuple(np.sign(r.angular_acceleration_radps2)) == expected
    assert tuple(np.sign(p.angular_acceleration_radps2)) == expected
    assert np.max(np.abs(paper[:, model.RATE])) > 3.0  # a real manoeuvre: 3.5 rad/s, 1.3 cm
    np.testing.assert_allclose(rotorpy, paper, rtol=0, atol=SAME)
    np.testing.assert_allclose(r.angular_acceleration_radps2, p.angular_acceleration_radps2, rtol=0, atol=SAME)
    np.testing.assert_allclose(r.specific_force_mps2, p.specific_force_mps2, rtol=0, atol=SAME)


def test_a_tumble_follows_the_paper_backend():
    """Rigid body and quaternion kinematics: an attitude and body rates on all axes, unequal thrusts."""
    x0 = model.hover_state((0.0, 0.0, 1.0))
    x0[model.VELOCITY] = (0.5, -0.3, 0.2)
    x0[model.RATE] = (1.0, -2.0, 3.0)
    x0[model.QUATERNION] = quaternion_from_euler(0.3, -0.2, 1.0)
    paper, rotorpy, _, _ = both([2.5, 1.5, 2.2, 1.8], 0.5, x0)
    np.testing.assert_allclose(rotorpy, paper, rtol=0, atol=SAME)


@pytest.mark.parametrize("tau_s", [0.0, 0.02])
@pytest.mark.parametrize("effectiveness", [0.5, 0.0])
def test_a_fault_gives_the_paper_backends_trajectory(effectiveness, tau_s):
    """The fault at 52.5 ms, inside a 5 ms period, at hover thrust: it acts at once in both (under motor lag too)."""
    faults = (Fault(0.0525, 1, effectiveness),)
    paper, rotorpy, p, r = both(np.full(4, HOVER_N), 0.3, faults=faults, motor_time_constant_s=tau_s)
    assert np.max(np.abs(paper[:, model.RATE])) > 2.0
    np.testing.assert_allclose(rotorpy, paper, rtol=0, atol=SAME)
    np.testing.assert_allclose(r.specific_force_mps2, p.specific_force_mps2, rtol=0, atol=SAME)
    np.testing.assert_allclose(r.angular_acceleration_radps2, p.angular_acceleration_radps2, rtol=0, atol=SAME)
    healthy_speed = r.params["rotor_speed_max"] * math.sqrt(HOVER_N / VEHICLE.thrust_max_n)
    np.testing.assert_allclose(r.rotor_speeds_radps, [math.sqrt(effectiveness) * healthy_speed] + [healthy_speed] * 3, rtol=1e-12)
    np.testing.assert_array_equal(r.effectiveness, p.effectiveness)


def test_commands_are_limited_as_the_paper_backend_limits_them():
    plant = RotorpyPlant(VEHICLE)
    plant.step([100.0, -5.0, 0.0, 5.0], PERIOD_S)
    np.testing.assert_allclose(plant.thrust_n, [10.1, 0.141, 0.141, 5.0], rtol=1e-12)
    with pytest.raises(ValueError, match="4 finite numbers"):
        plant.step([np.nan, 1, 1, 1], PERIOD_S)


def test_motor_lag_lags_the_rotor_speed_as_the_papers_backend_does():
    tau = 0.02
    u = np.full(4, HOVER_N + 1.0)
    _, rotorpy = fly(RotorpyPlant, u, tau, motor_time_constant_s=tau)
    _, paper = fly(Plant, u, tau, motor_time_constant_s=tau)
    # both: dOmega/dt = (Omega_cmd - Omega) / tau, thrust k_eta Omega^2 (RotorPy's own, companion.model's lag)
    k_eta = rotorpy.params["k_eta"]
    w0, w1 = math.sqrt(HOVER_N / k_eta), math.sqrt((HOVER_N + 1.0) / k_eta)
    w = w1 + (w0 - w1) * math.exp(-1.0)
    np.testing.assert_allclose(rotorpy.rotor_speeds_radps, w, rtol=1e-8)
    assert rotorpy.thrust_n[0] - HOVER_N == pytest.approx(k_eta * w**2 - HOVER_N, rel=1e-7)  # 60.9 % of the step
    assert paper.thrust_n[0] == pytest.approx(rotorpy.thrust_n[0], rel=1e-9)


def test_the_backends_fly_a_rotor_loss_manoeuvres_large_thrust_steps_alike_through_the_lag():
    """Rotor 1 lost and the commands of a planned rotor-loss manoeuvre (thrusts from u_min to u_max and back
    within 50 ms) held open loop for 0.4 s, 30 ms of lag: with a thrust lag (u - f) / tau on the paper backend
    they ended 101 mm and 1.1 rad/s apart (RotorPy's rotors lag in speed); with the rotor-speed lag, 2.7 mm
    and 0.03 rad/s."""
    tau, lost = 0.03, (Fault(0.0, 1, 0.0),)
    x0 = model.hover_state((0.0, 0.0, 1.0))
    steps = ([0.141, 0.141, 8.38, 0.70], [0.141, 0.141, 1.93, 7.08], [0.141, 0.141, 0.33, 9.49], [0.141, 0.141, 3.87, 9.98],
             [0.141, 0.141, 8.67, 5.58], [0.141, 0.141, 9.82, 5.14], [0.141, 0.141, 10.05, 5.68], [0.141, 0.141, 2.43, 1.01])
    ends = []
    for plant_class in (Plant, RotorpyPlant):
        plant = plant_class(VEHICLE, motor_time_constant_s=tau, faults=lost)
        plant.reset(0.0, x0)
        for u in steps:
            for _ in range(10):
                plant.step(u, PERIOD_S)
        ends.append(plant.state)
    paper, rotorpy = ends
    assert np.linalg.norm(paper[model.POSITION] - rotorpy[model.POSITION]) < 5 * MM
    assert np.abs(paper[model.RATE] - rotorpy[model.RATE]).max() < 0.1


def test_a_ground_records_the_same_touchdown_on_both_backends():
    faults = tuple(Fault(0.0, i, 0.0) for i in (1, 2, 3, 4))  # no thrust at all: a free fall from 2 m
    records = []
    for cls in (Plant, RotorpyPlant):
        plant = cls(VEHICLE, faults=faults, ground_z_m=0.0)
        plant.reset(0.0, model.hover_state((0.0, 0.0, 2.0)))
        while plant.touchdown is None and plant.time_s < 2.0:
            plant.step(np.full(4, VEHICLE.thrust_min_n), PERIOD_S)
        records.append(plant.touchdown)
        x = plant.step(np.full(4, VEHICLE.thrust_max_n), 0.5)
        assert x[2] == 0.0 and np.all(x[model.VELOCITY] == 0.0)
    paper, rotorpy = records
    assert rotorpy["vertical_speed_mps"] == pytest.approx(math.sqrt(2 * VEHICLE.gravity_mps2 * 2.0), rel=1e-3)
    for key, value in paper.items():
        assert rotorpy[key] == pytest.approx(value, abs=SAME), key


# ------------------------------------------------------------------ RotorPy's aerodynamics


def test_parasitic_drag_decelerates_a_moving_vehicle_and_the_accelerometer_feels_it():
    c = 0.05  # N s^2/m^2 along body x
    x0 = model.hover_state((0.0, 0.0, 1.0))
    x0[model.VELOCITY] = (3.0, 0.0, 0.0)
    aero = Aerodynamics(3000.0, parasitic_drag_ns2pm2=(c, c, 2 * c))
    paper, _ = fly(Plant, np.full(4, HOVER_N), 0.5, x0)
    rotorpy, plant = fly(RotorpyPlant, np.full(4, HOVER_N), 0.5, x0, aerodynamics=aero)
    assert paper[-1, 3] == pytest.approx(3.0, abs=1e-12)  # the paper's model has no drag
    # level flight, drag -c |v| v at the centre of mass: dv/dt = -c v^2 / m, v = v0 / (1 + c v0 t / m)
    v = 3.0 / (1.0 + c * 3.0 * 0.5 / VEHICLE.mass_kg)
    assert rotorpy[-1, 3] == pytest.approx(v, rel=1e-9)  # 2.54 m/s
    np.testing.assert_allclose(rotorpy[:, model.RATE], 0.0, atol=1e-12)
    # what the IMU model reads: thrust and drag over the mass, body frame
    np.testing.assert_allclose(plant.specific_force_mps2, [-c * v * v / VEHICLE.mass_kg, 0.0, VEHICLE.gravity_mps2], rtol=1e-9)


def test_rotor_drag_damps_the_yaw_rate_more_than_the_papers_rotational_drag_alone():
    k_d = 1.0e-4  # N s^2/m, the order of RotorPy's Hummingbird (1.19e-4)
    x0 = model.hover_state((0.0, 0.0, 1.0))
    x0[model.RATE] = (0.0, 0.0, 3.0)
    u = np.full(4, HOVER_N)
    paper, rotorpy_off, _, _ = both(u, 0.5, x0)
    rotorpy, plant = fly(RotorpyPlant, u, 0.5, x0, aerodynamics=Aerodynamics(3000.0, rotor_drag_ns2pm=k_d))
    np.testing.assert_allclose(rotorpy_off, paper, rtol=0, atol=SAME)
    jzz, d3 = VEHICLE.inertia_kgm2.zz, VEHICLE.rotational_drag_nms.z
    assert paper[-1, 8] == pytest.approx(3.0 * math.exp(-d3 * 0.5 / jzz), rel=1e-9)  # -D omega alone
    # each hub moves at omega_z l; its H force -Omega k_d omega_z l adds 4 Omega k_d l^2 to d3
    l2 = sum(r.position_m[0] ** 2 + r.position_m[1] ** 2 for r in VEHICLE.rotors) / 4
    omega = plant.rotor_speeds_radps[0]
    damping = d3 + 4 * omega * k_d * l2
    assert rotorpy[-1, 8] == pytest.approx(3.0 * math.exp(-damping * 0.5 / jzz), rel=1e-6)
    assert rotorpy[-1, 8] < 0.9 * paper[-1, 8]  # 1.36 against 1.45 rad/s
    assert np.max(np.abs(rotorpy[:, :3] - paper[:, :3])) < 1e-9  # the H forces cancel: it stays where it is


def test_a_lost_rotor_does_not_spin_so_it_has_no_rotor_drag():
    aero = Aerodynamics(3000.0, rotor_drag_ns2pm=1.0e-4, induced_inflow_ns2pm=2.0e-4, translational_lift_ns2pm2=3e-3)
    _, plant = fly(RotorpyPlant, np.full(4, HOVER_N), 0.05, faults=(Fault(0.0, 1, 0.0),), aerodynamics=aero)
    assert plant.rotor_speeds_radps[0] == 0.0 and np.all(plant.rotor_speeds_radps[1:] > 1000.0)


# ------------------------------------------------------------------ closed loop on the independent plant


def fly_scenario(name, backend="rotorpy"):
    """``name`` flown in process by the proposed controller on ``backend`` (RotorPy's aerodynamics off)."""
    scenario = with_backend(load_scenario(name), backend)
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    return scenario, run_scenario(scenario, controller), controller


@pytest.mark.slow
@pytest.mark.truth("independent_plant", "the paper's Fig. 4 bound (< 1 cm after each fault) on RotorPy")
def test_fig4_on_rotorpy_holds_position_within_a_centimetre_after_each_fault():
    """Truth: the independent plant, RotorPy's rigid-body dynamics and rotor model, not the controller's model.

    The paper's Fig. 4 (rotor 1 at 60 % from 3 s, rotor 3 at 10 % from 10 s): the max position error
    after each fault under 1 cm, as the paper reports. Measured 0.29 mm and 1.90 mm, as on the paper
    backend (0.29 / 1.88 mm, tests/test_acceptance.py); 24 s against 2 s there.
    """
    _, run, _ = fly_scenario("fig4")
    m = run_metrics(run)
    assert not m["diverged"] and m["duration_s"] == pytest.approx(20.0, abs=0.01)
    assert m["false_alarms"] == []
    first, second = m["faults"]
    assert first["max_position_error_m"] < 10 * MM and second["max_position_error_m"] < 10 * MM
    assert first["equilibrium_class"] == "a" and second["equilibrium_class"] == "b"
    assert m["time_above_rate_limit_s"] == 0.0


@pytest.mark.slow
@pytest.mark.truth("independent_plant", "a complete loss of rotor 1 flown on RotorPy's rigid body and rotor model")
def test_a_lost_rotor_1_on_rotorpy_is_flown_to_the_bar():
    """Truth: the independent plant, RotorPy's rigid-body dynamics and rotor model, not the controller's model.

    rotor_loss_1 (noisy hover, rotor 1 lost at 1 s, 2000 deg/s Clover), the bars of tests/test_rotor_loss.py:
    no divergence, max error after the fault <= 0.3 m, every body rate under half the gyro range, on the
    least circle of the relaxed hover. Measured 0.177 m, RMS 2.76 cm over the last 2 s, 14.0 rad/s, spin
    +6.88 rad/s, as on the paper backend; 10 s against 1 s there.
    """
    scenario, run, controller = fly_scenario("rotor_loss_1")
    f = hold_figures(run)
    assert f["flown"] and not run.diverged
    assert [e.rotor for e in run.fault_events][:1] == [1]
    assert controller.manoeuvres == 1
    assert f["max_error_m"] <= 0.3
    assert f["max_rate_radps"] < 0.5 * scenario.vehicle.gyro_limit_radps
    assert f["steady_yaw_rate_radps"] == pytest.approx(6.94, abs=0.1)  # ccw rotor 1 lost: spin +z
    least_circle = 0.0276  # m, the equilibrium solver's least radius (tests/test_rotor_loss_plan.py)
    assert least_circle - 0.002 <= f["rms_last_2s_m"] <= least_circle + 0.003


@pytest.mark.slow
@pytest.mark.truth("independent_plant", "the controlled descent's touchdown on RotorPy")
def test_the_descent_on_rotorpy_touches_down_at_the_equilibrium_speed():
    """Truth: the independent plant, RotorPy's rigid-body dynamics and rotor model, not the controller's model.

    descent_rotor1 (rotor 1 lost in a hover at 5 m over the ground), the bar of tests/test_descent.py: the
    touchdown vertical speed within 10 % of the true fault's descending equilibrium sqrt(2 a h), under
    0.75 x the free fall's, tilt <= 0.7 rad. Measured 6.47 m/s against 6.10 m/s (9.90 in free fall), tilt
    0.36 rad, as on the paper backend; 7 s against 4 s there.
    """
    scenario, run, controller = fly_scenario("descent_rotor1")
    m = run_metrics(run)
    td, d = m["touchdown"], m["descent"]
    assert td is not None and d is not None
    a = solve_descent((0, 1, 1, 1), scenario.vehicle).acceleration_mps2  # the controller's solver; the plant is RotorPy
    assert 1.0 < d["start_time_s"] < 1.2
    assert 4.9 < d["height_descended_m"] <= 5.0
    bar = math.sqrt(2 * a * d["height_descended_m"])
    assert td["vertical_speed_mps"] == pytest.approx(bar, rel=0.10), (td, d)
    assert td["vertical_speed_mps"] < 0.75 * d["free_fall_touchdown_speed_mps"]
    assert td["tilt_rad"] <= 0.7, td
    assert controller.status()["emergency_descent"] > 0.0


def test_the_command_line_flies_a_scenario_on_the_chosen_backend(tmp_path):
    from sim.__main__ import main

    path = tmp_path / "short.yaml"
    path.write_text("schema: scenario\nversion: 1\nname: short\nduration_s: 0.3\n"
                    "faults: [{time_s: 0.1, rotor: 1, effectiveness: 0.6}]\nsensors: {enabled: false}\n")
    assert main(["scenario", str(path), "--backend", "rotorpy", "--quiet", "--out", str(tmp_path / "out")]) == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["duration_s"] == pytest.approx(0.3, abs=0.01) and not metrics["diverged"]


@pytest.mark.slow
@pytest.mark.parametrize("aero_scale, max_error_m, rms_last_m, m_hat_off", [(1.0, 0.30, 0.1, 0.3), (2.0, 0.46, 0.22, 0.5)])
@pytest.mark.truth("independent_plant", "a complete loss of rotor 1 in RotorPy's air: rotor drag, inflow, frame drag")
def test_a_lost_rotor_1_in_rotorpys_air_is_flown_with_one_manoeuvre(aero_scale, max_error_m, rms_last_m, m_hat_off):
    """Truth: the independent plant with its aerodynamics on, which the controller's model lacks.

    rotorpy_rotor_loss_1 (rotor 1 lost at 3 s, the 2000 deg/s Clover, noise) with the plant's 30 ms lag
    told to the controller. Rotor drag damps the relaxed hover's spin beyond the model's d_3; read by a
    four-row fit as thrust, it ended and restarted the manoeuvre 12 times (0.84 m off, 0.36 m RMS over the
    last 2 s). Measured with the lost rotor held lost, the relaxed hover that spins as the vehicle does and
    the plan started at the plan time the vehicle is at: not diverged, one manoeuvre, m_hat of the other
    three within 0.3 of 1 (0.5 in twice the air: measured 0.44). In the vehicle's air 0.265 m max and 85 mm RMS
    over the last 2 s, on the 85 mm circle of the relaxed hover at the 5.3 rad/s the air's yaw drag leaves (the
    paper's 5 cm RMS bar is below that circle); 0.339 m while the plan and tracker knew neither the rotors'
    speed lag nor the vehicle's air. In twice that air (every aerodynamic coefficient doubled), where clipped
    commands lost the attitude at 4.0 s, desaturated ones fly it: 0.399 m max, 189 mm RMS over the last 2 s
    (0.521 m without the lag and the air in the plan).
    """
    scenario = load_scenario("rotorpy_rotor_loss_1")
    lag = {"motor_time_constant_s": scenario.plant_vehicle.motor_time_constant_s}
    scenario = dataclasses.replace(scenario, vehicle=override_vehicle(scenario.vehicle, lag, "test"))
    if aero_scale != 1.0:
        scaled = scenario.plant_vehicle.aerodynamics.scaled(aero_scale)
        scenario = dataclasses.replace(scenario, plant_vehicle=dataclasses.replace(scenario.plant_vehicle, aerodynamics=scaled))
        assert scenario.plant_aerodynamics == scaled
    controller = FaultTolerantController.build("proposed", vehicle=scenario.vehicle, progress=False)
    run = run_scenario(scenario, controller)
    assert not run.diverged and run.time_s[-1] == pytest.approx(10.0, abs=0.01)
    assert controller.manoeuvres == 1 and controller.diagnosis.lost == 0
    after = run.time_s >= 4.0
    m_hat = run.effectiveness_hat[after]
    assert np.all(m_hat[:, 0] == 0.0) and np.abs(m_hat[:, 1:] - 1.0).max() < m_hat_off
    error = np.linalg.norm(run.state[:, model.POSITION] - run.target_position_m, axis=1)
    assert error[run.time_s >= 3.0].max() < max_error_m  # regression bounds over the measured maxima
    assert math.sqrt(np.mean(error[run.time_s >= 8.0] ** 2)) < rms_last_m


def test_the_models_aerodynamic_wrench_is_rotorpys():
    """companion.model.aerodynamic_wrench (what the rotor-loss plan flies) against RotorPy's own compute_body_wrench
    with the vehicle's coefficients, its thrust and reaction torque taken out, at random states; a lost rotor
    stands still in both (RotorPy still gives it translational lift, which the model does not: left out here)."""
    from rotorpy.vehicles.multirotor import Multirotor

    air = dataclasses.replace(VEHICLE.aerodynamics, translational_lift_ns2pm2=0.0)
    on, off = (Multirotor(rotorpy_params(VEHICLE, air), aero=aero) for aero in (True, False))
    k_eta = on.k_eta
    rng = np.random.default_rng(5)
    for trial in range(8):
        x = model.hover_state()
        x[model.VELOCITY], x[model.RATE] = rng.normal(0.0, 1.5, 3), rng.normal(0.0, 8.0, 3)
        q = rng.normal(size=4)
        x[model.QUATERNION] = q / np.linalg.norm(q)
        u, m = rng.uniform(0.5, 8.0, 4), np.ones(4)
        if trial % 2:
            m[trial % 4] = 0.0  # a lost rotor
        airspeed = rotation_matrix(x[model.QUATERNION]).T @ x[model.VELOCITY]
        speeds = np.sqrt(m * u / k_eta)
        (f_on, t_on), (f_off, t_off) = (r.compute_body_wrench(x[model.RATE], speeds, airspeed) for r in (on, off))
        force, torque = model.aerodynamic_wrench(x, u, m, VEHICLE, air)
        np.testing.assert_allclose(force, f_on - f_off, atol=1e-8)  # the model rounds |v| below 1 mm/s
        np.testing.assert_allclose(torque, t_on - t_off, atol=1e-12)
        assert np.abs(f_on - f_off).max() > 0.05  # the air is there to compare
