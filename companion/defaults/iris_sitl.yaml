# PX4 SITL "iris" (3DR Iris) as modelled in PX4's sitl_gazebo iris.sdf; the vehicle of the
# sample PX4 log shipped in tests/data. For replay of PX4 SITL logs, not for the paper's figures.
schema: vehicle
version: 1
name: PX4 SITL Iris
source: "PX4 sitl_gazebo models/iris/iris.sdf (mass, inertia, rotor poses, motor and moment constants); drag and idle thrust assumed"
mass_kg: 1.52                    # base_link 1.5 kg + 4 rotors x 0.005 kg
gravity_mps2: 9.81
inertia_kgm2: {xx: 0.029125, yy: 0.029125, zz: 0.055225}
rotational_drag_nms: {x: 0.01, y: 0.01, z: 0.02}     # assumed: not part of the SDF
torque_coefficient_m: 0.06       # momentConstant
thrust_min_n: 0.07               # assumed idle: c = 0.1 on the quadratic thrust curve
thrust_max_n: 7.066              # motorConstant 5.84e-6 N/(rad/s)^2 x maxRotVelocity (1100 rad/s)^2
thrust_model_factor: 1.0         # rotor speed linear in the command, thrust ~ speed^2
gyro_limit_radps: 34.9           # 2000 deg/s gyro range
# The equilibrium flown under a fault (companion.config.EquilibriumObjective): J = omega_3^2 +
# beta sum(f^2) + circle_radius_weight r^2, r = g tan(tilt) / psidot^2 the circle the centre of mass
# flies at a tilted spin. 0: the paper's least-|omega_3| objective (eq. 9). 1.0e4 ((rad/s)^2 per m^2:
# a 1 cm circle costs as much as 1 rad/s of spin at 0) picks the nearly level spin that holds its
# position (Fig. 4's second fault: 0.2 mm instead of 58 mm at -3.498 instead of -3.479 rad/s).
equilibrium: {circle_radius_weight: 0.0}
rotors:                          # rotor_0..3 poses (x forward, y left), spin as in the SDF
  - {position_m: [0.13, -0.22], spin: ccw}   # 1 front-right
  - {position_m: [-0.13, 0.20], spin: ccw}   # 2 rear-left
  - {position_m: [0.13, 0.22], spin: cw}     # 3 front-left
  - {position_m: [-0.13, -0.20], spin: cw}   # 4 rear-right
