# Both rotors of a diagonal pair (1 front-right, 2 rear-left) lost at once in noisy hover, on the
# Clover 4.2 with a 2000 deg/s gyro: the level spin at k M g / d3 = 7.05 rad/s (rotors 3, 4 at M g / 2).
schema: scenario
version: 1
name: diagonal_pair_loss
description: "2000 deg/s Clover, noisy hover; rotors 1 and 2 -> 0 at 1 s; 8 s"
duration_s: 8.0
seed: 11
vehicle: ../../companion/defaults/clover42_2000dps.yaml
vehicle_overrides: {equilibrium: {circle_radius_weight: 1.0e+4}}  # the position-aware equilibrium
control_period_s: 0.005
plant: {rate_hz: 1000.0}
initial: {position_m: [0.0, 0.0, 1.0]}
faults:
  - {time_s: 1.0, rotor: 1, effectiveness: 0.0}
  - {time_s: 1.0, rotor: 2, effectiveness: 0.0}
sensors: {enabled: true}
