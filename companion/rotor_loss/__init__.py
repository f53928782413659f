"""The manoeuvre after the complete loss of one rotor: a planned transition from hover into the
relaxed hover (a spin about a vertical axis, Mueller and D'Andrea), tracked by a time-varying LQR.

Why a plan: a lost rotor leaves its diagonal partner pressed against u_min, whose torque nothing
cancels until the spin has built up (the yaw drag time constant J_zz / d_3, 0.69 s on the Clover);
until then the vehicle must tilt and move in a way that only a long look ahead finds. The NMPC's
horizon and its continuation solver (C/GMRES follows a solution from cycle to cycle; it cannot find
one from hover when the optimum is seconds away) do not, and the measured flight drifted 2 m.

:func:`.plan.plan_transition` (offline, casadi + IPOPT, RK4 multiple shooting of the shared model
:func:`companion.model.rk4_step`, or :func:`~companion.model.actuated_rk4_step` with the motor lag,
commands held over each interval) starts in hover at rest with the rotor dead, the commands held
at the hover thrust for the diagnosis delay, then free in [u_min, u_max]. It minimises the peak
position deviation over the horizon and ends, with the last commands held, exactly on a relaxed
hover: body rates constant, spin axis vertical, height held, the centre of mass on a circle
about the hold point (of least radius: :data:`.plan.CIRCLE_WEIGHT`). Body rates stay within
``rate_fraction`` of the gyro range and the tilt below ``tilt_limit_rad`` at every node.
:func:`.cache.load_transitions` plans each loss that has a hover within the gyro range once per vehicle
(cached, keyed by what shapes a plan: :mod:`.plan`'s source and the model's, the vehicle's physics
and :data:`.cache.PLAN_SETTINGS`; rotors related by a half turn share one plan, :func:`.cache.half_turned`).

The manoeuvre starts once the diagnosis reads the rotor as lost (``companion.modes.manoeuvre``), so it is
planned to start after a delay; the controller flies the NMPC until then.

:class:`.tracker.TransitionTracker` regulates the error to the plan with a discrete time-varying LQR (the
Riccati recursion along the plan's linearisation at the control period, from the infinite-horizon solution
of the final equilibrium), its commands desaturated along the live rotors' thrust-only direction, and
then holds a relaxed hover for as long as the manoeuvre lasts: the one that spins at the vehicle's
measured spin rate (:mod:`.relaxed_hover`, solved for more and less yaw drag than the model's), turned to
its measured yaw, with the LQR of the rotors not resting on a bound. Throughout, the height error is
integrated (bounded) into the error the LQR sees: the disturbance observer is held while the manoeuvre
is flown, and a vertical force the model lacks would otherwise leave the vehicle below its plan.
Errors are taken in the plan's body frame (position, velocity, attitude as 2 vec(q_ref* q), body
rates, and the rotors' thrusts of a motor lag), where the final equilibrium is time-invariant.

Modules: :mod:`.plan` (the IPOPT plan), :mod:`.tracker` (the TV-LQR), :mod:`.cache` (which losses
are planned, and the plans' cache), :mod:`.relaxed_hover` (the hovers held after the plan).

Frames: the paper's (inertial z up; body x forward, y left, z up); SI units.
"""
