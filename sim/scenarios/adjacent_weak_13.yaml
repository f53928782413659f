# Two adjacent rotors weakened at once in noisy hover on the paper's Clover 4.2 (250 deg/s gyro):
# rotor 1 -> 0.1 and rotor 3 -> 0.3 at 1 s. A tilted spin of ~3.5 rad/s, in the gyro's range.
schema: scenario
version: 1
name: adjacent_weak_13
description: "noisy hover; rotor 1 -> 0.1 and rotor 3 -> 0.3 at once at 1 s; 14 s"
# 14 s, not 8: the vehicle sinks ~0.19 m while the spin builds up, and the heaviest weight any
# equilibrium carries is only 1 % above its own (vertical margin 0.095 m/s^2), so climbing back
# takes at least 2 sqrt(0.19 / 0.095) = 2.8 s; measured, it has settled ~7 s after the fault
duration_s: 14.0
seed: 11
vehicle_overrides: {motor_time_constant_s: 0.0, equilibrium: {circle_radius_weight: 1.0e+4}}
control_period_s: 0.005
plant: {rate_hz: 1000.0}
initial: {position_m: [0.0, 0.0, 1.0]}
faults:
  - {time_s: 1.0, rotor: 1, effectiveness: 0.1}
  - {time_s: 1.0, rotor: 3, effectiveness: 0.3}
sensors: {enabled: true}
