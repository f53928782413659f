# Fig. 4 with sensor noise (as fig4_noisy) flown at the telemetry rates a real serial link
# carries: HIGHRES_IMU at 160 Hz instead of one sample per 5 ms period, each sample time
# jittered by a uniform +-1 ms. PX4 streams HIGHRES_IMU at 50 Hz on an Onboard link unless
# asked, and a 921600-baud link carries roughly 160-180 Hz of it in practice (docs/px4.md).
# Assumed for the two slower streams (what PX4 would send next to that IMU stream, not
# measured on hardware): ATTITUDE_QUATERNION at the 50 Hz the companion requests,
# LOCAL_POSITION_NED at the 50 Hz the companion requests.
# The IMU noise per sample follows the rate (sensors.imu_rate_hz defaults to imu_rate_hz).
schema: scenario
version: 1
name: fig4_imu160
description: "Paper Fig. 4 with noise, HIGHRES_IMU at 160 Hz, +-1 ms jitter"
duration_s: 20.0
seed: 7
control_period_s: 0.005
plant: {rate_hz: 1000.0}
# the paper's model: rotor thrust follows its command at once (plant and controller), and its
# least-|omega_3| equilibrium objective (eq. 9): no circle-radius term
vehicle_overrides: {motor_time_constant_s: 0.0, equilibrium: {circle_radius_weight: 0.0}}
initial: {position_m: [0.0, 0.0, 1.0]}
faults:
  - {time_s: 3.0, rotor: 1, effectiveness: 0.6}
  - {time_s: 10.0, rotor: 3, effectiveness: 0.1}
sensors: {enabled: true}
telemetry: {imu_rate_hz: 160, attitude_rate_hz: 50, position_rate_hz: 50, jitter_s: 0.001}
