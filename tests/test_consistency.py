"""Consistency between the streams: a plausible forged gyro offset is refused because the attitude stream contradicts it.

The attack: after each sample the engaged companion answered, a HIGHRES_IMU from the autopilot's own address and
ids, stamped 1 ms after the genuine one, its gyro 0.5 rad/s off about x (roll), every value within the limits.
Validation accepts it; the checks of firmware_bridge/consistency.py refuse it once the contradiction has persisted
for 10 ms. The negative control flies the same attack with the checks off."""

import json

import hostile
import numpy as np
import pytest

from firmware_bridge.consistency import ConsistencyChecker, ConsistencySettings, quaternion_rate
from firmware_bridge.samples import AttitudeSample, ImuSample

G = 9.80665


def _forged_gyro(flight):
    """One forged HIGHRES_IMU per answered sample once engaged: the genuine one's values, 1 ms later, xgyro + 0.5 rad/s."""
    if not flight.app.engaged or "HIGHRES_IMU" not in flight.latest:
        return []
    m = flight.latest["HIGHRES_IMU"]
    forged = hostile._restamped(m, 1.0, xgyro=m.xgyro + 0.5)
    return [(hostile.pack(forged), hostile.AUTOPILOT_ADDRESS)]


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    scenario = hostile.contract_rates_scenario(tmp_path_factory.mktemp("scenario"))
    quiet = hostile.LockstepFlight(scenario).fly()
    defended = hostile.LockstepFlight(scenario, attack=_forged_gyro, prepare=lambda f: setattr(
        f.app, "consistency", ConsistencyChecker(ConsistencySettings(refuse_gyro=True)))).fly()
    off = hostile.LockstepFlight(scenario, attack=_forged_gyro, prepare=lambda f: setattr(
        f.app, "consistency", ConsistencyChecker(ConsistencySettings(enabled=False)))).fly()
    return quiet, defended, off


def _deviation_m(flight, quiet) -> float:
    assert [t for t, _ in flight.states] == [t for t, _ in quiet.states]
    return float(np.max(np.linalg.norm(flight.positions() - quiet.positions(), axis=1)))


@pytest.mark.slow
@pytest.mark.truth("regression", "a forged gyro offset against the attitude stream, on the project's own model")
def test_a_forged_gyro_offset_is_refused_as_inconsistent_and_without_the_check_it_moves_the_vehicle(flights):
    quiet, defended, off = flights
    assert quiet.app.rejections()["inconsistent"] == 0 and quiet.app.summary.inconsistencies == 0  # no false alarm
    refused = defended.app.rejections()["inconsistent"]
    deviation, deviation_off = _deviation_m(defended, quiet), _deviation_m(off, quiet)
    print(json.dumps({"refused": refused, "episodes": defended.app.summary.inconsistencies,
                      "deviation_m": deviation, "deviation_off_m": deviation_off}))
    assert defended.crash is None and off.crash is None
    assert refused > 500 and defended.app.summary.inconsistencies >= 1
    assert "HIGHRES_IMU inconsistent: gyro contradicts ATTITUDE_QUATERNION's rates" in defended.app.out.getvalue()
    # the two forged samples accepted before the 10 ms persistence window is reached still move the flight a little
    # (the diagnosis learns from them): measured 0.21 m, against 35 m without the check
    assert deviation < 0.3, deviation
    assert off.app.rejections()["inconsistent"] == 0 and deviation_off > 1.0, deviation_off  # the attack reaches the controller

def test_noise_of_the_simulated_sensors_is_far_inside_the_thresholds():
    """The simulated noise (sim/sensors.py) alone, 2000 samples: the residuals stay below a third of the thresholds."""
    from sim.sensors import SensorModel, SensorNoise

    sensors = SensorModel(SensorNoise(), seed=3)
    checker = ConsistencyChecker(ConsistencySettings(refuse_gyro=True))
    x = np.concatenate([[0.0, 0.0, 1.0], np.zeros(3), [0.2, -0.1, 0.05], [1.0, 0.0, 0.0, 0.0]])
    worst = {}
    for k in range(2000):
        t = 0.005 * (k + 1)
        att = sensors.attitude(t, x)
        checker.check(sensors.position(t, x) if k % 4 == 0 else att)
        if k % 4 == 0:
            checker.check(att)
        checker.check(sensors.imu(t, x, np.array([0.0, 0.0, G])))
        for name, r in checker.last_residuals.items():
            worst[name] = max(worst.get(name, 0.0), r)
    s = ConsistencySettings()
    assert worst["gyro"] < s.gyro_threshold_radps / 3 and checker.refused == 0, worst


def test_a_gyro_offset_shorter_than_the_persistence_window_is_accepted_and_a_longer_one_refused():
    checker = ConsistencyChecker(ConsistencySettings(refuse_gyro=True))
    q = np.array([1.0, 0.0, 0.0, 0.0])
    refused = []
    for k in range(40):
        t = 0.005 * (k + 1)
        checker.check(AttitudeSample(t, q, np.zeros(3)))
        offset = 0.5 if k >= 10 else 0.0
        try:
            checker.check(ImuSample(t + 0.001, np.array([0.0, 0.0, G]), np.array([offset, 0.0, 0.0])))
        except Exception as exc:  # noqa: BLE001 - the refusal under test
            assert exc.kind == "inconsistent" and "HIGHRES_IMU" in str(exc)
            refused.append(k)
    assert refused == list(range(12, 40))  # 10 ms and 2 samples after the first beyond the threshold: then every one
    assert len(checker.pop_reports()) == 1 and checker.pop_reports() == []



def test_the_witness_allows_what_the_rotors_give_between_its_instant_and_the_gyros():
    """A rate oscillating at 80 Hz (a loop chattering at its 160 Hz telemetry's Nyquist rate, 150 rad/s^2 at
    most) moves 0.3 rad/s in the 2 ms between a 50 Hz attitude sample and the gyro's: no contradiction. The
    same offset forged at the attitude's own instant is one."""
    q = np.array([1.0, 0.0, 0.0, 0.0])

    def rate(t):
        return np.array([0.3 * np.sin(2 * np.pi * 80.0 * t + 1.0), 0.0, 0.0])

    def refusals(carry_s, offset_radps):
        checker, refused = ConsistencyChecker(ConsistencySettings(refuse_gyro=True)), 0
        for k in range(50):
            t = 0.02 * (k + 1)
            checker.check(AttitudeSample(t, q, rate(t)))
            try:
                checker.check(ImuSample(t + carry_s, np.array([0.0, 0.0, G]), rate(t + carry_s) + [offset_radps, 0.0, 0.0]))
            except Exception as exc:  # noqa: BLE001 - the refusal under test
                assert exc.kind == "inconsistent"
                refused += 1
        return refused

    assert max(abs(rate(0.02 * (k + 1) + 0.002)[0] - rate(0.02 * (k + 1))[0]) for k in range(50)) > 0.25
    assert refusals(0.002, 0.0) == 0
    assert refusals(0.0, 0.3) > 40

def test_the_quaternion_derivative_is_the_body_rate():
    w = np.array([0.3, -0.2, 1.0])
    dt = 0.04
    angle = np.linalg.norm(w) * dt
    dq = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * w / np.linalg.norm(w)])
    np.testing.assert_allclose(quaternion_rate(np.array([1.0, 0, 0, 0]), dq, dt), w, rtol=1e-9)
