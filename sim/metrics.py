"""Figures of merit of a run (Sec. IV-B, Table IV): tracking, rate limits, yaw, diagnosis.

All figures are computed from the true plant state, never from what the controller
believed. Fault segments run from one fault time to the next (or the end).
"""

from __future__ import annotations

import numpy as np

from companion import model
from companion.equilibrium import solve_descent, solve_equilibrium

from .runner import Run

__all__ = ["run_metrics", "hold_figures", "summary_table", "diagnosis_table", "STEADY_WINDOW_S", "DIAGNOSIS_TOLERANCE"]

STEADY_WINDOW_S = 2.0  # steady state = the last 2 s of a fault segment
DIAGNOSIS_TOLERANCE = 0.05  # |m_hat - m| that counts as diagnosed
DIAGNOSIS_HOLD_S = 0.1  # ... when held for this long


def _segments(run: Run):
    """(start, end, effectiveness) of each constant-fault segment after a fault."""
    times = sorted({f.time_s for f in run.scenario.faults if f.time_s < run.time_s[-1]})  # a diverged run may end first
    ends = times[1:] + [run.time_s[-1]]
    for start, end in zip(times, ends):
        idx = np.searchsorted(run.time_s, start + 1e-9)
        yield start, end, run.effectiveness[min(idx, len(run.time_s) - 1)]


def run_metrics(run: Run) -> dict:
    """A JSON-ready dict of the run's metrics (units in the keys)."""
    t = run.time_s
    x = run.state
    err = x[:, model.POSITION] - run.target_position_m
    omega = x[:, model.RATE]
    vehicle = run.scenario.vehicle
    wmax = vehicle.gyro_limit_radps
    dt = run.scenario.imu_period_s
    above = np.any(np.abs(omega) > wmax, axis=1)
    first_fault = min((f.time_s for f in run.scenario.faults), default=np.inf)
    faulty = {f.rotor for f in run.scenario.faults}
    out = {
        "scenario": run.scenario.name,
        "controller": run.variant,
        "duration_s": float(t[-1]),
        "diverged": bool(run.diverged),
        "touchdown": run.touchdown,
        "descent": _descent_metrics(run),
        "motors_cut_s": run.motors_cut_s,
        "rmse_m": {axis: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, axis in enumerate("xyz")},
        "max_abs_rate_radps": [float(v) for v in np.max(np.abs(omega), axis=0)],
        "time_above_rate_limit_s": float(np.sum(above) * dt),
        "rate_limit_radps": wmax,
        "solve_time_median_us": float(np.median(run.solve_time_s) * 1e6),
        "solve_time_max_us": float(np.max(run.solve_time_s) * 1e6),
        "thrust_saturated_fraction": float(np.mean(
            (run.thrust_n <= vehicle.thrust_min_n + 1e-9) | (run.thrust_n >= vehicle.thrust_max_n - 1e-9))),
        "false_alarms": [
            {"time_s": e.time_s, "rotor": e.rotor, "effectiveness": e.effectiveness}
            for e in run.fault_events
            if e.time_s < first_fault or e.rotor not in faulty
        ],
        "fault_events": [{"time_s": e.time_s, "rotor": e.rotor, "effectiveness": e.effectiveness} for e in run.fault_events],
        "faults": [],
    }
    for start, end, m_true in _segments(run):
        seg = (t >= start) & (t <= end)
        steady = seg & (t >= end - STEADY_WINDOW_S)
        eq = solve_equilibrium(m_true, run.scenario.plant_vehicle)
        mh = run.effectiveness_hat
        ok = np.all(np.abs(mh - m_true) <= DIAGNOSIS_TOLERANCE, axis=1)
        # diagnosed when all four m_hat are within tolerance and stay there for DIAGNOSIS_HOLD_S;
        # with noisy sensors m_hat still wanders afterwards, reported as RMS and time in tolerance
        seg_idx = np.flatnonzero(seg)
        hold = max(1, int(round(DIAGNOSIS_HOLD_S / dt)))
        run_ok = np.convolve(ok[seg_idx].astype(int), np.ones(hold, dtype=int), "valid") == hold
        first = np.flatnonzero(run_ok)
        delay = float(t[seg_idx[first[0]]] - start) if len(first) else None
        after = seg_idx[first[0]:] if len(first) else seg_idx[:0]
        horizontal = err[steady][:, :2]
        centre = horizontal.mean(axis=0)
        steady_tilt_rad = np.arccos(np.clip(1 - 2 * model.tilt_measure(x[steady][:, model.QUATERNION].T), -1, 1))
        out["faults"].append(
            {
                "time_s": float(start),
                "effectiveness": [float(v) for v in m_true],
                "max_position_error_m": float(np.max(np.linalg.norm(err[seg], axis=1))),
                "steady_yaw_rate_radps": float(np.mean(omega[steady, 2])),
                "equilibrium_class": eq.class_letter,
                "equilibrium_yaw_rate_radps": float(eq.rate_radps[2]) if eq.exists else None,
                "equilibrium_tilt_rad": float(np.arccos(np.cos(eq.roll_rad) * np.cos(eq.pitch_rad))) if eq.exists else None,
                "steady_tilt_rad": float(np.mean(steady_tilt_rad)),
                "steady_circle_radius_m": float(np.mean(np.linalg.norm(horizontal - centre, axis=1))),
                "diagnosis_delay_s": delay,
                "diagnosis_in_tolerance_fraction": float(np.mean(ok[after])) if len(after) else 0.0,
                "diagnosis_rms_error": [float(v) for v in np.sqrt(np.mean((mh[steady] - m_true) ** 2, axis=0))],
                "diagnosis_steady_error": [float(v) for v in np.mean(mh[steady] - m_true, axis=0)],
                "time_above_rate_limit_s": float(np.sum(above[seg]) * dt),
            }
        )
    return out


