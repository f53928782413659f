"""Figures of merit of a run (Sec. IV-B, Table IV): tracking, rate limits, yaw, diagnosis.

All figures are computed from the true plant state, never from what the controller
believed. Fault segments run from one fault time to the next (or the end).
"""

from __future__ import annotations

import numpy as np

from companion import model
from companion.equilibrium import solve_equilibrium

from .runner import Run

__all__ = ["run_metrics", "STEADY_WINDOW_S", "DIAGNOSIS_TOLERANCE"]

STEADY_WINDOW_S = 2.0  # steady state = the last 2 s of a fault segment
DIAGNOSIS_TOLERANCE = 0.05  # |m_hat - m| that counts as diagnosed


def _segments(run: Run):
    """(start, end, effectiveness) of each constant-fault segment after a fault."""
    times = sorted({f.time_s for f in run.scenario.faults})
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
    wmax = run.scenario.vehicle.gyro_limit_radps
    dt = run.scenario.control_period_s
    above = np.any(np.abs(omega) > wmax, axis=1)
    first_fault = min((f.time_s for f in run.scenario.faults), default=np.inf)
    faulty = {f.rotor for f in run.scenario.faults}
    out = {
        "scenario": run.scenario.name,
        "controller": run.variant,
        "duration_s": float(t[-1]),
        "diverged": bool(run.diverged),
        "rmse_m": {axis: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, axis in enumerate("xyz")},
        "max_abs_rate_radps": [float(v) for v in np.max(np.abs(omega), axis=0)],
        "time_above_rate_limit_s": float(np.sum(above) * dt),
        "rate_limit_radps": wmax,
        "solve_time_median_us": float(np.median(run.solve_time_s) * 1e6),
        "solve_time_max_us": float(np.max(run.solve_time_s) * 1e6),
        "thrust_saturated_fraction": float(np.mean(
            (run.thrust_n <= run.scenario.vehicle.thrust_min_n + 1e-9) | (run.thrust_n >= run.scenario.vehicle.thrust_max_n - 1e-9))),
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
        eq = solve_equilibrium(m_true, run.scenario.vehicle)
        mh = run.effectiveness_hat
        ok = np.all(np.abs(mh - m_true) <= DIAGNOSIS_TOLERANCE, axis=1)
        # diagnosed at the first time after which m_hat stays within tolerance until the segment ends
        seg_idx = np.flatnonzero(seg)
        bad = seg_idx[~ok[seg_idx]]
        if len(bad) == 0:
            delay = 0.0
        elif bad[-1] == seg_idx[-1]:
            delay = None
        else:
            delay = float(t[bad[-1] + 1] - start)
        horizontal = err[steady][:, :2]
        centre = horizontal.mean(axis=0)
        out["faults"].append(
            {
                "time_s": float(start),
                "effectiveness": [float(v) for v in m_true],
                "max_position_error_m": float(np.max(np.linalg.norm(err[seg], axis=1))),
                "steady_yaw_rate_radps": float(np.mean(omega[steady, 2])),
                "equilibrium_class": eq.feasibility,
                "equilibrium_yaw_rate_radps": float(eq.rate_radps[2]) if eq.exists else None,
                "equilibrium_tilt_rad": float(np.arccos(np.cos(eq.roll_rad) * np.cos(eq.pitch_rad))) if eq.exists else None,
                "steady_tilt_rad": float(np.mean(np.arccos(np.clip(1 - 2 * np.sum(x[steady][:, 10:12] ** 2, axis=1), -1, 1)))),
                "steady_circle_radius_m": float(np.mean(np.linalg.norm(horizontal - centre, axis=1))),
                "diagnosis_delay_s": delay,
                "diagnosis_steady_error": [float(v) for v in np.mean(mh[steady] - m_true, axis=0)],
                "time_above_rate_limit_s": float(np.sum(above[seg]) * dt),
            }
        )
    return out
