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
motor_time_constant_s: 0.0      # first-order lag of rotor speed behind its command (ESC + motor +
                                # propeller). 0: the paper's model (Table I has none), so the
                                # reproduction stays exact. A real vehicle of this size has 15-50 ms
                                # (Mueller & D'Andrea model 15 ms on a smaller vehicle; larger
                                # propellers are slower); 0.03 is a documented mid-range estimate,
                                # not a measurement. Set your own: see README "Real actuators".
                                # This 0.0 is the paper's and stays: the suite reproduces the paper
                                # with it. A scenario gives its plant a lag the controller is not told
                                # of with plant: {motor_time_constant_s: ...}.
# The equilibrium flown under a fault (companion.config.EquilibriumObjective): J = omega_3^2 +
# beta sum(f^2) + circle_radius_weight r^2, r = g tan(tilt) / psidot^2 the circle the centre of mass
# flies at a tilted spin. 0: the paper's least-|omega_3| objective (eq. 9). 1.0e4 ((rad/s)^2 per m^2:
# a 1 cm circle costs as much as 1 rad/s of spin at 0) picks the nearly level spin that holds its
# position (Fig. 4's second fault: 0.2 mm instead of 58 mm at -3.498 instead of -3.479 rad/s).
equilibrium: {circle_radius_weight: 0.0}
# The air (companion.config.Aerodynamics): RotorPy's aerodynamic terms (sim/rotorpy_plant.py, scenario
# plant: {aerodynamics: vehicle}), a scenario wind's frame drag on the paper backend, and the rotor-loss
# manoeuvre's plan and tracker (companion.model.aerodynamic_wrench). The NMPC, the diagnosis and the
# equilibrium tables never read them (the paper's model has no translational drag); they are not part of
# the vehicle's config hash (the rotor-loss plans' keys add them). None is measured on a Clover: each is scaled
# from a measured vehicle by the similarity the physics gives, the arithmetic beside it.
# Clover 4.2 geometry used: 5-inch (127 mm) propellers, R = 0.0635 m, disc area A = pi R^2 =
# 0.01267 m^2 (COEX's kit, not in the paper: an assumption); hubs 0.117 m from the centre (rotors below).
# Rotor terms from the Crazyflie Brushless (RotorPy 3.0.0 vehicles/crazyfliebrushless_params.py, which
# cites Graefe et al. 2026, "How to Model Your Crazyflie Brushless", arXiv 2603.05944, and Folk 2026,
# PhD thesis, ch. 6; guarded rotors, as the Clover's): k_eta 4.052e-8 N s^2, k_d 5.09e-6, k_z 1.19e-5 N s^2/m,
# k_h 1.11e-3 N s^2/m^2; 55 mm propellers (Bitcraze), R_b = 0.0275 m. The same similarity applied to the
# Crazyflie 2.0 (Forster 2015, RotorPy's crazyflie_params.py; 45 mm propellers assumed) gives a k_d 3.4x
# and a k_z 11x smaller: the literature's spread. Identify them on the vehicle before trusting a figure.
aerodynamics:
  # Omega_max, the rotor speed at thrust_max_n (sets k_eta = 10.1 / 3000^2 = 1.122e-6 N s^2, hover
  # Omega_h = sqrt(2.004 N / k_eta) = 1336 rad/s). An assumption, not a measurement: it is a static
  # thrust coefficient C_T = T / (rho n^2 D^4) = 10.1 / (1.225 x (3000 / 2 pi)^2 x 0.127^4) = 0.139,
  # in the range of 5-inch propellers (UIUC propeller database, Brandt & Selig: ~0.10-0.17 static).
  rotor_speed_max_radps: 3000.0
  # Frame drag ~ area: the AscTec Hummingbird's (RotorPy hummingbird_params.py: c_D 0.5e-2, 0.5e-2,
  # 1e-2; its sources the UNM thesis and IEEE 7991501 it cites) x (span ratio)^2, span = hub distance
  # + propeller radius: ((0.117 + 0.0635) / (0.17 + 0.10))^2 = 0.4469 -> 2.23e-3, 2.23e-3, 4.47e-3.
  parasitic_drag_ns2pm2: [2.23e-3, 2.23e-3, 4.47e-3]
  # H force / thrust is a function of the advance ratio V / (Omega R) for similar rotors, so k_d R / k_eta
  # is kept: Crazyflie Brushless 5.09e-6 x 0.0275 / 4.052e-8 = 3.454; Clover 3.454 x 1.122e-6 / 0.0635
  # = 6.11e-5 (a hovering Clover: 4 k_d Omega_h / m = 0.40 (m/s^2) per m/s of airspeed).
  rotor_drag_ns2pm: 6.11e-5
  # the same similarity for the axial term: 1.19e-5 x 0.0275 / 4.052e-8 = 8.076; 8.076 x 1.122e-6 / 0.0635 = 1.43e-4
  induced_inflow_ns2pm: 1.43e-4
  # translational lift / hover thrust is a function of V / v_h (v_h = sqrt(T_h / (2 rho A)), momentum
  # theory), so k_h / (2 rho A) is kept, i.e. k_h ~ A ~ R^2: 1.11e-3 x (0.0635 / 0.0275)^2 = 1.11e-3 x 5.332 = 5.92e-3
  translational_lift_ns2pm2: 5.92e-3
  # blade flapping: 0 in every vehicle RotorPy ships (Hummingbird, Crazyflie 2.0, Crazyflie Brushless); no source: off
  flapping_nms2pm: 0.0
# Rotor i of the paper = PX4 quad-X motor i. Positions: body x forward, y left, metres,
# at 45 degrees on arms of l = 0.117 m (l / sqrt(2) = 0.0827315).
# Spin seen from above; ccw rotors give yaw torque row -k, cw rotors +k (eq. 3).
rotors:
  - {position_m: [0.0827315, -0.0827315], spin: ccw}   # 1 front-right
  - {position_m: [-0.0827315, 0.0827315], spin: ccw}   # 2 rear-left
  - {position_m: [0.0827315, 0.0827315], spin: cw}     # 3 front-left
  - {position_m: [-0.0827315, -0.0827315], spin: cw}   # 4 rear-right
