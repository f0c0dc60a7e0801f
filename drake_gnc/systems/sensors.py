"""Sensors: the paper's IMU (Sec. 3.4: vector measurements and gyro) and the realistic
navigation sensors (docs/estimator.md [sensors]): accelerometer, gyro with a drifting bias,
magnetometer, GNSS.

`imu_measurement` and `inertial_measurement` are the math (numba-compiled: they run at every
control tick); `Imu`, `InertialSensors` and `Gnss` their Drake wrappers. Their noise is
`gaussian_noise`, a pure function of the flight's seed and the tick (and of the stream: each
sensor has its own): a seed fixes the flight, and a copied Context goes on with the same
noise. The gyro's bias, a random walk, is state in the Context.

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
from drake_gnc.math.rotations import rotate_to_body
from drake_gnc.math.vec3 import as_vec3
from drake_gnc.signals import GNSS_FIX, IMU, INERTIAL, PLANT_STATE

njit = functools.partial(numba.njit, cache=True)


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


# The paper IMU's model: one record (numba reads its fields by name, and one argument costs
# less to pass than four).
IMU_MODEL = np.dtype(
    [
        ("r1", "f8", (3,)),  # map-frame direction of sensor 1 ("up"), unit
        ("r2", "f8", (3,)),  # of sensor 2 (the magnetic field), unit
        ("sigma_vector", "f8"),  # std of each direction's noise, unitless
        ("sigma_gyro", "f8"),  # std of the gyro's noise, rad/s
    ]
)


@njit
def imu_sample(out, state, model, seed, tick):
    """Write into `out` the IMU's sample (signals.IMU) at control tick `tick` of the flight
    seeded `seed`, from the plant state; `model` an IMU_MODEL record array of one."""
    m = model[0]
    noise = gaussian_noise(seed, tick, IMU.size)
    out[:] = imu_measurement(state, m.r1, m.r2, m.sigma_vector, m.sigma_gyro, noise)


@njit
def imu_measurement(state, r1, r2, sigma_vector, sigma_gyro, noise):
    """v_i = R^T r_i + noise (Eq. 28's b_i, measured as they come [raw-vectors]) and
    Omega = R^T omega_W + noise, from the plant state (signals.PLANT_STATE) and N(0, 1)
    samples (9). Returns signals.IMU: v1, v2 (body frame, unitless), gyro (rad/s, body)."""
    q = state[PLANT_STATE.quaternion]
    out = np.empty(IMU.size)
    out[IMU.v1] = rotate_to_body(q, r1) + sigma_vector * as_vec3(noise[IMU.v1])
    out[IMU.v2] = rotate_to_body(q, r2) + sigma_vector * as_vec3(noise[IMU.v2])
    omega = state[PLANT_STATE.angular_velocity_world]
    out[IMU.gyro] = rotate_to_body(q, omega) + sigma_gyro * as_vec3(noise[IMU.gyro])
    return out


class SeededSystem(LeafSystem):
    """A system whose noise is drawn from the simulation's seed: a numeric parameter of its
    Context (per simulation, as Drake's rules ask), set by `set_seed`."""

    def __init__(self):
        super().__init__()
        self._seed = self.DeclareNumericParameter(BasicVector([0.0]))

    def set_seed(self, context, seed):
        """Seed the noise of the simulation whose (root) context this is."""
        mine = self.GetMyMutableContextFromRoot(context)
        mine.get_mutable_numeric_parameter(self._seed).SetAtIndex(0, float(int(seed)))

    def seed(self, context):
        """The seed in this system's own context."""
        return int(context.get_numeric_parameter(self._seed).GetAtIndex(0))


class Imu(SeededSystem):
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
        r1 = np.array(sensors.gravity_direction) / np.linalg.norm(sensors.gravity_direction)
        r2 = np.array(sensors.magnetic_direction) / np.linalg.norm(sensors.magnetic_direction)
        self._model = np.zeros(1, IMU_MODEL)
        m = self._model[0]
        m["r1"], m["r2"] = r1, r2
        m["sigma_vector"] = math.sqrt(sensors.vector_noise_variance)
        m["sigma_gyro"] = math.sqrt(sensors.gyro_noise_variance)
        self.period_s = 1.0 / sensors.rate_hz if period_s is None else period_s
        self._state = self.DeclareVectorInputPort("plant_state", PLANT_STATE.size)
        x0 = np.zeros(IMU.size)
        x0[IMU.v1], x0[IMU.v2] = r1, r2  # level, until initialisation samples it
        self._xd = self.DeclareDiscreteState(x0)
        self.DeclareInitializationDiscreteUpdateEvent(self._sample)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period_s, 0.0, self._sample)
        self.DeclareStateOutputPort("measurement", self._xd)
        # Compiled (or loaded from numba's cache) now, not inside the first timed tick.
        with deferred_sigint():  # Ctrl-C inside numba's compiler would break the compile
            imu_sample(x0.copy(), np.eye(1, PLANT_STATE.size)[0], self._model, 0, 0)

    def _sample(self, context, discrete_state):
        imu_sample(
            discrete_state.get_mutable_value(self._xd),
            self._state.Eval(context),
            self._model,
            self.seed(context),
            round(context.get_time() / self.period_s),
        )


# Independent noise streams of one seed: the counter is tick * _STREAMS + stream.
_STREAMS = 4
_INERTIAL, _GNSS, _START = 0, 1, 2


@njit
def inertial_measurement(state, accel_world, bias, r2, disturbance_world, sigma, noise):
    """[sensors] The realistic IMU's sample: the accelerometer's specific force R^T (a + g e3)
    (m/s^2; `accel_world` is a + g e3, the acceleration less gravity's), the gyro
    R^T omega + b_g (rad/s) and the magnetometer R^T (r_2 + d) (d the local disturbance), each
    with white noise of its std in sigma = (accel, gyro, magnetometer) times N(0, 1) samples
    `noise` (9). Returns signals.INERTIAL."""
    q = state[PLANT_STATE.quaternion]
    out = np.empty(INERTIAL.size)
    out[INERTIAL.accel] = rotate_to_body(q, accel_world) + sigma[0] * as_vec3(noise[0:3])
    omega = state[PLANT_STATE.angular_velocity_world]
    out[INERTIAL.gyro] = rotate_to_body(q, omega) + as_vec3(bias) + sigma[1] * as_vec3(noise[3:6])
    out[INERTIAL.magnetometer] = rotate_to_body(q, r2 + disturbance_world) + sigma[2] * as_vec3(
        noise[6:9]
    )
    return out


@njit
def row_disturbance(distance, origin, resolution, disturbance, reach, x, y):
    """The magnetic disturbance at (x, y): `disturbance` (map frame) at a row, fading as
    exp(-d / reach) with the distance d to the nearest row cell (the grid `distance`, m)."""
    i = min(max(int((y - origin[1]) / resolution), 0), distance.shape[0] - 1)
    j = min(max(int((x - origin[0]) / resolution), 0), distance.shape[1] - 1)
    return disturbance * math.exp(-distance[i, j] / reach)


@njit
def inertial_sample(state, accel, gravity, bias, r2, field, disturbance, sigma, walk, seed,
                    tick, dt):  # fmt: skip
    """The sample at tick `tick` from the plant's state and generalized acceleration `accel`
    (6), and the gyro bias after it (a random walk of `walk` rad/s per sqrt(s)); `field`
    the rows' distance grid (m), `disturbance` = (origin x, y, resolution, the field at a
    row (3), reach)."""
    noise = gaussian_noise(seed, tick * _STREAMS + _INERTIAL, 12)
    p = state[PLANT_STATE.position]
    d = row_disturbance(field, disturbance[0:2], disturbance[2], disturbance[3:6],
                        disturbance[6], p[0], p[1])  # fmt: skip
    a = accel[3:6].copy()
    a[2] += gravity
    out = inertial_measurement(state, a, bias, r2, d, sigma, noise[0:9])
    return out, bias + walk * math.sqrt(dt) * noise[9:12]


class InertialSensors(SeededSystem):
    """The realistic IMU [sensors]: accelerometer, gyro with a bias random walk and
    magnetometer, sampled on the controller's clock and held (ZOH), as `Imu` is.

    Inputs: `plant_state` (signals.PLANT_STATE) and `plant_acceleration` (6: the plant's
    generalized acceleration, angular then translational, map frame, rad/s^2 and m/s^2).
    Output `measurement` (signals.INERTIAL, body frame, a C++ state port). State: that
    sample, and the gyro's bias (`bias`). Parameter: the seed (`set_seed`); the bias before
    the flight is drawn from it (std `gyro_bias_std`)."""

    def __init__(self, sensors, gravity_m_s2, field, period_s):
        super().__init__()
        self.set_name("inertial_sensors")
        self.period_s = period_s
        self._g = gravity_m_s2
        self._r2 = np.array(sensors.magnetic_direction) / np.linalg.norm(sensors.magnetic_direction)
        self._sigma = np.array(
            [
                sensors.accel_noise_std_m_s2,
                sensors.gyro_noise_std_rad_s,
                sensors.magnetometer_noise_std,
            ]
        )
        self._walk = sensors.gyro_bias_walk
        self._bias_std = sensors.gyro_bias_std_rad_s
        grid = field.grid
        self._field = field.row_distance_m()
        self._disturbance = np.array(
            [
                *grid.origin,
                grid.resolution,
                *sensors.magnetic_disturbance,
                sensors.magnetic_disturbance_reach_m,
            ],
            float,
        )
        self._state = self.DeclareVectorInputPort("plant_state", PLANT_STATE.size)
        self._accel = self.DeclareVectorInputPort("plant_acceleration", 6)
        x0 = np.zeros(INERTIAL.size)
        x0[INERTIAL.accel] = (0.0, 0.0, gravity_m_s2)
        x0[INERTIAL.magnetometer] = self._r2
        self._x = self.DeclareDiscreteState(x0)
        self._bias = self.DeclareDiscreteState(3)
        self.DeclareInitializationDiscreteUpdateEvent(self._start)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._sample)
        self.DeclareStateOutputPort("measurement", self._x)
        with deferred_sigint():
            self._call(np.eye(1, PLANT_STATE.size)[0], np.zeros(6), np.zeros(3), 0, 0)

    def bias(self, root_context):
        """The gyro's true bias (rad/s) in a simulation's root context (for the tests)."""
        mine = self.GetMyContextFromRoot(root_context)
        return mine.get_discrete_state(self._bias).get_value()

    def _call(self, state, accel, bias, seed, tick):
        return inertial_sample(state, accel, self._g, bias, self._r2, self._field,
                               self._disturbance, self._sigma, self._walk, seed, tick,
                               self.period_s)  # fmt: skip

    def _start(self, context, discrete_state):
        seed = self.seed(context)
        self._write(context, discrete_state, self._bias_std * gaussian_noise(seed, _START, 3), 0)

    def _sample(self, context, discrete_state):
        # The current bias, as a writeable view (see wind.Aerodynamics._tick).
        bias = discrete_state.get_mutable_value(self._bias)
        self._write(context, discrete_state, bias, round(context.get_time() / self.period_s))

    def _write(self, context, discrete_state, bias, tick):
        seed = self.seed(context)
        out, bias = self._call(self._state.Eval(context), self._accel.Eval(context), bias,
                               seed, tick)  # fmt: skip
        discrete_state.get_mutable_vector(self._x).SetFromVector(out)
        discrete_state.get_mutable_vector(self._bias).SetFromVector(bias)


