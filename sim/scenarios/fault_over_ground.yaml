# The fault envelope's base flight: a noise-free hover at 5 m over the ground (z = 0) in which
# rotor 1 loses 40 % of its effectiveness at 1 s. Over a ground a pattern with no hover ends in
# a touchdown, measured (an emergency descent's, or a fall's), instead of leaving the box.
schema: scenario
version: 1
name: fault_over_ground
description: "rotor 1 -> 0.6 at 1 s in a hover at 5 m, ground at 0; 6 s"
duration_s: 6.0
seed: 1
# the paper's model: rotor thrust follows its command at once (plant and controller)
vehicle_overrides: {motor_time_constant_s: 0.0}
initial: {position_m: [0.0, 0.0, 5.0]}
ground_z_m: 0.0
faults:
  - {time_s: 1.0, rotor: 1, effectiveness: 0.6}
