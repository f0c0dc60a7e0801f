"""Navigation: an error-state extended Kalman filter (docs/estimator.md).

Nominal state: position p and velocity v (map frame), attitude R (body to map, a quaternion),
gyro bias b_g. Error state (12): dp, dv, dtheta (R = R_hat Exp(dtheta), body frame), db_g.
Propagated each control tick by the accelerometer's specific force and the gyro
([propagation]); corrected by GNSS fixes that arrive late, against the estimate of the time
they were taken ([latency]); by the magnetometer's heading only ([heading]), so that a
disturbed field cannot tilt the estimate; and, with the paper's sensors, by its two measured
directions ([paper]). Why an EKF and not a complementary filter: [choice].

The math is plain functions compiled by numba. The controller runs it, in the same Python
call as its own law ([host]: a system of its own would cost a third of the tick):
`Navigation` is what it needs. Its outputs have the layouts the control law already reads
(signals.IMU, signals.POSITION_VELOCITY): the directions R_hat^T r_i, the bias-corrected
gyro, p_hat and v_hat. It reads the sensors alone, never the plant's state.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

from drake_gnc.interrupts import deferred_sigint
from drake_gnc.math.matrices import mm
from drake_gnc.math.rotations import (
    quaternion_of,
    quaternion_times_rotation,
    rotate_to_body,
    rotation,
    skew,
    triad,
)
from drake_gnc.math.vec3 import as_vec3, dot
from drake_gnc.signals import (
    ERROR_GROUPS,
    ERROR_STATE,
    ESTIMATOR_STATE,
    GNSS_FIX,
    IMU,
    INERTIAL,
    NAV_GROUPS,
    NAV_STATE,
    POSITION_VELOCITY,
)
from drake_gnc.systems.sensors import gaussian_noise

njit = functools.partial(numba.njit, cache=True)

E = ESTIMATOR_STATE
N = 12  # error-state size
_NOISE_FLOOR = 1e-3  # of the sensors' noises, in their units (m/s^2, rad/s, field)
_ALIGNMENT = 2**62  # the noise counter of the alignment's errors (far from the sensors')
NS, ES, PV = NAV_STATE, ERROR_STATE, POSITION_VELOCITY
P_, V_, TH, BG = ES.position, ES.velocity, ES.attitude, ES.gyro_bias
# The error state's blocks' first rows (the covariance is indexed block by block).
P0, V0, TH0, BG0 = (block.start for block in (P_, V_, TH, BG))
NAV_PV, ERR_PV = NAV_GROUPS["position_velocity"], ERROR_GROUPS["position_velocity"]
CORRECTION = ERROR_GROUPS["correction"]

# The filter's model of its sensors: one record (numba reads its fields by name).
FILTER = np.dtype(
    [
        ("gravity", "f8"),  # m/s^2
        ("r1", "f8", (3,)),  # the controller's direction 1 ("up"), map frame
        ("r2", "f8", (3,)),  # its direction 2 (the magnetic field), map frame
        ("realistic", "b1"),  # accelerometer + magnetometer + GNSS; else the paper's IMU
        ("accel_std", "f8"),  # m/s^2 per sample
        ("gyro_std", "f8"),  # rad/s per sample
        ("vector_std", "f8"),  # per sample, units of the measured direction
        ("bias_walk", "f8"),  # rad/s / sqrt(s)
        ("bias_std", "f8"),  # rad/s, before the flight
        ("gnss_position_std", "f8"),  # m
        ("gnss_velocity_std", "f8"),  # m/s
        ("tilt_std", "f8"),  # rad, of the start's levelling
        ("heading_std", "f8"),  # rad, of the start's heading
        ("alignment_fixes", "f8"),  # GNSS fixes averaged at rest before the flight
        ("output_decay", "f8"),  # per tick, of the correction not yet in the output
    ]
)


@njit
def propagate(f, x_nav, P, inertial, dt):
    """[propagation] One tick of the nominal state x_nav = (p, v, q, b_g) (13) and of the
    error covariance P (12, 12) from the held IMU sample `inertial` (signals.INERTIAL with
    the realistic sensors; signals.IMU with the paper's, which has no specific force: then p
    and v are not estimated). First order in dt: the tick is 2 ms."""
    p, v = x_nav[NS.position], x_nav[NS.velocity]
    q, b = x_nav[NS.quaternion], x_nav[NS.gyro_bias]
    if f.realistic:
        omega = inertial[INERTIAL.gyro] - b
    else:
        omega = inertial[IMU.gyro] - b
    # F = I + D, D's non-zero blocks: (p, v) dt I, (v, theta) A = -dt R [f]x, (theta,
    # theta) B = -dt [omega]x, (theta, b_g) -dt I; F P F^T = P + D P + (D P)^T + D P D^T,
    # with D P and D (D P)^T formed block by block (a dense product costs ten times more).
    Qd = np.zeros(N)
    out = x_nav.copy()
    A = np.zeros((3, 3))
    if f.realistic:
        sf = inertial[INERTIAL.accel]
        R = rotation(q)
        a = mm(R, sf.reshape(3, 1))[:, 0]
        a[2] -= f.gravity
        out[NS.position] = p + dt * v + 0.5 * dt * dt * a
        out[NS.velocity] = v + dt * a
        A = -dt * mm(R, skew(sf))
        Qd[V_] = (f.accel_std * dt) ** 2
    out[NS.quaternion] = quaternion_times_rotation(q, dt * omega)
    B = -dt * skew(omega)
    Qd[TH] = (f.gyro_std * dt) ** 2
    Qd[BG] = f.bias_walk**2 * dt
    DP = _apply_D(A, B, dt, f.realistic, P)
    DPDt = _apply_D(A, B, dt, f.realistic, DP.T.copy())
    out_P = np.empty((N, N))
    for i in range(N):
        for j in range(i, N):
            value = P[i, j] + DP[i, j] + DP[j, i] + 0.5 * (DPDt[i, j] + DPDt[j, i])
            out_P[i, j] = value
            out_P[j, i] = value
        out_P[i, i] += Qd[i]
    return out, out_P


@njit
def _apply_D(A, B, dt, realistic, M):
    """D M for the propagation's D (see `propagate`), block by block."""
    out = np.zeros((N, M.shape[1]))
    for j in range(M.shape[1]):
        for i in range(3):
            if realistic:
                out[P0 + i, j] = dt * M[V0 + i, j]
                out[V0 + i, j] = (
                    A[i, 0] * M[TH0, j] + A[i, 1] * M[TH0 + 1, j] + A[i, 2] * M[TH0 + 2, j]
                )
            out[TH0 + i, j] = (
                B[i, 0] * M[TH0, j]
                + B[i, 1] * M[TH0 + 1, j]
                + B[i, 2] * M[TH0 + 2, j]
                - dt * M[BG0 + i, j]
            )
    return out


