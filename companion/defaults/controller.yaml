# Fault-tolerant NMPC cost and diagnosis settings.
# Source: the paper (Fault-Tolerant Quadcopter Control Integrating Dynamic Equilibrium Analysis and NMPC), Table II (weights), Sec. IV-B (gamma, k_p, 5 ms period).
schema: controller
version: 1
sampling_period_s: 0.005               # control period (Sec. IV-B)
weights:
  position: [8.35e+4, 8.35e+4, 7.51e+4]   # s1, s2, s3
  velocity: [3.87e+3, 3.87e+3, 1.06e+4]   # s4, s5, s6
  angular_rate: [2.52e+2, 2.52e+2, 2.50] # s7, s8, s9
  tilt: 1.93                           # s10, on (q1^2 + q2^2)
  thrust: [2.34, 2.34, 2.34, 2.34]     # r1..r4
  dummy: [0.100, 0.100, 0.100, 0.100]  # r'1..r'4
rate_penalty:                          # eq. (11); omega_max comes from the vehicle
  enabled: true
  gain: 1000.0                         # gamma
  slope_s_per_rad: 50.0                # k_p
diagnosis:                             # Sec. III-B; values chosen here, not in the paper
  filter_cutoff_hz: 30.0               # LPF of Fig. 2 on specific force and angular acceleration
  effectiveness_cutoff_hz: 10.0        # LPF on m_hat
  fault_threshold: 0.1                 # |m_hat - 1| that counts as a departure
  fault_confirm_s: 0.05                # how long it must persist to report a fault
  informative_thrust_fraction: 0.5     # below this fraction of the hover thrust a rotor's m_hat learns slower,
                                       # as (u / (fraction x hover))^2: the ratio f_hat / u amplifies noise by 1 / u
disturbance:                           # the disturbance observer (companion/disturbance.py); values chosen here, not in the paper
  enabled: true                        # offset-free control in wind and unmodelled drag (set false for the paper's bare NMPC)
  force_bandwidth_radps: 20.0          # both poles of the velocity observer: a constant force is 95 % estimated after 4.74 / 20 = 0.24 s
  torque_bandwidth_radps: 5.0          # both poles of the body-rate observer
  force_limit_weight_fraction: 0.3     # |F_ext| per axis at most 0.3 x the weight
  torque_limit_authority_fraction: 0.1 # |tau_ext| per axis at most 0.1 x the rotors' torque range about that axis
  transient_effectiveness_step: 0.1    # a diagnosis transient: any m_hat this far from its 0.2 s low-pass (times u / hover thrust) ...
  transient_time_constant_s: 0.2
  hold_s: 0.5                          # ... holds the estimate until this long after it
  separate_torque_from_faults: true    # the diagnosis fits the rotors to the torque beyond this estimate, which learns with the rotors
                                       # no fault is reported on at full effectiveness: a steady torque is a disturbance, not a fault