def hold_figures(run: Run) -> dict:
    """How well a fault was held: the bar of the fault envelope.

    ``max_error_m``: the largest distance from the held position after the first fault (the whole run
    without faults); ``rms_last_2s_m``: its RMS over the last :data:`STEADY_WINDOW_S`;
    ``max_rate_radps``: the largest |omega_i| of any body axis (rad/s); ``steady_yaw_rate_radps``:
    the mean omega_3 over the last :data:`STEADY_WINDOW_S`; ``flown``: to the end without diverging.
    """
    t, x = run.time_s, run.state
    error = np.linalg.norm(x[:, model.POSITION] - run.target_position_m, axis=1)
    after = t >= run.scenario.faults[0].time_s if run.scenario.faults else np.ones(len(t), bool)
    last = t >= t[-1] - STEADY_WINDOW_S
    return {
        "flown": bool(not run.diverged and t[-1] >= run.scenario.duration_s - 0.01),
        "max_error_m": float(error[after].max()),
        "rms_last_2s_m": float(np.sqrt(np.mean(error[last] ** 2))),
        "max_rate_radps": float(np.abs(x[:, model.RATE]).max()),
        "steady_yaw_rate_radps": float(x[last, model.RATE][:, 2].mean()),
    }


def _descent_metrics(run: Run) -> dict | None:
    """The emergency descent: when and where it started, the acceleration flown and the true
    fault's descending equilibrium, and (over a ground) its touchdown speed sqrt(2 a h) from the
    height h descended since the descent started, against the touchdown measured."""
    d = run.descent
    if d is None:
        return None
    out = dict(d)
    k = min(int(np.searchsorted(run.time_s, d["start_time_s"])), len(run.time_s) - 1)
    eq = solve_descent(run.effectiveness[k], run.scenario.plant_vehicle)
    a = eq.acceleration_mps2 if eq is not None else None
    out["true_fault_acceleration_mps2"] = a
    ground = run.scenario.ground_z_m
    if ground is not None:
        h = float(d["start_position_m"][2] - ground)
        out["height_descended_m"] = h
        out["equilibrium_touchdown_speed_mps"] = float(np.sqrt(2.0 * a * h)) if a is not None else None
        out["free_fall_touchdown_speed_mps"] = float(np.sqrt(2.0 * run.scenario.vehicle.gravity_mps2 * h))
        if run.touchdown is not None and a is not None:
            out["touchdown_speed_ratio"] = run.touchdown["vertical_speed_mps"] / out["equilibrium_touchdown_speed_mps"]
    return out


def summary_table(all_metrics: list[dict]) -> str:
    """Table IV of the paper (RMSE per axis) plus the rate and yaw figures, one row per controller."""
    lines = [
        f"{'controller':<20} {'RMSE x (mm)':>11} {'RMSE y (mm)':>11} {'RMSE z (mm)':>11} {'max|w| (rad/s)':>14} "
        f"{'t>w_max (s)':>11}  steady yaw rate per fault (rad/s) [equilibrium]"
    ]
    for m in all_metrics:
        yaw = "  ".join(
            f"{f['steady_yaw_rate_radps']:+.3f} [{f['equilibrium_yaw_rate_radps']:+.3f}]"
            if f["equilibrium_yaw_rate_radps"] is not None else f"{f['steady_yaw_rate_radps']:+.3f} [none]"
            for f in m["faults"]
        )
        r = m["rmse_m"]
        lines.append(
            f"{m['controller']:<20} {r['x'] * 1e3:>11.3f} {r['y'] * 1e3:>11.3f} {r['z'] * 1e3:>11.3f} "
            f"{max(m['max_abs_rate_radps']):>14.3f} {m['time_above_rate_limit_s']:>11.3f}  {yaw}"
            + ("  DIVERGED" if m["diverged"] else "")
        )
    return "\n".join(lines)


def diagnosis_table(m: dict) -> str:
    """Diagnosis delay and error, position error, motion flown, per fault."""
    rows = [f"diagnosis ({m['controller']}): false alarms {len(m['false_alarms'])}"]
    for f in m["faults"]:
        eq_tilt = None if f["equilibrium_tilt_rad"] is None else round(f["equilibrium_tilt_rad"], 3)
        delay = "not within ±0.05" if f["diagnosis_delay_s"] is None else f"{f['diagnosis_delay_s']:.3f} s"
        rows.append(
            f"  fault at {f['time_s']:.1f} s -> m = {f['effectiveness']}: diagnosed in {delay}; "
            f"then in tolerance {f['diagnosis_in_tolerance_fraction'] * 100:.1f} % of the time, "
            f"steady RMS error {[round(e, 4) for e in f['diagnosis_rms_error']]}; "
            f"max position error {f['max_position_error_m'] * 1e3:.2f} mm; class {f['equilibrium_class']}; "
            f"tilt {f['steady_tilt_rad']:.3f} rad [eq. {eq_tilt}], "
            f"circle radius {f['steady_circle_radius_m'] * 1e3:.1f} mm"
        )
    return "\n".join(rows)
