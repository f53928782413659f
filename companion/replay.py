"""Replay a recorded flight through the pipeline: diagnosis, equilibrium lookup, optional NMPC.

    python -m companion replay LOG --out DIR [--vehicle VEHICLE.yaml] [--nmpc]

The log (.tlog of the companion or autopilot, or a PX4 .ulg) is read by
:mod:`firmware_bridge.logs` into the same typed samples the companion receives live.
For each IMU sample, as fast as it can:

* the diagnosis estimates m_hat from the IMU and the motor command *recorded in the log*
  (what the rotors were actually told), converted to thrust by the vehicle's thrust model;
* the equilibrium table gives the class and references for m_hat;
* with ``--nmpc`` the compiled NMPC computes the command it would have sent.

Diagnosis runs only while the vehicle flies (every recorded motor thrust at or above
u_min and their sum at least half the weight): on the ground the IMU measures the
ground's reaction, not thrust, and m_hat would be meaningless. Results go
to ``DIR/replay.csv`` and ``DIR/replay.png``.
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
from .equilibrium import load_table
from .ftc import equilibrium_parameters, rate_penalty_gain
from .nmpc import NmpcController

__all__ = ["ReplayResult", "replay", "write_outputs"]

AIRBORNE_THRUST_FRACTION = 0.5  # of the weight: below it the vehicle rests on the ground (or falls)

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


def replay(log_path, vehicle: Vehicle, controller: ControllerSettings | None = None, with_nmpc: bool = False) -> ReplayResult:
    """Run the pipeline over the log at ``log_path`` (see the module docstring)."""
    log = read_log(log_path)
    controller = controller or load_controller()
    thrust_model = ThrustModel(vehicle.thrust_max_n, 0.0 if log.motors_linear_in_thrust else vehicle.thrust_model_factor)
    weight_n = vehicle.mass_kg * vehicle.gravity_mps2
    diagnosis = FaultDiagnosis(vehicle, controller.diagnosis)
    table = load_table(vehicle)
    gain = rate_penalty_gain(controller)
    nmpc = None
    if with_nmpc:
        nmpc = NmpcController.build(vehicle, controller)
    attitude: AttitudeSample | None = None
    position: PositionSample | None = None
    motor: MotorCommandSample | None = None
    rows = []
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
            flying = bool(np.all(thrust >= vehicle.thrust_min_n) and thrust.sum() >= AIRBORNE_THRUST_FRACTION * weight_n)
            if flying and not was_flying:
                diagnosis.reset()
            was_flying = flying
            m_hat = diagnosis.update(sample, thrust) if flying else np.ones(4)
            ref = table.query(m_hat / diagnosis.mass_scale)
            u_nmpc = np.full(4, np.nan)
            if nmpc is not None and flying:
                x = np.concatenate([position.position_m, position.velocity_mps, sample.rate_radps, attitude.quaternion])
                if nmpc.state_size > x.size:  # a lagging vehicle: the logged command stands for the rotor thrust
                    x = np.concatenate([x, thrust])
                params = equilibrium_parameters(
                    m_hat, ref, tuple(position.position_m), (0.0, 0.0, 0.0), gain, diagnosis.mass_kg
                )
                if not engaged:
                    u_nmpc = nmpc.reset(sample.time_s, x, params)
                    engaged = True
                else:
                    u_nmpc = nmpc.update(sample.time_s, x, params)
            rows.append((sample.time_s, flying, m_hat, ref.class_letter, ref.rate_radps[2], thrust, u_nmpc))
    if not rows:
        raise ValueError(f"{log_path}: no IMU sample follows an attitude, a position and a motor command; nothing to replay")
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
    return {
        "log": str(result.log.path),
        "sources": result.log.sources,
        "dropped": result.log.dropped,
        "samples": int(len(result.time_s)),
        "duration_s": float(result.time_s[-1] - result.time_s[0]),
        "flying_s": float(np.sum(np.diff(result.time_s)[flying[1:]])) if len(flying) > 1 else 0.0,
        "final_effectiveness": [round(float(v), 3) for v in result.effectiveness_hat[-1]],
        "classes": {c: int(np.sum(result.class_letter == c)) for c in "abcd"},
        "fault_events": [
            (round(float(e.time_s - result.time_s[0]), 3), e.rotor, round(e.effectiveness, 3)) for e in result.fault_events
        ],
    }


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