@njit
def inject(x_nav, dx):
    """The nominal state with the error estimate dx folded in (the error's reset is I)."""
    out = x_nav.copy()
    out[NAV_PV] += dx[ERR_PV]
    out[NS.quaternion] = quaternion_times_rotation(x_nav[NS.quaternion], dx[TH])
    out[NS.gyro_bias] += dx[BG]
    return out


@njit
def sequential_update(P, H, innovation, noise_var):
    """The error estimate dx and the covariance after a measurement with Jacobian H (m, 12),
    innovation y and independent noises of variances `noise_var` (m), one row at a time:
    the same as the batch update, with no matrix to invert."""
    dx, P = np.zeros(N), P.copy()
    Ph = np.empty(N)
    for r in range(len(innovation)):
        h = H[r]
        for i in range(N):
            acc = 0.0
            for j in range(N):
                acc += P[i, j] * h[j]
            Ph[i] = acc
        s = dot(h, Ph) + noise_var[r]
        y = innovation[r] - dot(h, dx)
        inv_s = 1.0 / s
        for i in range(N):
            dx[i] += Ph[i] * inv_s * y
            for j in range(N):
                P[i, j] -= Ph[i] * Ph[j] * inv_s  # symmetric to the bit
    return dx, P


@njit
def heading_update(f, x_nav, P, mag_b):
    """[heading] The magnetometer's heading: the measured field rotated to the map frame by
    the estimate, as an angle about the vertical, against r_2's. With R = R_hat Exp(dtheta),
    that field is Exp(-R_hat dtheta) r_2 = r_2 + [r_2]x R_hat dtheta, so the angle's
    Jacobian is g^T [r_2]x R_hat, g = (-r_2y, r_2x, 0) / |r_2,horizontal|^2: mostly the
    heading, and the tilt by tan(inclination) (a 60 deg dip makes the tilt count)."""
    R = rotation(x_nav[NS.quaternion])
    m_w = mm(R, mag_b.reshape(3, 1))[:, 0]
    r2 = f.r2
    h2 = r2[0] * r2[0] + r2[1] * r2[1]
    y = math.atan2(m_w[1], m_w[0]) - math.atan2(r2[1], r2[0])
    y = (y + math.pi) % (2.0 * math.pi) - math.pi
    w = np.cross(np.array([-r2[1], r2[0], 0.0]) / h2, r2)  # g^T [r_2]x = (g x r_2)^T
    H = np.zeros((1, N))
    H[0, TH] = mm(R.T.copy(), w.reshape(3, 1))[:, 0]
    var = np.array([f.vector_std**2 / h2])
    dx, P = sequential_update(P, H, np.array([y]), var)
    return inject(x_nav, dx), P


