# Emergency descent: rotor 1 fails completely in a hover at 5 m over the ground (z = 0). On the
# paper's vehicle (250 deg/s gyro) the hover of (0, 1, 1, 1) needs a spin beyond the gyro range
# (class c): the controller flies the descending equilibrium, a = 3.72 m/s^2, touching down at
# sqrt(2 a h) ~ 6.1 m/s instead of 9.9 m/s in free fall.
schema: scenario
version: 1
name: descent_rotor1
description: "rotor 1 -> 0 at 1 s in a hover at 5 m, ground at 0: emergency descent (class c)"
duration_s: 6.0
seed: 1
# the paper's model: rotor thrust follows its command at once (plant and controller)
vehicle_overrides: {motor_time_constant_s: 0.0}
initial: {position_m: [0.0, 0.0, 5.0]}
ground_z_m: 0.0
faults:
  - {time_s: 1.0, rotor: 1, effectiveness: 0.0}
sensors: {enabled: true}
