"""The typed samples both sides of the link meet in, in the paper's frames.

The companion's controller is told only these each cycle. :mod:`firmware_bridge.telemetry`
decodes MAVLink into them (converting NED/FRD), the simulator produces them from its
plant, and replay reads them from logs (:mod:`firmware_bridge.logs`). They live here, in
the bridge, so that the companion and the simulator depend on the bridge and never the
other way round.

Frames: inertial x north, y west, z up (NED rotated by 180 degrees about north);
body x forward, y left, z up (FRD rotated by 180 degrees about forward). Quaternions are
scalar first and rotate body vectors into the inertial frame.

The samples are NamedTuples rather than frozen dataclasses: as immutable, and three or more are
built every control cycle, where a frozen dataclass's ``__init__`` (a ``object.__setattr__`` per
field) costs four times a NamedTuple's.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["ImuSample", "AttitudeSample", "PositionSample", "MeasurementError", "all_finite", "check_finite", "clip", "finite_floats",
           "float_list", "require_finite"]


class MeasurementError(ValueError):
    """A measurement is non-finite or malformed; the message names the field."""


def check_finite(name: str, value) -> np.ndarray:
    """``value`` as a float array; raises MeasurementError naming ``name`` if it is not finite."""
    arr = np.asarray(value, dtype=float)
    if not np.isfinite(arr).all():
        raise MeasurementError(f"{name} is not finite: {arr.tolist()}")
    return arr


def float_list(value) -> list[float]:
    """A sample's vector as Python floats: the checks' arithmetic on 3- and 4-vectors is cheaper in plain floats
    than in numpy, whose per-call overhead is most of the cost at that size."""
    return value.tolist() if isinstance(value, np.ndarray) else [float(v) for v in value]


def clip(x: float, lo: float, hi: float) -> float:
    """x within [lo, hi] as np.clip gives it (a bound where x equals it), for plain floats."""
    x = x if x > lo else lo
    return x if x < hi else hi


def all_finite(values) -> bool:
    """Whether every number of ``values`` (a sequence) is finite: ``all(map(math.isfinite, values))``, at half its cost
    for a cycle's vectors. A finite sum means every term is finite (a NaN or an infinity makes the sum NaN or
    infinite); only a sum that is not (a term that is not finite, or finite terms whose sum overflows) is checked
    term by term."""
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


def finite_floats(name: str, value) -> list[float]:
    """:func:`check_finite` as Python floats (:func:`float_list`)."""
    values = float_list(value)
    if not all_finite(values):
        raise MeasurementError(f"{name} is not finite: {values}")
    return values


def require_finite(*named) -> None:
    """Raise MeasurementError naming the first of the ``(name, value)`` pairs whose value is not finite: the message
    of a check that, for speed, looked at all of them at once (:func:`all_finite`) and failed."""
    for name, value in named:
        finite_floats(name, value)


class ImuSample(NamedTuple):
    """One IMU reading: specific force (m/s^2, body; +g on z at rest) and body rates (rad/s)."""

    time_s: float
    specific_force_mps2: np.ndarray
    rate_radps: np.ndarray


class AttitudeSample(NamedTuple):
    """Attitude estimate: unit quaternion body to inertial, and body rates (rad/s)."""

    time_s: float
    quaternion: np.ndarray
    rate_radps: np.ndarray


class PositionSample(NamedTuple):
    """Position (m) and velocity (m/s) estimate, inertial frame, z up."""

    time_s: float
    position_m: np.ndarray
    velocity_mps: np.ndarray
