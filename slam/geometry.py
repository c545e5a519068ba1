"""SE(2) helpers on plain arrays and conversions to and from gtsam.

A 2D pose is a float64 array ``(x, y, theta)`` [m, m, rad], the same order as
GTSAM's Pose2 tangent space, so covariances need no reordering.
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def wrap_angle(theta: ArrayLike) -> Array:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(theta, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def pose(x: float, y: float, theta: float) -> Array:
    return np.array([x, y, float(wrap_angle(theta))], dtype=np.float64)


def rotation(theta: float) -> Array:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def compose(a: ArrayLike, b: ArrayLike) -> Array:
    """a (+) b: the pose b, given in frame a, expressed in a's parent frame."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array(
        [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], float(wrap_angle(a[2] + b[2]))]
    )


def inverse(a: ArrayLike) -> Array:
    """(-)a."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], float(wrap_angle(-a[2]))])


def between(a: ArrayLike, b: ArrayLike) -> Array:
    """(-)a (+) b: the pose b expressed in frame a (tail-to-tail, seed 003 eq. 18)."""
    return compose(inverse(a), b)


def between_jacobians(a: ArrayLike, b: ArrayLike) -> tuple[Array, Array]:
    """Jacobians of between(a, b) w.r.t. a and b, in the plain (x, y, theta) parameters.

    seed 003 eqs. (19)-(21): the Jacobian of the tail-to-tail transformation is
    [J1(+) J(-), J2(+)], which for SE(2) in parameter form reduces to these.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[2]), np.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    J_a = np.array(
        [
            [-c, -s, -s * dx + c * dy],
            [s, -c, -c * dx - s * dy],
            [0.0, 0.0, -1.0],
        ]
    )
    J_b = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return J_a, J_b


def transform_points(T: ArrayLike, points: NDArray[np.float64]) -> Array:
    """T (+) p for each row of points (N, 2) [m]."""
    T = np.asarray(T, dtype=np.float64)
    c, s = np.cos(T[2]), np.sin(T[2])
    x, y = points[:, 0], points[:, 1]
    return np.column_stack((c * x - s * y + T[0], s * x + c * y + T[1]))


def to_gtsam(p: ArrayLike) -> gtsam.Pose2:
    p = np.asarray(p, dtype=np.float64)
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def from_gtsam(p: gtsam.Pose2) -> Array:
    return np.array([p.x(), p.y(), p.theta()], dtype=np.float64)


def yaw_to_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation about z."""
    return 0.0, 0.0, float(np.sin(theta / 2.0)), float(np.cos(theta / 2.0))


def quaternion_to_yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    return float(np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)))
