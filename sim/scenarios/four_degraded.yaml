# All four rotors degraded at once in noisy hover on the paper's Clover 4.2 (250 deg/s gyro):
# a spin of 1.72 rad/s.
schema: scenario
version: 1
name: four_degraded
description: "noisy hover; m = (0.15, 0.9, 0.5, 0.8) at once at 1 s; 8 s"
duration_s: 8.0
seed: 11
vehicle_overrides: {motor_time_constant_s: 0.0, equilibrium: {circle_radius_weight: 1.0e+4}}
control_period_s: 0.005
plant: {rate_hz: 1000.0}
initial: {position_m: [0.0, 0.0, 1.0]}
faults:
  - {time_s: 1.0, rotor: 1, effectiveness: 0.15}
  - {time_s: 1.0, rotor: 2, effectiveness: 0.9}
  - {time_s: 1.0, rotor: 3, effectiveness: 0.5}
  - {time_s: 1.0, rotor: 4, effectiveness: 0.8}
sensors: {enabled: true}
