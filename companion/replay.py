"""Replay a recorded flight through the pipeline: diagnosis, equilibrium lookup, optional NMPC.

    python -m companion replay LOG --out DIR [--vehicle VEHICLE.yaml] [--nmpc] [--motor-channels A,B,C,D] [--allow-ground]

The log (.tlog of the companion or autopilot, or a PX4 .ulg) is read by
:mod:`firmware_bridge.logs` into the same typed samples the companion receives live.
For each IMU sample, as fast as it can:

* the diagnosis estimates m_hat from the IMU and the motor command *recorded in the log*
  (what the rotors were actually told), converted to thrust by the vehicle's thrust model, beside
  the disturbance observer, as the controller flies them (:func:`companion.ftc.diagnose`: a torque
  the model lacks is the observer's, not a rotor's);
* the equilibrium table gives the class and references for m_hat;
* with ``--nmpc`` the compiled NMPC computes the command it would have sent.

Diagnosis runs only while the vehicle flies (:class:`companion.identify.AirborneDetector`:
every recorded motor thrust at or above u_min and their sum at least half the weight, not
landed by the log's land detector when it has one, and lifted off): on the ground the IMU measures the ground's reaction, not thrust, and
m_hat would be meaningless. A log in which the vehicle never flies raises
:class:`NotAirborneError` (unless ``allow_ground``): its rows would all read m_hat = 1.

The summary says what the replay can and cannot say: the motor mapping and its source,
parameter fall-backs, airborne time, samples used, and how well the vehicle explains the
log (:func:`companion.identify.model_fit`, residuals of the force and torque equations);
when that says the vehicle is not the one that flew, ``warnings`` says why. Results go to
``DIR/replay.csv`` and ``DIR/replay.png``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_bridge.logs import FlightLog, MotorCommandSample, read_log
from firmware_bridge.motors import ThrustModel
from firmware_bridge.samples import AttitudeSample, ImuSample, PositionSample

from .config import ControllerSettings, Vehicle, load_controller
from .diagnosis import FaultDiagnosis
from .disturbance import DisturbanceEstimate, DisturbanceObserver, thrust_per_torque
from .equilibrium import load_table
from .ftc import diagnose, diagnosis_quiet_s, equilibrium_parameters, rate_penalty_gain
from .identify import AIRBORNE_THRUST_FRACTION, LIFTOFF_HEIGHT_M, AirborneDetector, ModelFit, model_fit
from .nmpc import NmpcController

__all__ = ["NotAirborneError", "ReplayResult", "replay", "write_outputs"]


class NotAirborneError(ValueError):
    """The vehicle never counts as airborne in the log: a diagnosis of it would say nothing."""

CSV_FIELDS = (
    "time_s", "flying", "m1", "m2", "m3", "m4", "class", "omega3_ref",
    "recorded_u1", "recorded_u2", "recorded_u3", "recorded_u4", "nmpc_u1", "nmpc_u2", "nmpc_u3", "nmpc_u4",
)


@dataclass(frozen=True)
class ReplayResult:
    """One row per IMU sample that had attitude, position and a motor command before it."""

    log: FlightLog
    time_s: np.ndarray
    flying: np.ndarray
    effectiveness_hat: np.ndarray  # (n, 4)
    class_letter: np.ndarray  # class letters
    yaw_rate_ref_radps: np.ndarray
    recorded_thrust_n: np.ndarray  # (n, 4) from the recorded commands
    nmpc_thrust_n: np.ndarray  # (n, 4), NaN without --nmpc
    fault_events: tuple
    fit: ModelFit  # how well the vehicle explains the log's airborne part


def replay(log_path, vehicle: Vehicle, controller: ControllerSettings | None = None, with_nmpc: bool = False,
           motor_channels=None, allow_ground: bool = False) -> ReplayResult:
    """Run the pipeline over the log at ``log_path`` (see the module docstring); ``motor_channels``:
    the .ulg outputs (1-based) of rotors 1..4 (see :func:`firmware_bridge.logs.read_ulog`)."""
    log = read_log(log_path, motor_channels=motor_channels)
    controller = controller or load_controller()
    thrust_model = ThrustModel(vehicle.thrust_max_n, 0.0 if log.motors_linear_in_thrust else vehicle.thrust_model_factor)
    diagnosis = FaultDiagnosis(vehicle, controller.diagnosis)
    observer = DisturbanceObserver(vehicle, controller.disturbance)  # as flown: the diagnosis needs its torque
    estimate = DisturbanceEstimate.zero()
    per_torque = thrust_per_torque(vehicle)
    table = load_table(vehicle)
    gain = rate_penalty_gain(controller)
    nmpc = None
    if with_nmpc:
        nmpc = NmpcController.build(vehicle, controller)
    attitude: AttitudeSample | None = None
    position: PositionSample | None = None
    motor: MotorCommandSample | None = None
    rows = []
    detector = AirborneDetector(vehicle)
    was_flying, engaged = False, False
    for sample in log.events():
        if isinstance(sample, AttitudeSample):
            attitude = sample
        elif isinstance(sample, PositionSample):
            position = sample
        elif isinstance(sample, MotorCommandSample):
            motor = sample
        elif isinstance(sample, ImuSample) and attitude and position and motor:
            thrust = thrust_model.thrust_n(motor.command)
            airborne = detector.update(thrust, position.position_m[2], log.landed_at(sample.time_s))
            if airborne and not was_flying:
                diagnosis.reset(diagnosis_quiet_s(controller.disturbance))
                observer.reset()
                estimate = DisturbanceEstimate.zero()
            was_flying = airborne
            x = np.concatenate([position.position_m, position.velocity_mps, sample.rate_radps, attitude.quaternion])
            m_hat = np.ones(4)
            if airborne:
                m_hat, estimate = diagnose(diagnosis, observer, sample, x, thrust, estimate)
            ref = table.query(m_hat / diagnosis.mass_scale)
            u_nmpc = np.full(4, np.nan)
            if nmpc is not None and airborne:
                if nmpc.state_size > x.size:  # a lagging vehicle: the logged command stands for the rotor thrust
                    x = np.concatenate([x, thrust])
                params = equilibrium_parameters(
                    m_hat, ref, tuple(position.position_m), (0.0, 0.0, 0.0), gain, diagnosis.mass_kg, estimate,
                    vehicle.gravity_mps2, per_torque,
                )
                if not engaged:
                    u_nmpc = nmpc.reset(sample.time_s, x, params)
                    engaged = True
                else:
                    u_nmpc = nmpc.update(sample.time_s, x, params)
            rows.append((sample.time_s, airborne, m_hat, ref.class_letter, ref.rate_radps[2], thrust, u_nmpc))
    if not rows:
        raise ValueError(f"{log_path}: no IMU sample follows an attitude, a position and a motor command; nothing to replay")
    if not allow_ground and not any(r[1] for r in rows):
        thrust = np.array([r[5] for r in rows])
        raise NotAirborneError(
            f"{Path(log_path).name}: the vehicle never counts as airborne (every rotor >= u_min = {vehicle.thrust_min_n} N, "
            f"sum >= {AIRBORNE_THRUST_FRACTION:g} x the weight, land detector not 'landed', {LIFTOFF_HEIGHT_M} m climbed): the largest total thrust from "
            f"the recorded commands is {thrust.sum(axis=1).max():.2f} N for a weight of "
            f"{vehicle.mass_kg * vehicle.gravity_mps2:.2f} N ({log.motor_map}); check the vehicle and the motor "
            f"mapping, or pass --allow-ground to replay anyway"
        )
    return ReplayResult(
        log=log,
        time_s=np.array([r[0] for r in rows]),
        flying=np.array([r[1] for r in rows]),
        effectiveness_hat=np.array([r[2] for r in rows]),
        class_letter=np.array([r[3] for r in rows]),
        yaw_rate_ref_radps=np.array([r[4] for r in rows]),
        recorded_thrust_n=np.array([r[5] for r in rows]),
        nmpc_thrust_n=np.array([r[6] for r in rows]),
        fault_events=tuple(diagnosis.events),
        fit=model_fit(log, vehicle),
    )


def write_outputs(result: ReplayResult, out: Path) -> dict:
    """Write DIR/replay.csv and DIR/replay.png; returns a summary dict."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "replay.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_FIELDS)
        for i in range(len(result.time_s)):
            w.writerow([
                f"{result.time_s[i]:.6f}", int(result.flying[i]), *(f"{v:.5f}" for v in result.effectiveness_hat[i]),
                result.class_letter[i], f"{result.yaw_rate_ref_radps[i]:.5f}",
                *(f"{v:.4f}" for v in result.recorded_thrust_n[i]), *(f"{v:.4f}" for v in result.nmpc_thrust_n[i]),
            ])
    _plot(result, out / "replay.png")
    flying = result.flying
    fit = result.fit
    return {
        "log": str(result.log.path),
        "airframe": result.log.airframe or "not logged",
        "sources": result.log.sources,
        "motor_map": result.log.motor_map,
        "fallbacks": list(result.log.parameter_defaults),
        "dropped": result.log.dropped,
        "samples": int(len(result.time_s)),
        "samples_flying": int(np.sum(flying)),
        "duration_s": float(result.time_s[-1] - result.time_s[0]),
        "flying_s": float(np.sum(np.diff(result.time_s)[flying[1:]])) if len(flying) > 1 else 0.0,
        "model_fit": {
            "samples": fit.samples,
            "thrust_per_mass_vs_log": round(fit.thrust_to_mass_ratio, 3),
            "residual_vs_best_fit": {k: round(v, 2) for k, v in fit.residual_ratio.items()},
            "relative_residual": {k: round(v, 3) for k, v in fit.relative_residual.items()},
            "not_resolved_by_the_log": fit.unresolved(),
        },
        "warnings": _warnings(result),
        "final_effectiveness": [round(float(v), 3) for v in result.effectiveness_hat[-1]],
        "classes": {c: int(np.sum(result.class_letter == c)) for c in "abcd"},
        "fault_events": [
            (round(float(e.time_s - result.time_s[0]), 3), e.rotor, round(e.effectiveness, 3)) for e in result.fault_events
        ],
    }


