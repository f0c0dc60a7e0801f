"""Sensors (paper Sec. 3.4): the IMU's vector measurements and gyro, position/velocity.

`imu_measurement` is the math; `Imu` its Drake wrapper. Noise comes from a Drake
`RandomSource` (N(0, 1), held for one sample period) scaled here, so a seed fixes the flight.
"""

from __future__ import annotations

import math

import numpy as np


def rotate_to_body(q, v):
    """R(q)^T v for a unit quaternion q = (w, x, y, z) of R (body to map), written out (hot
    path): v + w t + u x t with u = -(x, y, z), t = 2 u x v."""
    w, ux, uy, uz = q[0], -q[1], -q[2], -q[3]
    tx = 2.0 * (uy * v[2] - uz * v[1])
    ty = 2.0 * (uz * v[0] - ux * v[2])
    tz = 2.0 * (ux * v[1] - uy * v[0])
    return (
        v[0] + w * tx + uy * tz - uz * ty,
        v[1] + w * ty + uz * tx - ux * tz,
        v[2] + w * tz + ux * ty - uy * tx,
    )


def imu_measurement(q, omega_world, r1, r2, sigma_vec, sigma_gyro, noise):
    """b_i = R^T r_i + noise (Eq. 28's b_i, ERRATA 19), Omega = R^T omega_W + noise.
    q = (w, x, y, z) of R (body to map). Returns 9 numbers: b_1, b_2, Omega (body frame)."""
    out = [*rotate_to_body(q, r1), *rotate_to_body(q, r2), *rotate_to_body(q, omega_world)]
    for k in range(6):
        out[k] += sigma_vec * noise[k]
    for k in range(6, 9):
        out[k] += sigma_gyro * noise[k]
    return out


def _make_imu():
    from pydrake.systems.framework import LeafSystem

    class _Imu(LeafSystem):
        """Noisy IMU vector measurements, sampled on the IMU's own clock and held (ZOH).

        Input `plant_state` (13): quaternion (w, x, y, z) of body to map, position (m), angular
        velocity in the map frame (rad/s), velocity (m/s). Input `noise` (9): N(0, 1) samples held
        per IMU period. Output `measurement` (9): b_1 = R^T r_1 (r_1 "up"), b_2 = R^T r_2 (magnetic
        direction), both unitless body-frame vectors, and the gyro Omega (rad/s, body frame), as
        sampled at the last tick (at t = 0, at initialisation). The output is the held sample
        (a C++ state port): a controller ticking at the same instants reads the previous tick's
        sample, one period of latency as on a flight controller's sensor bus."""

        def __init__(self, sensors, period_s):
            super().__init__()
            self.set_name("imu")
            self._r1 = tuple(
                np.array(sensors.gravity_direction) / np.linalg.norm(sensors.gravity_direction)
            )
            self._r2 = tuple(
                np.array(sensors.magnetic_direction) / np.linalg.norm(sensors.magnetic_direction)
            )
            self._sv = math.sqrt(sensors.vector_noise_variance)
            self._sg = math.sqrt(sensors.gyro_noise_variance)
            self.period_s = period_s  # the controller's tick (diagram.tick_period)
            self._state = self.DeclareVectorInputPort("plant_state", 13)
            self._noise = self.DeclareVectorInputPort("noise", 9)
            x0 = np.zeros(9)
            x0[0:3], x0[3:6] = self._r1, self._r2  # level, until initialisation samples it
            self._xd = self.DeclareDiscreteState(x0)
            self.DeclareInitializationDiscreteUpdateEvent(self._sample)
            self.DeclarePeriodicDiscreteUpdateEvent(self.period_s, 0.0, self._sample)
            self.DeclareStateOutputPort("measurement", self._xd)

        def _sample(self, context, discrete_state):
            s = self._state.Eval(context).tolist()  # Python floats: faster than numpy scalars
            n = self._noise.Eval(context).tolist()
            discrete_state.get_mutable_vector(self._xd).SetFromVector(
                imu_measurement(
                    (s[0], s[1], s[2], s[3]),
                    (s[7], s[8], s[9]),
                    self._r1,
                    self._r2,
                    self._sv,
                    self._sg,
                    n,
                )
            )

    return _Imu


def Imu(sensors, period_s=None):  # noqa: N802
    """Factory for the Drake system (pydrake imported lazily: the math above needs none);
    `period_s` defaults to 1 / sensors.rate_hz."""
    return _make_imu()(sensors, 1.0 / sensors.rate_hz if period_s is None else period_s)