@njit
def direction_update(f, x_nav, P, r_map, measured_b):
    """[paper] A measured direction v = R^T r + noise: v = v_hat + [v_hat]x dtheta."""
    v_hat = rotate_to_body(x_nav[NS.quaternion], r_map)
    H = np.zeros((3, N))
    H[:, TH] = skew(v_hat)
    var = np.full(3, f.vector_std**2)
    dx, P = sequential_update(P, H, as_vec3(measured_b) - v_hat, var)
    return inject(x_nav, dx), P


@njit
def gnss_update(f, x_nav, P, fix, past, lag_s, sf_b):
    """[latency] A fix of the position and velocity at lag_s before now, against the
    estimate of that time `past` (p, v): the errors then are, to first order in the lag,
    dp - lag dv and dv + lag R [f]x dtheta of the errors now. Returns the state, P and dx."""
    R = rotation(x_nav[NS.quaternion])
    H = np.zeros((PV.size, N))  # rows: the fix's position and velocity
    H[PV.position, P_] = np.eye(3)
    H[PV.position, V_] = -lag_s * np.eye(3)
    H[PV.velocity, V_] = np.eye(3)
    H[PV.velocity, TH] = lag_s * mm(R, skew(sf_b))
    y = np.empty(PV.size)
    y[PV.position] = fix[GNSS_FIX.position] - past[PV.position]
    y[PV.velocity] = fix[GNSS_FIX.velocity] - past[PV.velocity]
    var = np.empty(PV.size)
    var[PV.position] = f.gnss_position_std**2
    var[PV.velocity] = f.gnss_velocity_std**2
    dx, P = sequential_update(P, H, y, var)
    return inject(x_nav, dx), P, dx


@njit
def initial_covariance(f):
    """P at the start: the alignment's errors on p and v (GNSS fixes averaged at rest) and on
    the attitude (levelling, heading), the gyro bias before the flight."""
    P = np.zeros((N, N))
    if f.realistic:
        for i in range(3):
            P[P0 + i, P0 + i] = f.gnss_position_std**2 / f.alignment_fixes
            P[V0 + i, V0 + i] = f.gnss_velocity_std**2 / f.alignment_fixes
    for i in range(2):  # tilt about the body's x, y (the vehicle starts nearly level)
        P[TH0 + i, TH0 + i] = f.tilt_std**2
    P[TH0 + 2, TH0 + 2] = f.heading_std**2  # about the body's z
    for i in range(3):
        P[BG0 + i, BG0 + i] = f.bias_std**2
    return P


@njit
def start_attitude(f, imu):
    """The paper's IMU's attitude at the start, from its first sample's two directions
    (TRIAD); the realistic estimator starts from its alignment instead [alignment]."""
    T_b = triad(imu[IMU.v1], imu[IMU.v2])
    T_r = triad(np.array([0.0, 0.0, 1.0]), f.r2)
    return quaternion_of(mm(T_r.T.copy(), T_b))


