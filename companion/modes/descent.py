"""The emergency descent: no hover for m_hat, but a descending equilibrium (classes c and d).

The NMPC gets a vertical reference that descends at the table's constant acceleration a from the
vertical state measured in the cycle (z(tau) = z + v_z tau - a tau^2 / 2, v_z(tau) = v_z - a tau at
the stages tau = i T / N; the horizontal position held at the target, velocity 0), per stage over the
horizon, so position and velocity references agree along it. It is the gentlest descent from where
the vehicle is: no vehicle can descend slower, so a reference it had fallen behind (after the
diagnosis delay, say) could never be caught up with. a follows the table's answer for the current
m_hat (piecewise constant per cycle).

It starts once the table has answered with a descent of its own for :data:`DESCENT_CONFIRM_S`,
m_hat near the grid, while the vehicle is seen sinking (:data:`DESCENT_SINK_MPS`), and is latched:
it ends only when the table has had a hover again for :data:`DESCENT_END_S` (the vehicle then holds
where it is) or on engagement. The degraded mode's reference (and the records') is the descent flown
from its start, leading the vehicle by at most :data:`DESCENT_LEAD_M`, :data:`DESCENT_LEAD_MPS`.

Frames: inertial z up; SI units.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .. import model
from ..equilibrium import Reference
from ..nmpc import NmpcParameters

__all__ = [
    "DESCENT_CONFIRM_S", "DESCENT_END_S", "DESCENT_LEAD_M", "DESCENT_LEAD_MPS", "DESCENT_SINK_MPS",
    "Descent", "DescentStep", "EmergencyDescent", "flies_descent",
]

log = logging.getLogger(__name__)

#: an emergency descent starts when the table has answered with one for this long (s), as a fault
#: is confirmed (diagnosis ``fault_confirm_s``): one noisy m_hat near a hover/descent boundary
#: must not land the vehicle
DESCENT_CONFIRM_S = 0.05
#: an emergency descent starts only while the vehicle is seen sinking faster than this (m/s): the
#: faults that need one make it sink at once (0.12-0.46 m/s when the descents measured started);
#: a wrong diagnosis of a vehicle that holds its height (commands lost on the way up, say) does not
DESCENT_SINK_MPS = 0.1
#: an emergency descent ends when the table has had a hover for m_hat this long (s)
DESCENT_END_S = 0.5
#: the descent reference of the degraded mode leads the vehicle by at most this much (m, m/s)
DESCENT_LEAD_M = 0.02
DESCENT_LEAD_MPS = 0.1


def flies_descent(ref: Reference) -> bool:
    """A descending equilibrium of its own (source 'none' borrows one where none exists)."""
    return ref.descent_mps2 > 0.0 and ref.source != "none"


@dataclass
class Descent:
    """The emergency descent being flown (inertial z up, SI units).

    ``start_*`` is the state measured when it started; ``z_m``, ``vz_mps`` the degraded mode's
    vertical reference now (the descent flown from the start, at most DESCENT_LEAD_M and
    DESCENT_LEAD_MPS ahead of the vehicle), descending at ``acceleration_mps2`` (the table's a
    for the current m_hat).
    """

    start_time_s: float
    start_position_m: tuple[float, float, float]
    start_velocity_mps: tuple[float, float, float]
    start_acceleration_mps2: float
    hold_xy_m: tuple[float, float]
    time_s: float
    z_m: float
    vz_mps: float
    acceleration_mps2: float
    hover_since_s: float | None = None

    def as_dict(self) -> dict:
        """JSON-ready figures for metrics and summaries."""
        return {
            "start_time_s": self.start_time_s,
            "start_position_m": list(self.start_position_m),
            "start_velocity_mps": list(self.start_velocity_mps),
            "start_acceleration_mps2": self.start_acceleration_mps2,
            "acceleration_mps2": self.acceleration_mps2,
        }


class DescentStep(NamedTuple):
    """One cycle of the descent: the NMPC's parameters (position and velocity references: the degraded
    mode's) and its per-stage (N+1, 6) position/velocity reference; ``trajectory`` None once it has
    ended (``ended``: in this cycle; the vehicle then holds where it is). A NamedTuple: one is built
    every cycle of a descent (:mod:`companion.controller` says why)."""

    params: NmpcParameters
    trajectory: np.ndarray | None
    ended: bool = False


class EmergencyDescent:
    """The descent's state machine.

    Args:
        stages: the NMPC's stage times as fractions of its horizon (N+1, 0..1).

    Attributes:
        descent: the one being flown (None: none).
        descents: every descent started since engagement (the first for metrics).
    """

    def __init__(self, stages: np.ndarray):
        self._stages = stages
        self.descent: Descent | None = None
        self.descents: list[Descent] = []
        self._since_s: float | None = None  # the table has answered with a descent since

    def reset(self) -> None:
        """On engagement: none flown."""
        self.descent = None
        self.descents = []
        self._since_s = None

    def confirmed(self, t_s: float, x, ref: Reference, in_grid: bool) -> bool:
        """True once the table has answered with a descent of its own for DESCENT_CONFIRM_S without a
        break, m_hat near the grid (``in_grid``: a diagnosis far outside it is no diagnosis to land on),
        and the vehicle is seen sinking (vertical speed below -DESCENT_SINK_MPS)."""
        if not (flies_descent(ref) and in_grid):
            self._since_s = None
            return False
        if self._since_s is None:
            self._since_s = t_s
        return t_s - self._since_s >= DESCENT_CONFIRM_S and x[model.VELOCITY][2] < -DESCENT_SINK_MPS

    def step(self, t_s: float, x: np.ndarray, params: NmpcParameters, ref: Reference, in_grid: bool,
             hold_position_m, horizon_s: float) -> DescentStep:
        """Start (holding ``hold_position_m``'s horizontal position), continue or end the descent for the
        table's answer ``ref``, the measured state ``x`` and the NMPC's horizon now (s)."""
        d = self.descent
        if d is None:  # starts: from the measured state
            a = ref.descent_mps2
            position, velocity = tuple(float(v) for v in x[model.POSITION]), tuple(float(v) for v in x[model.VELOCITY])
            d = self.descent = Descent(t_s, position, velocity, a, (hold_position_m[0], hold_position_m[1]), t_s,
                                       position[2], velocity[2], a)
            self.descents.append(d)
            log.warning("t=%.3f s: EMERGENCY DESCENT: no hover for m_hat %s; descending at %.2f m/s^2",
                        t_s, np.round(params.effectiveness, 3).tolist(), a)
        else:
            dt = t_s - d.time_s
            if dt > 0.0:  # the descent flown from the start moves on at the acceleration held since the last cycle
                d.z_m += d.vz_mps * dt - 0.5 * d.acceleration_mps2 * dt * dt
                d.vz_mps -= d.acceleration_mps2 * dt
                d.time_s = t_s
            if flies_descent(ref) or ref.source == "none":  # 'none': the motors are cut (companion.modes.motor_cut)
                if ref.source != "none" and in_grid:  # a wild m_hat keeps the last a
                    d.acceleration_mps2 = ref.descent_mps2
                d.hover_since_s = None
            elif d.hover_since_s is None:
                d.hover_since_s = t_s
            elif t_s - d.hover_since_s >= DESCENT_END_S:  # a hover again
                log.warning("t=%.3f s: emergency descent ended: the table has a hover for m_hat again", t_s)
                self.descent = None
                return DescentStep(params, None, ended=True)
        a = d.acceleration_mps2
        # the NMPC's reference is the gentlest descent from the measured vertical state: the vehicle
        # cannot descend slower than at a, so a reference it has fallen behind could never be caught
        # up with (the NMPC would saturate and lose its solution), and one it is ahead of would pull
        # it down faster
        z, vz = float(x[model.POSITION.start + 2]), float(x[model.VELOCITY.start + 2])  # no views of x for two numbers
        tau = horizon_s * self._stages
        trajectory = np.zeros((tau.size, 6))
        trajectory[:, 0:2] = d.hold_xy_m
        trajectory[:, 2] = z + vz * tau - 0.5 * a * tau * tau
        trajectory[:, 5] = vz - a * tau
        # the degraded mode's LQR (and the records) get the descent flown from the start, at most
        # DESCENT_LEAD_M and DESCENT_LEAD_MPS above and slower than the vehicle: a bounded request to
        # slow down when the vehicle falls faster than the equilibrium
        d.z_m = min(d.z_m, z + DESCENT_LEAD_M)
        d.vz_mps = min(d.vz_mps, vz + DESCENT_LEAD_MPS)
        params = params.replace(position_ref_m=(d.hold_xy_m[0], d.hold_xy_m[1], d.z_m), velocity_ref_mps=(0.0, 0.0, d.vz_mps))
        return DescentStep(params, trajectory)
