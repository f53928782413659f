# C/GMRES solver settings. Source: ../shared/paper.txt, Table III, unless noted.
schema: nmpc_solver
version: 1
horizon_final_s: 0.167          # T_f
horizon_growth_per_s: 2.0       # alpha_NMPC: T(t) = T_f (1 - exp(-alpha t))
gmres_max_iterations: 20        # k_max
grid_points: 50                 # N
stabilization_per_s: 200.0      # zeta
# Safeguards of this implementation (not in the paper):
finite_difference_step: 1.0e-8  # h of forward-difference Jacobian-vector products
steps_per_period: 5             # continuation steps per 5 ms control period (1 ms each)
initial_newton_iterations: 50   # Newton on the initial horizon at reset (Ohtsuka 2004)
initial_newton_tolerance: 1.0e-8
shooting: multiple              # condensed multiple shooting ("single" also available)
