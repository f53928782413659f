# No equilibrium at all: the two front rotors (1 and 3) fail completely at once in a hover at 5 m over
# the ground (z = 0). The rear pair's thrust pitches the vehicle nose-down whatever it is, and only the
# dead rotors could stop that rotation: no hover and no descent exist. The controller cuts the motors
# to u_min (the least harmful action measured: docs/fault-envelope.md); the vehicle falls freely.
schema: scenario
version: 1
name: no_equilibrium_front_pair
description: "rotors 1 and 3 -> 0 at 1 s in a hover at 5 m, ground at 0: no equilibrium, motors cut"
duration_s: 5.0
seed: 1
# the paper's model: rotor thrust follows its command at once (plant and controller)
vehicle_overrides: {motor_time_constant_s: 0.0}
initial: {position_m: [0.0, 0.0, 5.0]}
ground_z_m: 0.0
faults:
  - {time_s: 1.0, rotor: 1, effectiveness: 0.0}
  - {time_s: 1.0, rotor: 3, effectiveness: 0.0}
sensors: {enabled: true}
