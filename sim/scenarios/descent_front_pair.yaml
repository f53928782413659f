# Emergency descent: the two front rotors (1 and 3) drop to 10 % at once in a hover at 5 m over the
# ground (z = 0). No hover exists (class d): the four thrusts can be at most m_i u_max = 1.01 N each
# to stay level, so the controller flies the level descending equilibrium without spin,
# a = g - 4 (0.1 u_max) / M = 4.87 m/s^2, touching down at sqrt(2 a h) ~ 7.0 m/s (free fall: 9.9 m/s).
schema: scenario
version: 1
name: descent_front_pair
description: "rotors 1 and 3 -> 0.1 at 1 s in a hover at 5 m, ground at 0: emergency descent (class d)"
duration_s: 6.0
seed: 2
# the paper's model: rotor thrust follows its command at once (plant and controller)
vehicle_overrides: {motor_time_constant_s: 0.0}
initial: {position_m: [0.0, 0.0, 5.0]}
ground_z_m: 0.0
faults:
  - {time_s: 1.0, rotor: 1, effectiveness: 0.1}
  - {time_s: 1.0, rotor: 3, effectiveness: 0.1}
sensors: {enabled: true}
