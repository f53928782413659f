# C/GMRES solver settings. Source: the paper (Fault-Tolerant Quadcopter Control Integrating Dynamic Equilibrium Analysis and NMPC), Table III, unless noted.
schema: nmpc_solver
version: 1
horizon_final_s: 0.167          # T_f
horizon_growth_per_s: 2.0       # alpha_NMPC: T(t) = T_f (1 - exp(-alpha t))
gmres_max_iterations: 20        # k_max
grid_points: 50                 # N
stabilization_per_s: 200.0      # zeta
# Safeguards of this implementation (not in the paper):
finite_difference_step: 1.0e-8  # h of forward-difference Jacobian-vector products
steps_per_period: 1             # continuation steps per control period (1: as the reference solver; see nmpc docs)
initial_newton_iterations: 50   # Newton on the initial horizon at reset (Ohtsuka 2004)
initial_newton_tolerance: 1.0e-8
shooting: multiple              # condensed multiple shooting ("single" also available)
horizon_initial_s: 0.03         # T at reset; the paper's T(t) = T_f (1 - exp(-alpha t)) starts at 0,
                                # where the solution moves on a T-scale of ~0.2 ms (see nmpc docs)
horizon_regrowth_per_s: 10.0    # alpha after a restart in flight (a rejected update re-initialised, a gap, the end
                                # of a manoeuvre or a descent): back within 5 % of T_f in 0.3 s, not 1.5 s. At
                                # alpha the short horizon lasted through a severe fault's transient: fig4_lag30's
                                # second fault, re-initialised at its onset, seeds 1-4: 25.4-27.7 mm at 2 /s,
                                # 15.4-18.7 mm at 10 /s; on RotorPy (benchmarks/independent_plant.py) 22.1 -> 12.3 mm
horizon_restart_factor: 3.0     # a restart in flight whose Newton ends above residual_bound on horizon_initial_s is
                                # tried once more on 3 x it (1: not): at a severe fault's onset the body rates make the
                                # optimum on 0.03 s bang-bang (30 ms lag in the model: Newton converges up to about
                                # 0.5 rad/s on 0.03 s, 1.5 rad/s on 0.09 s). Measured on RotorPy, a second wind, seed 8
                                # (observer at 15 rad/s): 10 updates on the plan and 41.8 mm after Fig. 4's second
                                # fault, then none and 8.0 mm
gmres_tolerance: 1.0e-4         # relative GMRES residual that ends a solve before k_max (0: always k_max)
gmres_absolute_tolerance: 1.0e-2  # ... or absolute, in units of dF/dt: the forward differences carry
                                # ~1e-16 * 1e4 / h = 1e-4 per component (1.4e-3 over 4N = 200) of noise
max_update_gap_s: 0.1           # a later update re-initialises the solver at the measured state
reference_bandwidth_radps: 1.5  # position reference enters from the state at reset, critically damped
parameter_time_constant_s: 0.0  # low-pass on m_hat and the equilibrium references (0: linear ramp only) ...
parameter_motor_lag_fraction: 0.33  # ... and at least this fraction of the model's motor time constant. With the lag in
                                # the model (17 states) a severe fault's step of m_hat and of the thrust reference
                                # outruns the continuation; at the paper's alpha the re-initialised horizon stayed
                                # short, and fig4_lag30's second fault over 12 flights left 8 of them 38-48 mm off
                                # with 7-10 unsolved updates each unfiltered, none filtered at 10 ms. With the
                                # regrowth above neither has unsolved updates (seeds 1-4: 15.4-18.7 mm filtered,
                                # 16.1-18.5 mm unfiltered); the filter is kept as the more cautious
preconditioner: riccati         # of GMRES: the Gauss-Newton Hessian by a Riccati recursion over the stages, 1-5
                                # iterations where "diagonal" (each stage's own curvature) needs 5-17: about half
                                # the solve time (benchmarks/nmpc_equal_work.py)
dummy_inputs: eliminated        # (u', mu) solved per stage in closed form on the u' > 0 branch, GMRES
                                # over u only ("continued": all 12 per stage in GMRES, as AutoGenU)
residual_bound: 100.0           # an update whose ||F|| exceeds this (or is not finite) is rejected; measured
                                # maxima of accepted updates: 21 (fig4), 36 (hover_healthy_noisy, all noise),
                                # 33 (benchmarks/nmpc.py --offsets, 20 cm / 0.3 rad start)
corrector_iterations: 10        # Newton-GMRES iterations from the previous solution replacing a rejected
                                # update; if they miss the bound too, the solver is re-initialised at (t, x)
correction_residual: 25.0       # an update whose ||F|| exceeds this gets Newton-GMRES iterations from its own
correction_iterations: 3        # result before the bound would reject it: at a severe fault's onset the
                                # continuation drifts (fig4_lag30's second fault: ||F|| up to 50, then 8 rejections
                                # and re-initialisations at a short horizon; corrected, none). 25: above fig4's
                                # accepted maximum (17), rarely reached in the noisy hover
descent_refinement_steps: 4     # in an emergency descent, before that, an update whose continuation ends above
                                # correction_residual (or not finite) is flown again from the previous solution in
                                # 4 x the steps: there (no equilibrium, thrusts on their bounds) one step per period
                                # lost the solution (||F|| from ~10 to 1e4 in one update) 29 times in 0.9 s, each
                                # followed by a re-initialisation on a short horizon. Not elsewhere: at fig4_lag30's
                                # second fault, unfiltered, it left 7 unsolved updates where Newton alone left none
cycle_budget_fraction: 0.6      # of sampling_period_s: the wall-clock time one update may take (0: unbounded). The solver
                                # checks the clock before each continuation step and Newton iteration; when
                                # the budget runs out the last accepted solution's plan is sent
hold_first_stage_above_periods: 1.5  # when telemetry (and so the command) comes slower than every 1.5
                                # periods (below 133 Hz at 5 ms), the first stage of the horizon lasts the
                                # mean interval: the command is held that long (zero-order hold), and the
                                # uniform T/N = 3.3 ms grid would plan a faster loop than the vehicle gets.
                                # 0: always the uniform grid (the paper's)
