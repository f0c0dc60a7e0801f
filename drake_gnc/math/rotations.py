"""Rotations, compiled by numba: quaternions (w, x, y, z) of R (body to map), rotation
matrices, and TRIAD's frame from two directions.

The one place the package turns a quaternion into a matrix or rotates a vector with one; the
controller, the sensors, the estimator, perception, the air and the log decoder all call
these (Drake's `RotationMatrix` and `Quaternion` are used where a single value is built
outside compiled code).
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

from drake_gnc.math.vec3 import as_vec3, dot

njit = functools.partial(numba.njit, cache=True)


@njit
def rotate_to_body(q, v):
    """R(q)^T v (a Vec3) for a unit quaternion q = (w, x, y, z) of R (body to map): with
    u = -(x, y, z) and t = 2 u x v, it is v + w t + u x t."""
    u, v = -as_vec3(q[1:4]), as_vec3(v)
    t = 2.0 * np.cross(u, v)
    return v + q[0] * t + np.cross(u, t)


@njit
def quaternion_times_rotation(q, w):
    """q * Exp(w) for a rotation vector w (rad, body frame), normalised: a body-frame
    rotation applied to the attitude (the estimator's and the Mahony filter's integration)."""
    angle = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if angle < 1e-15:
        return q
    k = math.sin(0.5 * angle) / angle
    a, b, c, d = math.cos(0.5 * angle), w[0] * k, w[1] * k, w[2] * k
    x0, x1, x2, x3 = q[0], q[1], q[2], q[3]
    out = np.array(
        [
            x0 * a - x1 * b - x2 * c - x3 * d,
            x0 * b + x1 * a + x2 * d - x3 * c,
            x0 * c - x1 * d + x2 * a + x3 * b,
            x0 * d + x1 * c - x2 * b + x3 * a,
        ]
    )
    return out / math.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2 + out[3] ** 2)


@njit
def skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


@njit
def rotation(q):
    """R (body to map) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@njit
def rotations(quats):
    """R (K, 3, 3) of unit quaternions (K, 4), `rotation` of each (a flight log's samples)."""
    out = np.empty((len(quats), 3, 3))
    for k in range(len(quats)):
        out[k] = rotation(quats[k])
    return out


@njit
def quaternion_of(R):
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0.0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = np.array(
            [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
        )
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array(
            [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
        )
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array(
            [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
        )
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array(
            [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
        )
    return q / math.sqrt(dot(q, q))


@njit
def rotate_to_map(q, v):
    """R(q) v (a Vec3) for a unit quaternion q = (w, x, y, z) of R (body to map)."""
    u, v = as_vec3(q[1:4]), as_vec3(v)
    t = 2.0 * np.cross(u, v)
    return v + q[0] * t + np.cross(u, t)


@njit
def triad(v1, v2):
    """Orthonormal frame (rows t1, t2, t3) from two non-collinear vectors, t1 along v1."""
    v1, v2 = as_vec3(v1), as_vec3(v2)
    t1 = v1 / math.sqrt(dot(v1, v1))
    c = np.cross(v1, v2)
    t2 = c / math.sqrt(dot(c, c))
    T = np.empty((3, 3))
    T[0], T[1], T[2] = t1, t2, np.cross(t1, t2)
    return T