class Gnss(SeededSystem):
    """A GNSS receiver [sensors]: position and velocity fixes at `gnss_rate`, with white
    noise of `gnss_position_std` and `gnss_velocity_std`, delivered `gnss_latency` after they
    were taken (a whole number of control ticks, less than the fixes' period).

    Input `plant_state` (signals.PLANT_STATE). Output `fix` (signals.GNSS_FIX): the last
    delivered fix; before the flight, one taken at the start (sequence 1). Parameter: the
    seed (`set_seed`)."""

    def __init__(self, sensors, tick_s, fix_ticks, latency_ticks):
        super().__init__()
        self.set_name("gnss")
        self._std = np.array(
            [sensors.gnss_position_std_m] * 3 + [sensors.gnss_velocity_std_m_s] * 3
        )
        self.fix_period_s = fix_ticks * tick_s
        self._state = self.DeclareVectorInputPort("plant_state", PLANT_STATE.size)
        self._fix = self.DeclareDiscreteState(GNSS_FIX.size)
        self._pending = self.DeclareDiscreteState(GNSS_FIX.size)
        self.DeclareInitializationDiscreteUpdateEvent(self._start)
        if latency_ticks == 0:
            self.DeclarePeriodicDiscreteUpdateEvent(self.fix_period_s, 0.0, self._take_and_send)
        else:
            self.DeclarePeriodicDiscreteUpdateEvent(self.fix_period_s, 0.0, self._take)
            self.DeclarePeriodicDiscreteUpdateEvent(
                self.fix_period_s, latency_ticks * tick_s, self._send
            )
        self.DeclareStateOutputPort("fix", self._fix)

    def _measure(self, context, counter):
        seed = self.seed(context)
        x = self._state.Eval(context)
        out = np.empty(GNSS_FIX.size)
        out[GNSS_FIX.position] = x[PLANT_STATE.position]
        out[GNSS_FIX.velocity] = x[PLANT_STATE.velocity]
        out[:6] += self._std * gaussian_noise(seed, counter * _STREAMS + _GNSS, 6)
        out[GNSS_FIX.time] = context.get_time()
        return out

    def _index(self, context):
        return round(context.get_time() / self.fix_period_s) + 1  # 0: the fix before

    def _start(self, context, discrete_state):
        fix = self._measure(context, 0)
        fix[GNSS_FIX.sequence] = 1.0
        discrete_state.get_mutable_vector(self._fix).SetFromVector(fix)
        discrete_state.get_mutable_vector(self._pending).SetFromVector(fix)

    def _take(self, context, discrete_state):
        fix = self._measure(context, self._index(context))
        fix[GNSS_FIX.sequence] = self._index(context) + 1.0
        discrete_state.get_mutable_vector(self._pending).SetFromVector(fix)

    def _send(self, context, discrete_state):
        pending = context.get_discrete_state(self._pending).get_value()
        discrete_state.get_mutable_vector(self._fix).SetFromVector(pending)

    def _take_and_send(self, context, discrete_state):
        self._take(context, discrete_state)
        discrete_state.get_mutable_vector(self._fix).SetFromVector(
            discrete_state.get_vector(self._pending).get_value()
        )
