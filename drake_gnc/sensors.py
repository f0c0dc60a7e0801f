"""Sensors (paper Sec. 3.4): the IMU's vector measurements and gyro.

`imu_measurement` is the math (numba-compiled: it runs at every control tick); `Imu` its
Drake wrapper. Its noise is `gaussian_noise`, a pure function of the flight's seed and the
tick: a seed fixes the flight, and a copied Context goes on with the same noise.

Why not Drake's `RandomSource`: it keeps its generator in abstract state, so every tick it
adds an unrestricted update, a copy of the whole diagram's state and the invalidation of
every cache: 5-10 us of a 50 us tick, measured.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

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


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@njit
def _mix64(z):
    """The splitmix64 finaliser: a bijection of 64-bit words that spreads every input bit."""
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit
def gaussian_noise(seed, counter, n):
    """n independent N(0, 1) samples, a pure function of (seed, counter) (both integers >= 0):
    counter-based, each pair from two 64-bit hashes of (seed, counter, pair) by Box-Muller."""
    out = np.empty(n)
    key = _mix64(np.uint64(seed) * _GOLDEN + np.uint64(1))
    base = _mix64(key ^ (np.uint64(counter) * _GOLDEN))
    for i in range(0, n, 2):
        h1 = _mix64(base + np.uint64(2 * i + 1) * _GOLDEN)
        h2 = _mix64(base + np.uint64(2 * i + 2) * _GOLDEN)
        u1 = (float(h1 >> np.uint64(11)) + 1.0) * 2.0**-53  # (0, 1]
        u2 = float(h2 >> np.uint64(11)) * 2.0**-53  # [0, 1)
        r = math.sqrt(-2.0 * math.log(u1))
        out[i] = r * math.cos(2.0 * math.pi * u2)
        if i + 1 < n:
            out[i + 1] = r * math.sin(2.0 * math.pi * u2)
    return out


@njit
def imu_sample(state, r1, r2, sigma_vector, sigma_gyro, seed, tick):
    """The IMU's sample at control tick `tick` of the flight seeded `seed`."""
    return imu_measurement(
        state, r1, r2, sigma_vector, sigma_gyro, gaussian_noise(seed, tick, IMU.size)
    )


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

    Input `plant_state` (signals.PLANT_STATE). Parameter: the noise's seed (`set_seed`, a
    whole number). Output `measurement` (signals.IMU): v1 = R^T r_1 (r_1 "up"), v2 = R^T r_2 (the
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
        self._seed = self.DeclareNumericParameter(BasicVector([0.0]))
        x0 = np.zeros(IMU.size)
        x0[IMU.v1], x0[IMU.v2] = self._r1, self._r2  # level, until initialisation samples it
        self._xd = self.DeclareDiscreteState(x0)
        self.DeclareInitializationDiscreteUpdateEvent(self._sample)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period_s, 0.0, self._sample)
        self.DeclareStateOutputPort("measurement", self._xd)
        # Compiled (or loaded from numba's cache) now, not inside the first timed tick.
        with deferred_sigint():  # Ctrl-C inside numba's compiler would break the compile
            imu_sample(np.eye(1, PLANT_STATE.size)[0], self._r1, self._r2, 0.0, 0.0, 0, 0)

    def set_seed(self, context, seed):
        """Seed the noise of the simulation whose (root) context this is."""
        mine = self.GetMyMutableContextFromRoot(context)
        mine.get_mutable_numeric_parameter(self._seed).SetAtIndex(0, float(int(seed)))

    def _sample(self, context, discrete_state):
        discrete_state.get_mutable_vector(self._xd).SetFromVector(
            imu_sample(
                self._state.Eval(context),
                self._r1,
                self._r2,
                self._sigma_vector,
                self._sigma_gyro,
                int(context.get_numeric_parameter(self._seed).GetAtIndex(0)),
                round(context.get_time() / self.period_s),
            )
        )
