# Coex Clover 4.2 with the gyro range of the IMUs PX4 flies (ICM-42688-P, BMI088: +-2000 deg/s).
# Everything else as the paper's vehicle (clover42.yaml), whose gyro reads +-250 deg/s.
# Source of every number unless noted: the paper (Fault-Tolerant Quadcopter Control Integrating Dynamic Equilibrium Analysis and NMPC), Table I (system identification).
schema: vehicle
version: 1
name: Coex Clover 4.2, 2000 deg/s gyro
source: "Paper Table I; rotor layout PX4 quad-X (airframe geometry from arm length l = 0.117 m)"
mass_kg: 0.817                  # m
gravity_mps2: 9.81              # g (standard value used throughout the paper: mg/(4 u_max) = 0.199)
inertia_kgm2: {xx: 0.0043, yy: 0.0045, zz: 0.0069}     # J_xx, J_yy, J_zz
rotational_drag_nms: {x: 0.005, y: 0.005, z: 0.010}    # d_1, d_2, d_3
torque_coefficient_m: 0.0088    # k: reaction torque about z per newton of thrust
thrust_min_n: 0.141             # u_min
thrust_max_n: 10.1              # u_max
thrust_model_factor: 0.0        # PX4 THR_MDL_FAC (MAVLink contract; PX4 default 0 = linear)
gyro_limit_radps: 34.9          # 2000 deg/s = 34.91 rad/s: ICM-42688-P and BMI088 at their widest range
motor_time_constant_s: 0.0      # first-order lag of rotor thrust behind its command (ESC + motor +
                                # propeller). 0: the paper's model (Table I has none), so the
                                # reproduction stays exact. A real vehicle of this size has 15-50 ms
                                # (Mueller & D'Andrea model 15 ms on a smaller vehicle; larger
                                # propellers are slower); 0.03 is a documented mid-range estimate,
                                # not a measurement. Set your own: see README "Real actuators".
# The equilibrium flown under a fault (companion.config.EquilibriumObjective): J = omega_3^2 +
# beta sum(f^2) + circle_radius_weight r^2, r = g tan(tilt) / psidot^2 the circle the centre of mass
# flies at a tilted spin. 0: the paper's least-|omega_3| objective (eq. 9). 1.0e4 ((rad/s)^2 per m^2:
# a 1 cm circle costs as much as 1 rad/s of spin at 0) picks the nearly level spin that holds its
# position (Fig. 4's second fault: 0.2 mm instead of 58 mm at -3.498 instead of -3.479 rad/s).
equilibrium: {circle_radius_weight: 0.0}
# Rotor i of the paper = PX4 quad-X motor i. Positions: body x forward, y left, metres,
# at 45 degrees on arms of l = 0.117 m (l / sqrt(2) = 0.0827315).
# Spin seen from above; ccw rotors give yaw torque row -k, cw rotors +k (eq. 3).
rotors:
  - {position_m: [0.0827315, -0.0827315], spin: ccw}   # 1 front-right
  - {position_m: [-0.0827315, 0.0827315], spin: ccw}   # 2 rear-left
  - {position_m: [0.0827315, 0.0827315], spin: cw}     # 3 front-left
  - {position_m: [-0.0827315, -0.0827315], spin: cw}   # 4 rear-right
