"""Run a scenario through plant + sensors + controller in one process (fast, deterministic).

The controller sees only what a flight controller would report (``sim.sensors``); the
plant alone knows the true faults. The telemetry streams sample the plant at the times of
the scenario's :class:`~sim.streams.TelemetrySchedule` (by default all three once per
control period), as the mock autopilot does; one control cycle per IMU sample, with the
latest attitude and position carried to the IMU time as the companion carries them
(:class:`companion.gap_prediction.ImuHistory`). The plant integrates at its own rate, holding the last
command between cycles (zero-order hold).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from companion import model
from companion.gap_prediction import ImuHistory
from companion.records import RUN_TIMESERIES
from firmware_bridge.samples import MeasurementError
from firmware_bridge.scheduling import single_threaded_blas

from .divergence import diverged
from .plants import make_plant
from .scenario import Scenario
from .sensors import SensorModel
from .streams import TelemetrySchedule

__all__ = ["Run", "run_scenario"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Run:
    """Time series of one run, sampled at each control cycle (each IMU sample; paper frames, SI units).

    Arrays have one row per cycle: ``state`` (n, 13) true plant state at ``time_s``;
    ``effectiveness`` true m; ``effectiveness_hat`` diagnosed m_hat; ``thrust_n`` command;
    ``rate_ref_radps``, ``thrust_ref_n``, ``tilt_ref`` the NMPC references; ``class_letter``
    the class letter of the reference ('-' for fixed references); ``residual`` ||F||;
    ``solve_time_s`` controller time per cycle.
    """

    scenario: Scenario
    variant: str
    target_position_m: np.ndarray
    time_s: np.ndarray
    state: np.ndarray
    effectiveness: np.ndarray
    effectiveness_hat: np.ndarray
    thrust_n: np.ndarray
    rate_ref_radps: np.ndarray
    thrust_ref_n: np.ndarray
    tilt_ref: np.ndarray
    class_letter: np.ndarray
    residual: np.ndarray
    solve_time_s: np.ndarray
    fault_events: tuple
    diverged: bool
    touchdown: dict | None = None  # the plant's record of the first ground contact (scenario ground_z_m)
    descent: dict | None = None  # the controller's first emergency descent (companion.modes.descent.Descent.as_dict), if any
    motors_cut_s: float | None = None  # when the controller cut the motors (no equilibrium at all), if it did

    def save_npz(self, path) -> None:
        """Write the arrays to ``path`` as :data:`companion.records.RUN_TIMESERIES` (npz, no pickle)."""
        RUN_TIMESERIES.write(path, **{name: getattr(self, name) for name in RUN_TIMESERIES.names})


def run_scenario(scenario: Scenario, controller, progress=None, wall_clock_budget: bool = False, command_delay=None) -> Run:
    """Fly ``scenario`` with ``controller`` (a :class:`companion.ftc.FaultTolerantController`).

    ``progress``: optional callable(fraction) for long runs. ``command_delay``: optional
    callable(time_s) -> s, called after each cycle: how long after its sample that cycle's command
    reaches the motors, the previous command acting until then (default: at once, as in lockstep;
    a delay over the sampling interval is cut at the next sample). A run stops early, with
    ``diverged`` set, at the first cycle :func:`sim.divergence.diverged` (a 10 m box, a 90 degree tilt);
    over a ground (``scenario.ground_z_m``) it goes on to the touchdown (``Run.touchdown``).
    The flight is seeded and reproducible: the controller's wall-clock cycle budget is off
    (the load of the machine must not change it) unless ``wall_clock_budget``; SITL and the
    companion on a vehicle run with it.
    """
    budget_s = controller.cycle_budget_s
    if not wall_clock_budget:
        controller.cycle_budget_s = 0.0
    try:
        # as the companion's loop runs it: BLAS on one thread. The results are the same either way
        # (the matrices are too small to split), but an idle pool spins on the other cores: a seeded
        # Fig. 4 flight took 1.4x its wall time in CPU with it
        with single_threaded_blas():
            return _fly(scenario, controller, progress, command_delay)
    finally:
        controller.cycle_budget_s = budget_s


def _fly(scenario: Scenario, controller, progress, command_delay) -> Run:
    schedule = TelemetrySchedule.for_scenario(scenario)
    end_us = round(scenario.duration_s * 1e6)
    flying = scenario.plant_vehicle
    plant = make_plant(scenario)  # the scenario's plant.backend, flying scenario.plant_vehicle
    plant.reset(0.0, scenario.initial_state)
    sensors = SensorModel(scenario.sensors, scenario.seed, gyro_range_radps=flying.gyro_limit_radps)
    target = scenario.initial_state[model.POSITION].copy()
    controller.engage(target)
    rec = {k: [] for k in ("t", "x", "m", "mh", "u", "w", "ur", "tilt", "cls", "res", "cpu")}
    has_diverged = False
    command = before = np.full(4, scenario.vehicle.hover_thrust_n)
    before_s = 0.0  # how much longer the command before acts: the last command's delay still to run
    attitude = position = None
    history = ImuHistory(scenario.vehicle.gravity_mps2)
    now_us = 0
    while (t_us := schedule.next_us()) is not None and t_us <= end_us:
        if t_us > now_us:
            span = (t_us - now_us) / 1e6
            if before_s > 0.0:
                plant.step(before, min(before_s, span))
            if span > before_s:
                plant.step(command, span - before_s)
            before_s = max(0.0, before_s - span)
            if plant.touchdown is not None:
                log.info("t=%.3f s: touchdown at %.2f m/s", plant.touchdown["time_s"], plant.touchdown["vertical_speed_mps"])
                break
            now_us = t_us
        due = schedule.pop_due(t_us)
        t, x = t_us / 1e6, plant.state
        imu = sensors.imu(t, x, plant.specific_force_mps2) if "HIGHRES_IMU" in due else None
        if "ATTITUDE_QUATERNION" in due:
            attitude = sensors.attitude(t, x)
        if "LOCAL_POSITION_NED" in due:
            position = sensors.position(t, x)
        if imu is None or attitude is None or position is None:
            continue
        previous = command
        try:
            command = controller.update(imu, *history.carried(attitude, position, imu))
            controller.after_command()
        except MeasurementError as exc:  # keep the previous command, as the companion does
            log.warning("t=%.3f s: %s; previous command held", t, exc)
        if command_delay is not None:
            before, before_s = previous, float(command_delay(t))
        r = controller.last
        for key, value in (
            ("t", t), ("x", x), ("m", plant.effectiveness), ("mh", r.effectiveness), ("u", command),
            ("w", r.parameters.rate_ref_radps), ("ur", r.parameters.thrust_ref_n), ("tilt", r.parameters.tilt_ref),
            ("cls", r.class_letter), ("res", r.residual), ("cpu", r.solve_time_s),
        ):
            rec[key].append(value)
        if not has_diverged and diverged(x, target):
            has_diverged = True
            log.warning("t=%.3f s: vehicle diverged (left the 10 m box or tilted past 90 deg)", t)
            if scenario.ground_z_m is None:
                break  # with a ground the flight goes on to its touchdown
        if progress is not None and len(rec["t"]) % 200 == 0:
            progress(t_us / end_us)
    return Run(
        scenario=scenario,
        variant=controller.variant,
        target_position_m=target,
        time_s=np.array(rec["t"]),
        state=np.array(rec["x"]),
        effectiveness=np.array(rec["m"]),
        effectiveness_hat=np.array(rec["mh"]),
        thrust_n=np.array(rec["u"]),
        rate_ref_radps=np.array(rec["w"]),
        thrust_ref_n=np.array(rec["ur"]),
        tilt_ref=np.array(rec["tilt"]),
        class_letter=np.array(rec["cls"]),
        residual=np.array(rec["res"]),
        solve_time_s=np.array(rec["cpu"]),
        fault_events=tuple(controller.diagnosis.events),
        diverged=has_diverged,
        touchdown=plant.touchdown,
        descent=_first_descent(controller),
        motors_cut_s=getattr(controller, "motors_cut_s", None),
    )


def _first_descent(controller) -> dict | None:
    descents = getattr(controller, "descents", None)
    return descents[0].as_dict() if descents else None
