# Fig. 4 scenario on realistic actuators: IMU and estimate noise, and motors that lag their
# commands by a first-order 50 ms time constant, known to the controller.
schema: scenario
version: 1
name: fig4_lag50
description: "Paper Fig. 4 with noise and a 50 ms motor lag known to the controller"
duration_s: 20.0
seed: 7
control_period_s: 0.005
plant: {rate_hz: 1000.0}
vehicle_overrides: {motor_time_constant_s: 0.05, equilibrium: {circle_radius_weight: 0.0}}  # and the paper's equilibrium objective
initial: {position_m: [0.0, 0.0, 1.0]}
faults:
  - {time_s: 3.0, rotor: 1, effectiveness: 0.6}
  - {time_s: 10.0, rotor: 3, effectiveness: 0.1}
sensors: {enabled: true}
