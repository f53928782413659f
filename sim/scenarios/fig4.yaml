# The paper's Fig. 4 scenario (Sec. IV-B): stationary hover; rotor 1 loses 40 % of its
# effectiveness at t = 3 s; the adjacent rotor 3 then loses 90 % at t = 10 s; 20 s.
# Noise-free sensors, as in the paper.
schema: scenario
version: 1
name: fig4
description: "Paper Fig. 4: rotor 1 -> 0.6 at 3 s, adjacent rotor 3 -> 0.1 at 10 s"
duration_s: 20.0
seed: 1
control_period_s: 0.005
plant: {rate_hz: 1000.0}
# the paper's model: rotor thrust follows its command at once (plant and controller), and its
# least-|omega_3| equilibrium objective (eq. 9): no circle-radius term
vehicle_overrides: {motor_time_constant_s: 0.0, equilibrium: {circle_radius_weight: 0.0}}
initial: {position_m: [0.0, 0.0, 1.0]}
faults:
  - {time_s: 3.0, rotor: 1, effectiveness: 0.6}
  - {time_s: 10.0, rotor: 3, effectiveness: 0.1}
sensors: {enabled: false}