@njit
def estimator_tick(filters, x, inertial, fix, t, dt):
    """One tick: the estimator's state x (signals.ESTIMATOR_STATE, then the ring of past p, v
    estimates) and its inputs to its next state. `fix` (signals.GNSS_FIX) is read with the
    realistic sensors; the paper's have none (p and v are not estimated); t is now (s)."""
    f = filters[0]
    out = x.copy()
    ring = out[E.size :].reshape(-1, PV.size)
    nav = x[E.nominal].copy()
    P = x[E.covariance].copy().reshape(N, N)
    residual = x[E.residual] * f.output_decay
    head = int(x[E.ring_head])
    if x[E.started] == 0.0:
        if f.realistic:  # p, v and attitude are the alignment's, set before the flight
            out[E.fix_sequence] = fix[GNSS_FIX.sequence]
        else:
            nav[NS.quaternion] = start_attitude(f, inertial)
        nav[NS.gyro_bias] = 0.0
        P = initial_covariance(f)
        for k in range(len(ring)):
            ring[k] = nav[NAV_PV]
        out[E.started] = 1.0
    else:
        # The state is the estimate of the last tick's time, when the held IMU sample was
        # taken: it is corrected by that sample's directions first, then carried to now.
        if f.realistic:
            nav, P = heading_update(f, nav, P, inertial[INERTIAL.magnetometer])
        else:
            nav, P = direction_update(f, nav, P, f.r1, inertial[IMU.v1])
            nav, P = direction_update(f, nav, P, f.r2, inertial[IMU.v2])
        if f.realistic and fix[GNSS_FIX.sequence] != out[E.fix_sequence]:
            lag_s = t - dt - fix[GNSS_FIX.time]
            lag = min(max(round(lag_s / dt), 0), len(ring) - 1)
            past = ring[(head - lag) % len(ring)].copy()
            nav, P, dx = gnss_update(f, nav, P, fix, past, lag * dt, inertial[INERTIAL.accel])
            # The ring's estimates take the same correction: the next fix is not counted
            # against estimates that ignored this one.
            for k in range(len(ring)):
                ring[k] += dx[ERR_PV]
            if f.output_decay > 0.0:  # [smoothing]: the output takes it over the next ticks
                residual += dx[CORRECTION]
            out[E.fix_sequence] = fix[GNSS_FIX.sequence]
        nav, P = propagate(f, nav, P, inertial, dt)
    head = (head + 1) % len(ring)
    ring[head] = nav[NAV_PV]  # the estimate of this tick's time
    out[E.ring_head] = head
    _write_outputs(f, out, nav, residual, P, inertial)
    return out


@njit
def _write_outputs(f, out, nav, residual, P, inertial):
    """The state's outputs from the nominal state `nav`, the correction `residual` not yet
    passed on and the covariance P: [smoothing] what the controller reads is the estimate
    less that correction."""
    out[E.nominal] = nav
    out[E.residual] = residual
    gyro = inertial[INERTIAL.gyro] if f.realistic else inertial[IMU.gyro]
    q_out = quaternion_times_rotation(nav[NS.quaternion], -residual[ES.attitude])
    out[E.imu][IMU.v1] = rotate_to_body(q_out, f.r1)
    out[E.imu][IMU.v2] = rotate_to_body(q_out, f.r2)
    out[E.imu][IMU.gyro] = gyro - nav[NS.gyro_bias]
    if f.realistic:
        out[E.position_velocity] = nav[NAV_PV] - residual[ERR_PV]
    out[E.quaternion] = q_out
    out[E.gyro_bias] = nav[NS.gyro_bias]
    out[E.covariance] = P.reshape(-1)
    for i in range(N):
        out[E.sigma][i] = math.sqrt(max(P[i, i], 0.0))