def _warnings(result: ReplayResult) -> list[str]:
    fit = result.fit
    if not np.any(result.flying):
        return ["the vehicle never counts as airborne: no m_hat was estimated (--allow-ground)"]
    if fit.samples == 0:
        return ["too little steady flight to check the vehicle against the log"]
    why = fit.mismatch()
    if why:
        return ["the vehicle is not the one that flew: " + "; ".join(why) + "; identify it: python -m companion identify"]
    return []


def _plot(result: ReplayResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.time_s - result.time_s[0]
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for i in range(4):
        axes[0].plot(t, result.effectiveness_hat[:, i], label=f"m̂{i + 1}")
    axes[0].set_ylabel("effectiveness m̂")
    codes = np.array(["abcd".index(c) for c in result.class_letter])
    axes[1].plot(t, codes, drawstyle="steps-post")
    axes[1].set_yticks(range(4), ["(a)", "(b)", "(c)", "(d)"])
    axes[1].set_ylabel("equilibrium class")
    for i in range(4):
        line = axes[2].plot(t, result.recorded_thrust_n[:, i], label=f"recorded u{i + 1}")[0]
        if np.any(np.isfinite(result.nmpc_thrust_n[:, i])):
            axes[2].plot(t, result.nmpc_thrust_n[:, i], ls="--", color=line.get_color(), label=f"NMPC u{i + 1}")
    axes[2].set_ylabel("thrust (N)")
    axes[2].set_xlabel("time since first sample (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=4, fontsize=8)
    axes[2].legend(ncol=4, fontsize=7)
    fig.suptitle(f"replay of {result.log.path.name}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
