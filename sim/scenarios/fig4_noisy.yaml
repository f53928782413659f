# Fig. 4 scenario with realistic sensor noise (sim/sensors.py defaults: ADIS16448-class
# IMU, EKF2 + motion-capture estimates).
schema: scenario
version: 1
name: fig4_noisy
description: "Paper Fig. 4 with IMU and estimate noise"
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