def make_filter(sensors, gravity_m_s2, period_s):
    """The filter's model (a FILTER record) from the sensor configuration: the estimator is
    tuned with the sensors' own specifications."""
    f = np.zeros(1, FILTER).view(np.recarray)[0]
    f.gravity = gravity_m_s2
    f.r1 = np.asarray(sensors.gravity_direction, float) / np.linalg.norm(sensors.gravity_direction)
    f.r2 = np.asarray(sensors.magnetic_direction, float) / np.linalg.norm(
        sensors.magnetic_direction
    )
    f.realistic = sensors.model == "realistic"
    # The filter assumes at least _NOISE_FLOOR of each noise: one that trusted a noise-free
    # sensor exactly would have nothing left to correct it with.
    f.accel_std = max(sensors.accel_noise_std_m_s2, _NOISE_FLOOR)
    if f.realistic:
        gyro, vector = sensors.gyro_noise_std_rad_s, sensors.magnetometer_noise_std
    else:
        gyro = math.sqrt(sensors.gyro_noise_variance)
        vector = math.sqrt(sensors.vector_noise_variance)
    f.gyro_std, f.vector_std = max(gyro, _NOISE_FLOOR), max(vector, _NOISE_FLOOR)
    # The paper's gyro has no bias: its filter estimates none (a bias it believed in would
    # wander with the noise and tilt the estimate).
    f.bias_walk = sensors.gyro_bias_walk if f.realistic else 0.0
    f.bias_std = sensors.gyro_bias_std_rad_s if f.realistic else 0.0
    f.gnss_position_std = sensors.gnss_position_std_m
    f.gnss_velocity_std = sensors.gnss_velocity_std_m_s
    f.tilt_std = math.radians(sensors.alignment_tilt_std_deg)
    f.heading_std = math.radians(sensors.alignment_heading_std_deg)
    f.alignment_fixes = max(sensors.alignment_time_s * sensors.gnss_rate_hz, 1.0)
    tau = sensors.output_time_constant_s
    f.output_decay = math.exp(-period_s / tau) if tau > 0.0 else 0.0
    return f


class Navigation:
    """The estimator of one diagram, run by the controller that hosts it [host]: its model of
    the sensors (`filters`), the state it starts from (`x0`: signals.ESTIMATOR_STATE, then the
    ring of past p, v estimates; until the first tick it holds `start_position`, m, at rest
    and level), and the alignment. Its per-simulation state lives in the host's Context. With
    the realistic sensors the attitude starts from a pre-flight alignment (`aligned`); with
    the paper's from the first sample's two directions (TRIAD)."""

    def __init__(self, sensors, gravity_m_s2, period_s, start_position, latency_ticks=0):
        self.filter = make_filter(sensors, gravity_m_s2, period_s)
        self.filters = np.array([self.filter], FILTER)
        self.realistic = bool(self.filter.realistic)
        ring = latency_ticks + 3  # the fix's lag in ticks: latency + the held sample's 1, + 1
        x0 = np.zeros(E.size + 6 * ring)
        x0[E.imu][IMU.v1], x0[E.imu][IMU.v2] = self.filter.r1, self.filter.r2
        x0[E.position_velocity][PV.position] = start_position
        x0[E.quaternion] = (1.0, 0.0, 0.0, 0.0)
        x0[E.nominal] = np.r_[x0[E.position_velocity], x0[E.quaternion], np.zeros(3)]
        self.x0 = x0
        imu = x0[E.imu].copy()
        with deferred_sigint():  # compiled (or loaded) now, not inside the first timed tick
            for writeable in (True, False):
                x0.flags.writeable = writeable
                estimator_tick(self.filters, x0, imu, np.zeros(GNSS_FIX.size), 0.0, period_s)
        x0.flags.writeable = True

    def aligned(self, x, quaternion_wxyz, position, seed):
        """[alignment] The state `x` started where a pre-flight alignment at rest leaves a
        realistic estimate: the true attitude (w, x, y, z) turned by errors drawn from the seed
        (std alignment_tilt_std about the body's x and y, alignment_heading_std about z);
        the true position (m) off by the mean of `alignment_fixes` fixes' noise; at rest."""
        x = np.array(x, float)
        f = self.filter
        noise = gaussian_noise(seed, _ALIGNMENT, 6)
        error = noise[:3] * np.array([f.tilt_std, f.tilt_std, f.heading_std])
        q = quaternion_times_rotation(np.asarray(quaternion_wxyz, float), error)
        x[E.position_velocity][PV.position] = position + noise[3:] * (
            f.gnss_position_std / math.sqrt(f.alignment_fixes)
        )
        x[E.position_velocity][PV.velocity] = 0.0
        x[E.quaternion] = q
        x[E.nominal] = np.r_[x[E.position_velocity], q, np.zeros(3)]
        x[E.imu][IMU.v1], x[E.imu][IMU.v2] = rotate_to_body(q, f.r1), rotate_to_body(q, f.r2)
        return x
