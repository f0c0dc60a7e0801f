"""Sensors (paper Sec. 3.4): the IMU's vector measurements and gyro.

`imu_measurement` is the math (numba-compiled: it runs at every control tick); `Imu` its
Drake wrapper. Noise comes from a Drake `RandomSource` (N(0, 1), held for one sample period)
scaled here, so a seed fixes the flight.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
from pydrake.systems.framework import LeafSystem

from drake_gnc.interrupts import deferred_sigint
from drake_gnc.signals import IMU, PLANT_STATE

njit = functools.partial(numba.njit, cache=True)


@njit
def rotate_to_body(q, v):
    """R(q)^T v for a unit quaternion q = (w, x, y, z) of R (body to map): with u = -(x, y, z)
    and t = 2 u x v, it is v + w t + u x t."""
    u = -q[1:4]
    t = 2.0 * np.cross(u, v)
    return v + q[0] * t + np.cross(u, t)


@njit
def imu_measurement(state, r1, r2, sigma_vector, sigma_gyro, noise):
    """v_i = R^T r_i + noise (Eq. 28's b_i, measured as they come [raw-vectors]) and
    Omega = R^T omega_W + noise, from the plant state (signals.PLANT_STATE) and N(0, 1)
    samples (9). Returns signals.IMU: v1, v2 (body frame, unitless), gyro (rad/s, body)."""
    q = state[PLANT_STATE.quaternion]
    out = np.empty(IMU.size)
    out[IMU.v1] = rotate_to_body(q, r1) + sigma_vector * noise[IMU.v1]
    out[IMU.v2] = rotate_to_body(q, r2) + sigma_vector * noise[IMU.v2]
    omega = state[PLANT_STATE.angular_velocity_world]
    out[IMU.gyro] = rotate_to_body(q, omega) + sigma_gyro * noise[IMU.gyro]
    return out


class Imu(LeafSystem):
    """Noisy IMU vector measurements, sampled on the controller's clock and held (ZOH).

    Input `plant_state` (signals.PLANT_STATE). Input `noise` (9): N(0, 1) samples held per
    period. Output `measurement` (signals.IMU): v1 = R^T r_1 (r_1 "up"), v2 = R^T r_2 (the
    magnetic direction), both unitless body-frame vectors, and the gyro (rad/s, body frame),
    as sampled at the last tick (at t = 0, at initialisation). The output is the held sample
    (a C++ state port): a controller ticking at the same instants reads the previous tick's
    sample, one period of latency as on a flight controller's sensor bus. `period_s`
    defaults to 1 / sensors.rate_hz."""

    def __init__(self, sensors, period_s=None):
        super().__init__()
        self.set_name("imu")
        self._r1 = np.array(sensors.gravity_direction) / np.linalg.norm(sensors.gravity_direction)
        self._r2 = np.array(sensors.magnetic_direction) / np.linalg.norm(sensors.magnetic_direction)
        self._sigma_vector = math.sqrt(sensors.vector_noise_variance)
        self._sigma_gyro = math.sqrt(sensors.gyro_noise_variance)
        self.period_s = 1.0 / sensors.rate_hz if period_s is None else period_s
        self._state = self.DeclareVectorInputPort("plant_state", PLANT_STATE.size)
        self._noise = self.DeclareVectorInputPort("noise", IMU.size)
        x0 = np.zeros(IMU.size)
        x0[IMU.v1], x0[IMU.v2] = self._r1, self._r2  # level, until initialisation samples it
        self._xd = self.DeclareDiscreteState(x0)
        self.DeclareInitializationDiscreteUpdateEvent(self._sample)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period_s, 0.0, self._sample)
        self.DeclareStateOutputPort("measurement", self._xd)
        # Compiled (or loaded from numba's cache) now, not inside the first timed tick.
        with deferred_sigint():  # Ctrl-C inside numba's compiler would break the compile
            imu_measurement(np.eye(1, PLANT_STATE.size)[0], self._r1, self._r2, 0.0, 0.0, x0)

    def _sample(self, context, discrete_state):
        discrete_state.get_mutable_vector(self._xd).SetFromVector(
            imu_measurement(
                self._state.Eval(context),
                self._r1,
                self._r2,
                self._sigma_vector,
                self._sigma_gyro,
                self._noise.Eval(context),
            )
        )
