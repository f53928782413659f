"""Plant limits, faults, motor lag and sensors."""

import numpy as np
import pytest

from companion import model
from companion.config import load_vehicle
from sim.plant import Fault, Plant, effectiveness_at
from sim.sensors import SensorModel, SensorNoise

VEHICLE = load_vehicle()


def test_fault_schedule_applies_at_its_time_and_allows_values_above_one():
    faults = (Fault(3.0, 1, 0.6), Fault(10.0, 3, 0.1), Fault(12.0, 2, 1.2))
    np.testing.assert_array_equal(effectiveness_at(faults, 2.999), [1, 1, 1, 1])
    np.testing.assert_array_equal(effectiveness_at(faults, 3.0), [0.6, 1, 1, 1])
    np.testing.assert_array_equal(effectiveness_at(faults, 11.0), [0.6, 1, 0.1, 1])
    np.testing.assert_array_equal(effectiveness_at(faults, 12.0), [0.6, 1.2, 0.1, 1])


def test_faulty_rotor_loses_thrust_in_the_plant_from_the_fault_time():
    plant = Plant(VEHICLE, faults=(Fault(0.5, 2, 0.0),))
    plant.reset(0.0, model.hover_state((0, 0, 1)))
    u = np.full(4, VEHICLE.hover_thrust_n)
    plant.step(u, 0.5)
    np.testing.assert_allclose(plant.specific_force_mps2, [0, 0, VEHICLE.gravity_mps2], rtol=1e-12)
    plant.step(u, 0.005)
    np.testing.assert_allclose(plant.specific_force_mps2, [0, 0, 0.75 * VEHICLE.gravity_mps2], rtol=1e-12)
    # rotor 2 (rear-left, CCW) lost: roll -, pitch -, yaw + relative to hover
    assert tuple(np.sign(plant.angular_acceleration_radps2)) == (-1, -1, 1)


def test_fault_in_the_middle_of_a_step_is_applied_at_its_sub_step():
    a = Plant(VEHICLE, faults=(Fault(0.0025, 1, 0.0),))
    b = Plant(VEHICLE, faults=(Fault(0.0025, 1, 0.0),))
    for p in (a, b):
        p.reset(0.0, model.hover_state())
    u = np.full(4, 3.0)
    a.step(u, 0.005)
    for _ in range(5):
        b.step(u, 0.001)
    np.testing.assert_allclose(a.state, b.state, atol=1e-14)


def test_commands_are_clipped_to_what_motors_can_do():
    plant = Plant(VEHICLE)
    plant.step([100.0, -5.0, 0.0, 5.0], 0.005)
    np.testing.assert_allclose(plant.thrust_n, [10.1, 0.141, 0.141, 5.0])
    with pytest.raises(ValueError, match="4 finite numbers"):
        plant.step([np.nan, 1, 1, 1], 0.005)


def test_the_rotor_speed_reaches_63_percent_of_its_step_after_one_time_constant():
    """The motors lag in speed: Omega = sqrt(f / k) covers 1 - 1/e of its step in one tau (the thrust, k Omega^2, 60.9 %)."""
    plant = Plant(VEHICLE, rate_hz=10000.0, motor_time_constant_s=0.02)
    plant.reset(0.0, model.hover_state())
    start = VEHICLE.hover_thrust_n
    plant.step(np.full(4, start + 1.0), 0.02)
    speed = (np.sqrt(plant.thrust_n[0]) - np.sqrt(start)) / (np.sqrt(start + 1.0) - np.sqrt(start))
    assert speed == pytest.approx(1 - np.exp(-1), rel=1e-9)


def test_noise_free_sensors_report_truth_and_rest_specific_force_is_plus_g():
    sensors = SensorModel(SensorNoise(enabled=False))
    x = model.hover_state((1, 2, 3))
    force = model.specific_force_body(np.full(4, VEHICLE.hover_thrust_n), np.ones(4), VEHICLE)
    imu = sensors.imu(0.0, x, force)
    np.testing.assert_allclose(imu.specific_force_mps2, [0, 0, 9.81], rtol=1e-15)
    np.testing.assert_array_equal(imu.rate_radps, 0.0)
    np.testing.assert_array_equal(sensors.position(0.0, x).position_m, [1, 2, 3])
    np.testing.assert_array_equal(sensors.attitude(0.0, x).quaternion, [1, 0, 0, 0])


def test_sensor_noise_has_the_configured_discrete_sigma_and_is_seeded():
    noise = SensorNoise(enabled=True, gyro_bias_radps=(0.01, 0.0, 0.0))
    a, b = SensorModel(noise, seed=4), SensorModel(noise, seed=4)
    x = model.hover_state()
    rates = np.array([a.imu(0.0, x, np.zeros(3)).rate_radps for _ in range(20000)])
    sigma = noise.gyro_noise_density_radps_per_rthz * np.sqrt(noise.imu_rate_hz)
    assert rates.std(axis=0) == pytest.approx(np.full(3, sigma), rel=0.03)
    assert rates.mean(axis=0) == pytest.approx([0.01, 0.0, 0.0], abs=4 * sigma / np.sqrt(20000))
    np.testing.assert_array_equal(SensorModel(noise, seed=4).imu(0, x, np.zeros(3)).rate_radps,
                                  b.imu(0, x, np.zeros(3)).rate_radps)


def test_the_imu_saturates_at_its_ranges_and_counts_it():
    import math

    sensors = SensorModel(SensorNoise(enabled=False), gyro_range_radps=4.36)
    x = model.hover_state()
    x[model.RATE] = (1.0, -6.0, 5.0)
    imu = sensors.imu(0.0, x, np.array([0.0, 200.0, 9.81]))
    np.testing.assert_allclose(imu.rate_radps, (1.0, -4.36, 4.36))
    np.testing.assert_allclose(imu.specific_force_mps2, (0.0, 16 * 9.80665, 9.81))
    np.testing.assert_allclose(sensors.attitude(0.0, x).rate_radps, (1.0, -4.36, 4.36))
    assert sensors.saturated_samples == 1
    sensors.imu(0.0, model.hover_state(), np.array([0.0, 0.0, 9.81]))
    assert sensors.saturated_samples == 1
    assert SensorModel(SensorNoise()).gyro_range_radps == math.inf  # unbounded unless given


def test_a_ground_records_the_touchdown_of_a_free_fall_and_keeps_the_vehicle_there():
    import math

    vehicle = load_vehicle()
    plant = Plant(vehicle, faults=tuple(Fault(0.0, i, 0.0) for i in (1, 2, 3, 4)), ground_z_m=0.0)  # no thrust at all
    plant.reset(0.0, model.hover_state((0.0, 0.0, 2.0)))
    while plant.touchdown is None and plant.time_s < 2.0:
        plant.step(np.full(4, vehicle.thrust_min_n), 0.005)
    g = vehicle.gravity_mps2
    td = plant.touchdown
    assert td["time_s"] == pytest.approx(math.sqrt(2 * 2.0 / g), abs=1e-3)
    assert td["vertical_speed_mps"] == pytest.approx(math.sqrt(2 * g * 2.0), rel=1e-3)
    assert td["horizontal_speed_mps"] == pytest.approx(0.0, abs=1e-9) and td["tilt_rad"] == pytest.approx(0.0, abs=1e-6)
    x = plant.step(np.full(4, vehicle.thrust_max_n), 0.5)
    assert x[2] == 0.0 and np.all(x[model.VELOCITY] == 0.0)
