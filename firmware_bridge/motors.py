"""Per-motor thrust (N) <-> normalised motor command c in [0, 1], and the actuator message.

The contract's thrust model (PX4's THR_MDL_FAC convention) for motor i:

    f_i = u_max * ((1 - F) * c_i + F * c_i**2),     F = THR_MDL_FAC

u_max and F are the vehicle's ``thrust_max_n`` and ``thrust_model_factor``; the caller
builds the :class:`ThrustModel` from them (the bridge knows no vehicle configuration).

It is monotonic on [0, 1] for F in [0, 1], so the inverse is the non-negative root of
F c^2 + (1 - F) c - f / u_max = 0. Motor numbering is PX4 quad-X and equals the paper's
rotor numbering, so index i of a thrust vector is index i of ``controls``.

Commands leaving this module are always finite and inside [0, 1]: thrusts outside
[0, u_max] are clamped; a non-finite thrust raises :class:`MotorCommandError` instead of
being turned into a number (the caller decides what to fly instead).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import contract
from .samples import all_finite

__all__ = [
    "MotorCommandError",
    "ThrustModel",
    "MOTOR_COUNT",
    "actuator_message",
    "decode_actuator_message",
]

MOTOR_COUNT = 4


class MotorCommandError(ValueError):
    """A thrust or command vector is malformed or non-finite."""


@dataclass(frozen=True)
class ThrustModel:
    """f = u_max ((1 - F) c + F c^2) per motor; ``thrust_max_n`` = u_max (N), ``factor`` = F."""

    thrust_max_n: float
    factor: float

    def __post_init__(self):
        if not (math.isfinite(self.thrust_max_n) and self.thrust_max_n > 0):
            raise ValueError(f"thrust_max_n must be finite and > 0, got {self.thrust_max_n}")
        if not 0.0 <= self.factor <= 1.0:
            raise ValueError(f"thrust model factor must be in [0, 1] (PX4 THR_MDL_FAC), got {self.factor}")

    def thrust_n(self, command) -> np.ndarray:
        """Thrust (N) of each motor for normalised commands (clamped to [0, 1] first)."""
        c = _vector("command", command)
        c = np.clip(c, 0.0, 1.0)
        return self.thrust_max_n * ((1.0 - self.factor) * c + self.factor * c * c)

    def command(self, thrust_n) -> np.ndarray:
        """Normalised command in [0, 1] of each motor for the thrusts ``thrust_n`` (N)."""
        # plain float arithmetic on the four motors (the same operations as numpy's, element by element):
        # numpy's per-call overhead on a 4-vector is most of the cost of a cycle's command otherwise
        # (the clips to [0, 1] written out as clip() computes them: a call per clip costs more than the root)
        F, u_max = self.factor, self.thrust_max_n
        b = 1.0 - F
        linear = F < 1e-9
        out = []
        for f in _floats("thrust_n", thrust_n):
            ratio = f / u_max
            ratio = ratio if ratio > 0.0 else 0.0
            ratio = ratio if ratio < 1.0 else 1.0
            # numerically stable root of F c^2 + b c - ratio = 0 (no cancellation near ratio = 0)
            c = ratio if linear else 2.0 * ratio / (b + math.sqrt(b * b + 4.0 * F * ratio))
            c = c if c > 0.0 else 0.0
            out.append(c if c < 1.0 else 1.0)
        return np.array(out)


def _vector(name, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (MOTOR_COUNT,):
        raise MotorCommandError(f"{name} must have {MOTOR_COUNT} elements (PX4 motors 1..4), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MotorCommandError(f"{name} is not finite: {arr.tolist()}")
    return arr


def _floats(name, value) -> list[float]:
    """:func:`_vector` as Python floats, without numpy calls for a float array of four (the cycle's case)."""
    if not (isinstance(value, np.ndarray) and value.shape == (MOTOR_COUNT,) and value.dtype == np.float64):
        return _vector(name, value).tolist()
    values = value.tolist()
    if not all_finite(values):
        raise MotorCommandError(f"{name} is not finite: {values}")
    return values


def actuator_message(
    command, time_usec: int, target_system: int = contract.AUTOPILOT_SYSTEM_ID, target_component: int = contract.AUTOPILOT_COMPONENT_ID
):
    """SET_ACTUATOR_CONTROL_TARGET carrying motor commands in controls[0..3], zeros in [4..7].

    ``command`` must already be finite and in [0, 1] (as :meth:`ThrustModel.command` returns);
    anything else raises MotorCommandError rather than being sent.
    """
    c = _floats("command", command)  # finite, or MotorCommandError
    if not (min(c) >= 0.0 and max(c) <= 1.0):
        raise MotorCommandError(f"command must be in [0, 1], got {c}")
    return mavlink.MAVLink_set_actuator_control_target_message(
        int(time_usec), 0, int(target_system), int(target_component), c + [0.0] * 4
    )


def decode_actuator_message(msg) -> np.ndarray:
    """Motor commands (4, in [0, 1]) from a SET_ACTUATOR_CONTROL_TARGET (group 0).

    Raises MotorCommandError naming the field for a wrong group or a non-finite or
    out-of-range control, so the receiver can keep its previous command.
    """
    if msg.get_type() != "SET_ACTUATOR_CONTROL_TARGET":
        raise MotorCommandError(f"expected SET_ACTUATOR_CONTROL_TARGET, got {msg.get_type()}")
    if msg.group_mlx != 0:
        raise MotorCommandError(f"SET_ACTUATOR_CONTROL_TARGET.group_mlx must be 0, got {msg.group_mlx}")
    c = np.asarray(msg.controls[:MOTOR_COUNT], dtype=float)
    for i, v in enumerate(c):
        if not math.isfinite(v):
            raise MotorCommandError(f"SET_ACTUATOR_CONTROL_TARGET.controls[{i}] is not finite: {v}")
        if not -1e-6 <= v <= 1.0 + 1e-6:
            raise MotorCommandError(f"SET_ACTUATOR_CONTROL_TARGET.controls[{i}] must be in [0, 1], got {v}")
    return np.clip(c, 0.0, 1.0)
