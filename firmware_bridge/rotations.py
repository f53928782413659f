"""Quaternion and ZYX Euler-angle helpers (numpy), scalar-first, body to inertial.

The rotation Q(q) is written once, in :func:`rotation_rows`, in element arithmetic, so that it
serves plain floats, numpy numbers and casadi symbols alike (:func:`rotate`: the bridge's consistency
checks, the model, the plans and the plant's drag); :func:`rotation_matrix` is its numpy matrix. It
lives in the bridge, the lowest layer, so that the bridge and the controller share it.

Euler angles eta = (phi, theta, psi) are ZYX: R = Rz(psi) Ry(theta) Rx(phi), radians,
in the paper's frames (inertial z up, body x forward, y left, z up).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "quaternion_from_euler",
    "euler_from_quaternion",
    "rotation_rows",
    "rotation_matrix",
    "rotate",
    "quaternion_multiply",
    "normalized",
]


def quaternion_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the ZYX Euler angles."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def euler_from_quaternion(q) -> np.ndarray:
    """ZYX Euler angles (roll, pitch, yaw), rad, of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def rotation_rows(q) -> tuple:
    """The rows of Q(q), body to inertial, as three tuples of three scalars, for a quaternion (w, x, y, z)
    of numbers or of casadi symbols (not necessarily of unit norm: the formula assumes it)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def rotation_matrix(q) -> np.ndarray:
    """3x3 matrix Q(q) mapping body-frame vectors to the inertial frame (numpy)."""
    return np.array(rotation_rows(q))


def rotate(q, v) -> list:
    """Q(q) v, the body vector ``v`` (3) in the inertial frame, as a list of three scalars (numbers or
    casadi symbols, as ``q`` and ``v`` are).

    :func:`rotation_rows` times ``v`` written out (the same operations in the same order): it runs on
    every telemetry sample, where building the rows costs more than the products."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    v0, v1, v2 = v[0], v[1], v[2]
    return [
        (1 - 2 * (y * y + z * z)) * v0 + 2 * (x * y - w * z) * v1 + 2 * (x * z + w * y) * v2,
        2 * (x * y + w * z) * v0 + (1 - 2 * (x * x + z * z)) * v1 + 2 * (y * z - w * x) * v2,
        2 * (x * z - w * y) * v0 + 2 * (y * z + w * x) * v1 + (1 - 2 * (x * x + y * y)) * v2,
    ]


def quaternion_multiply(a, b) -> np.ndarray:
    """Hamilton product a * b (both scalar first)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def normalized(q) -> np.ndarray:
    """q / |q|; raises ValueError for a zero or non-finite quaternion."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"cannot normalise quaternion {q}")
    return q / n
