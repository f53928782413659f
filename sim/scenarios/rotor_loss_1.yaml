# Complete loss of rotor 1 at once in noisy hover, on the Clover 4.2 with a 2000 deg/s gyro
# (34.9 rad/s), whose range holds the relaxed-hover spin of a lost rotor (|omega_3| ~ 7 rad/s).
schema: scenario
version: 1
name: rotor_loss_1
description: "2000 deg/s Clover, noisy hover; rotor 1 -> 0 at 1 s; 8 s"
duration_s: 8.0
seed: 11
vehicle: ../../companion/defaults/clover42_2000dps.yaml
vehicle_overrides: {equilibrium: {circle_radius_weight: 1.0e+4}, aerodynamics: null}  # the position-aware equilibrium
# aerodynamics: null: the paper backend flies no air (a wind aside), and the rotor-loss plan models the vehicle's
control_period_s: 0.005
plant: {rate_hz: 1000.0}
initial: {position_m: [0.0, 0.0, 1.0]}
faults:
  - {time_s: 1.0, rotor: 1, effectiveness: 0.0}
sensors: {enabled: true}
