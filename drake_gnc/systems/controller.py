"""Geometric SE(3) tracking from raw vector measurements (paper Sec. 2.4.2), with its mixer.

The controller never reads the attitude: its inputs are the measured body-frame directions
(i = 1: "up", i = 2: the magnetic field), the gyro, position and velocity, and the reference.
Where the paper is silent or misprinted, docs/controller.md gives our reasons (each cited
below by its section there, e.g. "[thrust]").

The math is plain functions on 3-vectors, compiled by numba (`njit`: compiled at first use,
cached on disk beside the module) because it runs 500 times per simulated second; the Drake
system `GeometricController` is a thin wrapper that makes one compiled call per tick. The
vectors are `vec3.Vec3` values with numpy's operators (numpy arrays would be a heap
allocation each); each function takes arrays too (`as_vec3`) and returns arrays to Python.

Names (paper symbols in brackets):
- suffix `_d`: desired, from the reference and the heading: `b1_d, b2_d, b3_d` the desired
  body axes [b_1d, b_2d, b_3d], `Omega_d` [Omega_d], `F_d` [the force of Eq. 23];
- suffix `_m`: measured: `v1_m, v2_m` the measured directions [b_1, b_2 of Eq. 28],
  `gyro_m` [Omega];
- `v1_d, v2_d`: the same directions as the desired body frame would see them, R_d^T r_i
  [b_1d, b_2d of Eq. 28: the paper uses one symbol for two things];
- `r1, r2`: the directions in the map frame [r_1, r_2]; `_hat`: the attitude filter's
  estimate; suffixes `_dot`, `_ddot`: first and second time derivatives;
- `E` = R^T R_d, the attitude error known from the measurements alone (TRIAD).
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
from pydrake.math import RotationMatrix
from pydrake.systems.framework import LeafSystem
from pydrake.systems.primitives import Demultiplexer

from drake_gnc.interrupts import deferred_sigint
from drake_gnc.math.matrices import mat_t_mat
from drake_gnc.math.rotations import quaternion_times_rotation, rotate_to_body, triad
from drake_gnc.math.vec3 import as_vec3, dot, mat_vec, vec3
from drake_gnc.signals import (
    CONTROLLER_OUTPUTS,
    CONTROLLER_STATE,
    ESTIMATOR_OUTPUTS,
    ESTIMATOR_STATE,
    GNSS_FIX,
    IMU,
    POSITION_VELOCITY,
    REFERENCE,
)
from drake_gnc.systems.estimator import estimator_tick
from drake_gnc.systems.plant import allocation_matrix

njit = functools.partial(numba.njit, cache=True)

# The controller's model and gains: one record (numba reads its fields by name).
GAINS = np.dtype(
    [
        ("mass", "f8"),  # kg
        ("inertia", "f8", (3,)),  # (Jxx, Jyy, Jzz), kg m^2
        ("gravity", "f8"),  # m/s^2
        ("k_x", "f8"),  # N/m
        ("k_v", "f8"),  # N s/m
        ("rho", "f8", (2,)),  # weights of the two directions, 1/s^2
        ("k_omega", "f8", (3,)),  # (roll, pitch, yaw) rate gains, 1/s [rate-gain]
        ("max_feedback", "f8"),  # N, saturation of -k_x e_x - k_v e_v [saturation]
        ("max_closing", "f8"),  # m/s, saturation of (k_x / k_v) e_x inside it
        ("k_i", "f8"),  # N/(m s), integral of the position error [integral]
        ("max_integral", "f8"),  # N, bound of the integral's force
        ("r1", "f8", (3,)),  # map-frame direction seen by sensor 1 (unit)
        ("r2", "f8", (3,)),  # map-frame direction seen by sensor 2 (unit)
        ("heading_scale", "f8"),  # 1 / |r1 x r2|^2
        ("pointing_target", "f8", (3,)),  # S_p, m
        ("fallback_heading_rad", "f8"),  # heading held when the flight starts over S_p
        ("max_yaw_rate", "f8"),  # rad/s, bound on the commanded heading's rate
        ("max_yaw_accel", "f8"),  # rad/s^2, bound on its acceleration
        ("hold_radius", "f8"),  # m: within it of S_p (horizontally) the heading is held
        ("allocation", "f8", (4, 4)),  # (f, tau) = allocation @ rotor thrusts
        ("mixer", "f8", (4, 4)),  # its inverse: rotor thrusts = mixer @ (f, tau)
        ("rotor_max_thrust", "f8"),  # N per rotor
        ("use_filter", "b1"),  # the attitude filter (our improvement) feeds the law
        ("rate_observer", "b1"),  # its rate observer alone filters the gyro (ekf attitude)
        ("filter_k_p", "f8"),  # 1/s, its vector gain
        ("filter_k_rate", "f8"),  # 1/s, its rate observer's gain
    ]
)


@njit
def unit_with_rates(w, w_dot, w_ddot):
    """u = w / |w| and its first two time derivatives."""
    k = 1.0 / math.sqrt(dot(w, w))
    u = w * k
    n1 = dot(u, w_dot)
    u_dot = (w_dot - n1 * u) * k
    n2 = dot(u_dot, w_dot) + dot(u, w_ddot)
    return u, u_dot, (w_ddot - n2 * u - 2.0 * n1 * u_dot) * k


@njit
def project_with_rates(s, s_dot, s_ddot, b, b_dot, b_ddot):
    """p = s - (s . b) b (b a unit vector) and its first two time derivatives."""
    c = dot(s, b)
    c_dot = dot(s_dot, b) + dot(s, b_dot)
    c_ddot = dot(s_ddot, b) + 2.0 * dot(s_dot, b_dot) + dot(s, b_ddot)
    p = s - c * b
    p_dot = s_dot - c_dot * b - c * b_dot
    p_ddot = s_ddot - c_ddot * b - 2.0 * c_dot * b_dot - c * b_ddot
    return p, p_dot, p_ddot


@njit
def saturate_with_rate(y, y_dot, norm, limit):
    """y limit / |y| and its time derivative, (limit / |y|) (y' - yhat (yhat . y'))."""
    k = limit / norm
    y_unit = y / norm
    return y * k, (y_dot - dot(y_unit, y_dot) * y_unit) * k


@njit
def rotation_from_vectors(g, v1_m, v2_m):
    """R (body to map) from the two measured directions by TRIAD: with rows t_k^b = R^T t_k^r
    of the two frames, R = T_r^T T_b."""
    return mat_t_mat(triad(g.r1, g.r2), triad(v1_m, v2_m))


@njit
def desired_attitude(g, x, v, ref, heading, integral):
    """Eqs. 21-26 and 31: b3_d from the position loop (Eq. 23 with a = x_d'' [eq23]), b2_d from
    the commanded heading `heading` = (psi, psi', psi'') (rad, rad/s, rad/s^2; b2_d's
    horizontal direction (cos psi, sin psi, 0), from `heading_step` [pointing]), and Omega_d,
    Omega_d' (body frame of R_d, analytic [omega-d]); `integral` (m s) the position error's
    integral [integral]. Returns (|F_d|, (b1_d, b2_d, b3_d), Omega_d, Omega_d_dot)."""
    x_d, v_d = as_vec3(ref[REFERENCE.position]), as_vec3(ref[REFERENCE.velocity])
    a_d, j_d = as_vec3(ref[REFERENCE.acceleration]), as_vec3(ref[REFERENCE.jerk])
    s_d = as_vec3(ref[REFERENCE.snap])
    x, v, integral = as_vec3(x), as_vec3(v), as_vec3(integral)
    m = g.mass
    # -k_x e_x - k_v e_v as -k_v (e_v + (k_x / k_v) e_x), the position term (a closing speed)
    # saturated first, then the whole [saturation].
    e_x, e_v = x - x_d, v - v_d
    u, u_dot = (g.k_x / g.k_v) * e_x, (g.k_x / g.k_v) * e_v
    nu = math.sqrt(dot(u, u))
    if nu > g.max_closing:
        u, u_dot = saturate_with_rate(u, u_dot, nu, g.max_closing)
    feedback = -g.k_v * (e_v + u)
    # Its derivative: only the position term's, -k_x e_v (projected where saturated), from the
    # measured velocity; the velocity term's would need the acceleration [omega-d].
    feedback_dot = -g.k_v * u_dot
    nf = math.sqrt(dot(feedback, feedback))
    if nf > g.max_feedback:
        feedback, feedback_dot = saturate_with_rate(feedback, feedback_dot, nf, g.max_feedback)
    # The integral's force, outside the saturations: it holds off a steady force (the drag
    # of a wind) that the position gain alone leaves as an offset of F / k_x.
    F_d = feedback - g.k_i * integral + m * a_d  # Eq. 23
    F_d = vec3(F_d.x, F_d.y, F_d.z + m * g.gravity)
    feedback_dot = feedback_dot - g.k_i * e_x
    b3_d, b3_d_dot, b3_d_ddot = unit_with_rates(F_d, feedback_dot + m * j_d, m * s_d)
    # Eqs. 21-22 with memory [pointing]: b2_d is the heading h(psi) projected normal to b3_d.
    psi, psi_dot, psi_ddot = heading
    h = vec3(math.cos(psi), math.sin(psi), 0.0)
    h_perp = vec3(-h.y, h.x, 0.0)
    h_dot = psi_dot * h_perp
    h_ddot = psi_ddot * h_perp - psi_dot * psi_dot * h
    p, p_dot, p_ddot = project_with_rates(h, h_dot, h_ddot, b3_d, b3_d_dot, b3_d_ddot)
    b2_d, b2_d_dot, b2_d_ddot = unit_with_rates(p, p_dot, p_ddot)
    b1_d = np.cross(b2_d, b3_d)  # Eq. 26
    b1_d_dot = np.cross(b2_d_dot, b3_d) + np.cross(b2_d, b3_d_dot)
    b1_d_ddot = (
        np.cross(b2_d_ddot, b3_d) + 2.0 * np.cross(b2_d_dot, b3_d_dot) + np.cross(b2_d, b3_d_ddot)
    )
    # Eq. 31, Omega_d = vex(R_d^T R_d'), and its derivative vex(skew(R_d^T R_d'')).
    Omega_d = 0.5 * vec3(
        dot(b3_d, b2_d_dot) - dot(b2_d, b3_d_dot),
        dot(b1_d, b3_d_dot) - dot(b3_d, b1_d_dot),
        dot(b2_d, b1_d_dot) - dot(b1_d, b2_d_dot),
    )
    Omega_d_dot = 0.5 * vec3(
        dot(b3_d, b2_d_ddot) - dot(b2_d, b3_d_ddot),
        dot(b1_d, b3_d_ddot) - dot(b3_d, b1_d_ddot),
        dot(b2_d, b1_d_ddot) - dot(b1_d, b2_d_ddot),
    )
    return math.sqrt(dot(F_d, F_d)), (b1_d, b2_d, b3_d), Omega_d, Omega_d_dot


@njit
def control_law(g, v1_m, v2_m, gyro_m, x, v, ref, heading, integral, stiffness=1.0):
    """Eqs. 27-31: (f, tau, b2_d, b3_d) from the measurements, the reference, the commanded
    heading and the position error's integral (see `desired_attitude`); `stiffness` (0-1)
    scales the attitude and rate feedback [soft-start]."""
    f_d, (b1_d, b2_d, b3_d), Omega_d, Omega_d_dot = desired_attitude(
        g, x, v, ref, heading, integral
    )
    v1_m, v2_m, gyro_m = as_vec3(v1_m), as_vec3(v2_m), as_vec3(gyro_m)
    r1, r2 = as_vec3(g.r1), as_vec3(g.r2)
    v1_d = vec3(dot(b1_d, r1), dot(b2_d, r1), dot(b3_d, r1))  # R_d^T r1
    v2_d = vec3(dot(b1_d, r2), dot(b2_d, r2), dot(b3_d, r2))
    z = g.rho[0] * np.cross(v1_d, v1_m) + g.rho[1] * np.cross(v2_d, v2_m)  # Eq. 28
    E = mat_t_mat(triad(v1_m, v2_m), triad(v1_d, v2_d))  # R^T R_d: v_i_m = E v_i_d
    E_Omega_d = mat_vec(E, Omega_d)
    f = f_d * E[2, 2]  # F_d . R e3 = |F_d| E_33 [thrust]
    # Eq. 27 with Lee's transported rate error e_Omega = Omega - E Omega_d [rate-error] and a
    # rate gain per axis [rate-gain].
    e_Omega = gyro_m - E_Omega_d
    J = as_vec3(g.inertia)
    angular_accel = (
        mat_vec(E, Omega_d_dot)
        - np.cross(gyro_m, E_Omega_d)
        + stiffness * (z - as_vec3(g.k_omega) * e_Omega)
    )
    tau = np.cross(gyro_m, J * gyro_m) + J * angular_accel  # Eq. 27
    return f, tau, b2_d, b3_d


# The commanded heading [pointing]: its second-order filter psi'' = k_w (psi'*_ff + k_psi e -
# psi') has a double pole at 4 1/s before the rate and acceleration bounds; the bearing's own
# rate is fed forward, so a steady turn is followed with no lag.
_K_PSI = 2.0  # 1/s
_K_W = 8.0  # 1/s
_REVERSAL = 0.2  # rad: within this of a half-turn, keep turning the way the heading turns


@njit
def bearing(g, x_d, v_d):
    """Bearing psi* of S_p seen from the reference (rad), its rate (rad/s), and the weight of
    the pointing objective: 0 within `hold_radius` of S_p horizontally, where the bearing is
    undefined or turns faster than the heading may, rising smoothly to 1 at twice it."""
    wx, wy = g.pointing_target[0] - x_d[0], g.pointing_target[1] - x_d[1]
    rho2 = wx * wx + wy * wy
    s = (math.sqrt(rho2) - g.hold_radius) / g.hold_radius
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    weight = 1.0 if s >= 1.0 else s * s * (3.0 - 2.0 * s)
    return math.atan2(wy, wx), (wy * v_d[0] - wx * v_d[1]) / rho2, weight


@njit
def pointing_heading(g, x_d):
    """The heading the pointing objective asks for at x_d: toward S_p, or the fallback within
    the hold radius (where a hovering vehicle settles)."""
    psi, _, weight = bearing(g, x_d, np.zeros(3))
    return psi if weight > 0.0 else g.fallback_heading_rad


@njit
def measured_heading(g, v1_m, v2_m, x_d):
    """The vehicle's own heading from the measured directions (TRIAD), where the commanded
    heading starts: the horizontal direction of b2 (pointing_heading when b2 is near
    vertical)."""
    R = rotation_from_vectors(g, v1_m, v2_m)
    if math.hypot(R[0, 1], R[1, 1]) < 0.1:
        return pointing_heading(g, x_d)
    return math.atan2(R[1, 1], R[0, 1])


@njit
def heading_rates(g, psi, psi_dot, x_d, v_d):
    """psi'' commanded now for the heading (psi, psi'): toward the bearing of S_p, the rate
    bounded by max_yaw_rate and the acceleration by max_yaw_accel. Near a half-turn the
    heading keeps the sense it is already turning in (no dithering between the two ways round
    when S_p passes under the vehicle)."""
    target, rate, weight = bearing(g, x_d, v_d)
    e = (target - psi + math.pi) % (2.0 * math.pi) - math.pi
    if abs(e) > math.pi - _REVERSAL and e * psi_dot < 0.0:
        e += math.copysign(2.0 * math.pi, psi_dot)
    w_max, a_max = g.max_yaw_rate, g.max_yaw_accel
    w_star = max(-w_max, min(w_max, weight * (rate + _K_PSI * e)))
    return max(-a_max, min(a_max, _K_W * (w_star - psi_dot)))


@njit
def heading_step(psi, psi_dot, psi_ddot, dt):
    """The heading one tick on, psi'' held over the tick (the rates Omega_d assumes)."""
    return psi + dt * (psi_dot + 0.5 * dt * psi_ddot), psi_dot + dt * psi_ddot


@njit
def heading_profile(g, ref, dt):
    """The commanded heading along reference samples `ref` (K, >= 6: position, velocity)
    `dt` apart, as the controller runs it once its heading points at S_p: (K, 3) of psi,
    psi', psi''."""
    out = np.empty((len(ref), 3))
    psi, psi_dot = pointing_heading(g, ref[0, :3]), 0.0
    for k in range(len(ref)):
        a = heading_rates(g, psi, psi_dot, ref[k, :3], ref[k, 3:6])
        out[k] = psi, psi_dot, a
        psi, psi_dot = heading_step(psi, psi_dot, a, dt)
    return out


@njit
def _largest_step(base, extra, top):
    """Largest k in [0, 1] with base + k extra within [0, top] (base within it)."""
    k = 1.0
    for i in range(len(base)):
        b, d = base[i], extra[i]
        if b + d > top:
            k = min(k, (top - b) / d)
        elif b + d < 0.0:
            k = min(k, -b / d)
    return max(k, 0.0)


@njit
def allocate(g, f, tau):
    """Rotor thrusts for (f, tau) within [0, rotor_max_thrust] [mixer]; when the rotors can't
    give all of it, yaw torque is given up first. Then, where thrust and roll/pitch torque
    don't fit together, the collective moves as little as lets the roll/pitch torque fit
    (with no thrust, rotors that can't pull give no torque: an inverted vehicle could never
    right itself), and only what no collective allows is scaled off roll and pitch together
    (the tilt keeps its axis). Returns the four thrusts (N) and whether all of (f, tau) was
    given."""
    M, top = g.mixer, g.rotor_max_thrust
    u = mat_vec(M, np.array([f, tau[0], tau[1], tau[2]]))
    if u.min() >= 0.0 and u.max() <= top:
        return u, True
    roll_pitch = mat_vec(M, np.array([f, tau[0], tau[1], 0.0]))
    if roll_pitch.min() >= 0.0 and roll_pitch.max() <= top:
        k = _largest_step(roll_pitch, mat_vec(M, np.array([0.0, 0.0, 0.0, tau[2]])), top)
        return mat_vec(M, np.array([f, tau[0], tau[1], k * tau[2]])), False
    d = mat_vec(
        M, np.array([0.0, tau[0], tau[1], 0.0])
    )  # each rotor's share of the roll/pitch torque
    spread = d.max() - d.min()
    k = 1.0 if spread <= top else top / spread
    lo, hi = -k * d.min(), top - k * d.max()  # where a rotor's collective share may lie
    share = max(lo, min(hi, 0.25 * f))
    return np.minimum(np.maximum(share + k * d, 0.0), top), False


@njit
def rate_observer_step(g, dt, Omega_hat, gyro_m, tau):
    """[filter] The rate observer, one tick: Omega_hat' = J^-1 (tau - Omega_hat x J Omega_hat)
    + k_rate (Omega_m - Omega_hat), driven by the torque the rotors gave."""
    J, Omega_hat = as_vec3(g.inertia), as_vec3(Omega_hat)
    gyro_m, tau = as_vec3(gyro_m), as_vec3(tau)
    return Omega_hat + dt * (
        (tau - np.cross(Omega_hat, J * Omega_hat)) / J + g.filter_k_rate * (gyro_m - Omega_hat)
    )


@njit
def mahony_step(g, k_p, dt, q, Omega_hat, v1_m, v2_m, gyro_m, tau):
    """Our improvement: one step of a complementary attitude filter on the raw vectors
    [filter].

    R_hat follows the rate estimate corrected by the measured vectors (Mahony et al. 2008),
    R_hat' = R_hat [Omega_hat + k_p c]x, v_i_hat = R_hat^T r_i, with the correction split as
    magnetometer-aided filters do: tilt from the first direction alone, c_1 = v1_m x v1_hat,
    heading from the second about the estimated vertical only, scaled by 1/|r_1 x r_2|^2 so
    that tilt and heading errors both decay at the rate k_p. The rate is a model-based
    observer driven by the commanded torque,
    Omega_hat' = J^-1 (tau - Omega_hat x J Omega_hat) + k_rate (Omega_m - Omega_hat).
    Returns the new (q, Omega_hat) and the filtered directions v1_hat, v2_hat, which feed the
    unchanged control law."""
    v1_m, v2_m = as_vec3(v1_m), as_vec3(v2_m)
    v1_hat, v2_hat = rotate_to_body(q, g.r1), rotate_to_body(q, g.r2)
    heading = dot(np.cross(v2_m, v2_hat), v1_hat) * g.heading_scale
    correction = np.cross(v1_m, v1_hat) + heading * v1_hat
    Omega_hat = rate_observer_step(g, dt, Omega_hat, gyro_m, tau)
    q = quaternion_times_rotation(q, dt * (Omega_hat + k_p * correction))
    return q, Omega_hat, rotate_to_body(q, g.r1), rotate_to_body(q, g.r2)


_STARTUP_S = 0.3  # s, time constant of the filter's start-up gain
# s, time constant of the attitude feedback's start [soft-start]: the filter's first estimate
# (a TRIAD of one noisy sample, 2-5 deg off) is not asked to be corrected at once.
_SOFT_START_S = 0.1
S = CONTROLLER_STATE
NO_FIX = np.zeros(GNSS_FIX.size)  # what the paper's sensors give the estimator for a fix
NO_PV = np.zeros(POSITION_VELOCITY.size)  # the realistic sensors' exact p, v: none


@njit
def controller_tick(gains, x, imu, pv, ref, t, dt):
    """One tick of the controller: its state `x` (signals.CONTROLLER_STATE) and inputs (IMU,
    position/velocity, reference) to its next state. The filter's quaternion must have been
    started (x[S.filter_started] = 1) by `attitude_from_vectors` when it is used."""
    g = gains[0]
    v1_m, v2_m, gyro_m = as_vec3(imu[IMU.v1]), as_vec3(imu[IMU.v2]), as_vec3(imu[IMU.gyro])
    out = x.copy()
    if g.use_filter:
        # Its model is driven by the torque the rotors gave at the last tick. Start-up: a
        # vector gain decaying from 10 k_p over the first second averages the TRIAD start's
        # noise (about 2 deg) out quickly, then hands over to the gain that filters best.
        tau = mat_vec(g.allocation[1:], x[S.rotors])
        k_p = g.filter_k_p * (1.0 + 9.0 * math.exp(-t / _STARTUP_S))
        q, Omega_hat, v1_m, v2_m = mahony_step(
            g, k_p, dt, x[S.quaternion], x[S.rate_estimate], v1_m, v2_m, gyro_m, tau
        )
        gyro_m = Omega_hat
        out[S.quaternion], out[S.rate_estimate] = q, Omega_hat
    elif g.rate_observer:  # the attitude is the estimator's: only the rate is filtered here
        tau = mat_vec(g.allocation[1:], x[S.rotors])
        if x[S.filter_started] == 0.0:
            Omega_hat = gyro_m
            out[S.filter_started] = 1.0
        else:
            Omega_hat = rate_observer_step(g, dt, x[S.rate_estimate], gyro_m, tau)
        gyro_m = Omega_hat
        out[S.rate_estimate] = Omega_hat
    psi, psi_dot = x[S.heading], x[S.heading_rate]
    if x[S.heading_started] == 0.0:  # from the heading the vehicle has: no yaw step
        psi, psi_dot = measured_heading(g, imu[IMU.v1], imu[IMU.v2], ref), 0.0
    psi_ddot = heading_rates(g, psi, psi_dot, ref, ref[REFERENCE.velocity])
    f, tau, b2_d, b3_d = control_law(
        g,
        v1_m,
        v2_m,
        gyro_m,
        pv[POSITION_VELOCITY.position],
        pv[POSITION_VELOCITY.velocity],
        ref,
        (psi, psi_dot, psi_ddot),
        x[S.position_integral],
        1.0 - math.exp(-t / _SOFT_START_S),
    )
    out[S.thrust], out[S.torque] = f, tau
    out[S.pointing_command], out[S.thrust_direction_command] = b2_d, b3_d
    out[S.rotors] = allocate(g, f, tau)[0]
    out[S.heading], out[S.heading_rate] = heading_step(psi, psi_dot, psi_ddot, dt)
    out[S.heading_started] = 1.0
    out[S.position_integral] = integral_step(g, x[S.position_integral], pv, ref, dt)
    return out


@njit
def controller_update(gains, x, imu, pv, ref, t, dt):
    """`controller_tick` written into the state `x` itself: what the Drake system calls, so
    that no array is handed back to Python and copied again."""
    x[:] = controller_tick(gains, x, imu, pv, ref, t, dt)


@njit
def navigate_and_control(gains, filters, x_ctrl, x_est, inertial, fix, pv, ref, t, dt):
    """[host] One tick of the estimator, then of the controller on its estimate (with the
    paper's sensors, on the exact p, v `pv`): (estimator's state, controller's state)."""
    x_est = estimator_tick(filters, x_est, inertial, fix, t, dt)
    if filters[0].realistic:
        pv = x_est[ESTIMATOR_STATE.position_velocity]
    return x_est, controller_tick(gains, x_ctrl, x_est[ESTIMATOR_STATE.imu], pv, ref, t, dt)


@njit
def integral_step(g, integral, pv, ref, dt):
    """The position error's integral after one tick [integral]: held while the position
    feedback's closing speed saturates (the vehicle is far off: an upset, a detour), clamped
    so that its force k_i |integral| stays within max_integral, zero when k_i is."""
    integral = as_vec3(integral)
    if g.k_i <= 0.0:
        return integral
    e_x = as_vec3(pv[POSITION_VELOCITY.position]) - as_vec3(ref[REFERENCE.position])
    if (g.k_x / g.k_v) * math.sqrt(dot(e_x, e_x)) >= g.max_closing:
        return integral
    out = integral + dt * e_x
    n = math.sqrt(dot(out, out)) * g.k_i
    if n > g.max_integral:
        out = out * (g.max_integral / n)
    return out


def attitude_from_vectors(gains, v1_m, v2_m):
    """Quaternion (w, x, y, z) of R from two measured directions alone (TRIAD). Starts the
    filter where the vectors put it."""
    g = gains[0] if gains.ndim else gains
    return RotationMatrix(rotation_from_vectors(g, v1_m, v2_m)).ToQuaternion().wxyz()


def fallback_heading_rad(theta_rad):
    """The heading held when a flight starts within the hold radius of S_p, where its bearing
    is undefined: across the main lines (orientation theta_rad) [pointing]."""
    return theta_rad + 0.5 * math.pi


def make_gains(vehicle, controller, sensors, pointing_target, main_line_angle_rad):
    """The controller's model and gains (a GAINS record) from the vehicle, controller and
    sensor configurations, S_p (m) and the coverage's main-line orientation (rad, for the
    heading held over S_p)."""

    def unit(a):
        a = np.asarray(a, float)
        return a / np.linalg.norm(a)

    r1, r2 = unit(sensors.gravity_direction), unit(sensors.magnetic_direction)
    allocation = allocation_matrix(vehicle.arm_length_m, vehicle.moment_ratio_m)
    g = np.zeros(1, GAINS).view(np.recarray)[0]
    # The controller's model of the airframe: the plant's, off by the configured fractions.
    g.mass = vehicle.mass_kg * (1.0 + vehicle.mass_error)
    g.inertia = np.asarray(vehicle.inertia_kg_m2) * (1.0 + vehicle.inertia_error)
    g.gravity = vehicle.gravity_m_s2
    g.k_x, g.k_v, g.rho, g.k_omega = (
        controller.k_x,
        controller.k_v,
        controller.rho,
        controller.k_omega,
    )
    g.max_feedback = controller.max_position_feedback_n
    g.max_closing = controller.max_closing_speed_m_s
    g.k_i, g.max_integral = controller.k_i, controller.max_integral_force_n
    g.r1, g.r2 = r1, r2
    g.heading_scale = 1.0 / dot(np.cross(r1, r2), np.cross(r1, r2))
    g.pointing_target = pointing_target
    g.fallback_heading_rad = fallback_heading_rad(main_line_angle_rad)
    g.max_yaw_rate = controller.max_yaw_rate_rad_s
    g.max_yaw_accel = controller.max_yaw_accel_rad_s2
    g.hold_radius = controller.pointing_hold_radius_m
    g.allocation, g.mixer = allocation, np.linalg.inv(allocation)
    g.rotor_max_thrust = vehicle.rotor_max_thrust_n
    g.use_filter = controller.attitude_filter == "mahony"
    g.rate_observer = controller.attitude_filter == "ekf"
    g.filter_k_p, g.filter_k_rate = controller.filter_k_p, controller.filter_k_rate
    return g


class GeometricController(LeafSystem):
    """Discrete-time (zero-order hold) vector-measurement SE(3) controller with its mixer,
    hosting the estimator when it has a `navigation` (estimator.Navigation) [host].

    Inputs: `imu` (signals.IMU: measured directions, body frame, unitless, and gyro, rad/s,
    body; with the realistic sensors signals.INERTIAL: specific force, gyro, magnetometer);
    `position_velocity` (signals.POSITION_VELOCITY): measured position (m) and velocity
    (m/s), map frame, or with the realistic sensors `gnss` (signals.GNSS_FIX) instead;
    `reference` (signals.REFERENCE): position, velocity, acceleration, jerk, snap (m, s), map
    frame. No input carries the attitude. Outputs (held between ticks, C++ state ports):
    `state` (signals.CONTROLLER_STATE): the command, the pointing command, the filter's
    estimate, the heading and the rotor thrust commands (N), which drive the rotors; with a
    navigation, `estimate` (signals.ESTIMATOR_STATE, then its ring). Period `period_s`
    (diagram.tick_period)."""

    def __init__(self, gains, period_s, navigation=None):
        super().__init__()
        self.set_name("controller")
        self.gains = gains
        self._gains = np.array([gains], GAINS)  # what the compiled tick reads
        self._use_filter = bool(gains.use_filter)  # a record's field is slow to read
        self.period_s = period_s
        self.navigation = navigation
        self._imu = self.DeclareVectorInputPort("imu", IMU.size)
        if navigation is not None and navigation.realistic:
            self._gnss = self.DeclareVectorInputPort("gnss", GNSS_FIX.size)
        else:
            self._pv = self.DeclareVectorInputPort("position_velocity", POSITION_VELOCITY.size)
        self._ref = self.DeclareVectorInputPort("reference", REFERENCE.size)
        hover = gains.mass * gains.gravity
        x0 = np.zeros(S.size)
        x0[S.thrust] = hover
        x0[S.pointing_command], x0[S.thrust_direction_command] = (0, 1, 0), (0, 0, 1)
        x0[S.quaternion] = (1.0, 0.0, 0.0, 0.0)
        x0[S.rotors] = 0.25 * hover
        self._x = self.DeclareDiscreteState(x0)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._update)
        # State output ports are evaluated in C++: no Python on the plant's hot path.
        self.DeclareStateOutputPort("state", self._x)
        if navigation is not None:
            self._estimate = self.DeclareDiscreteState(navigation.x0)
            self.DeclareStateOutputPort("estimate", self._estimate)
        # Compiled (or loaded from numba's cache) now, not inside the first timed ticks, for
        # the arrays `_update` passes: the Context's state, as writeable views.
        imu = np.zeros(IMU.size)
        imu[IMU.v1], imu[IMU.v2] = gains.r1, gains.r2
        ref = np.zeros(REFERENCE.size)
        with deferred_sigint():  # Ctrl-C inside numba's compiler would break the compile
            attitude_from_vectors(self._gains, imu[IMU.v1], imu[IMU.v2])
            if navigation is None:
                controller_update(self._gains, x0.copy(), imu, np.zeros(6), ref, 0.0, period_s)
            else:
                navigate_and_control(self._gains, navigation.filters, x0.copy(),
                                     navigation.x0.copy(), imu, NO_FIX, NO_PV, ref, 0.0,
                                     period_s)  # fmt: skip

    def estimate(self, root_context):
        """The hosted estimator's state (signals.ESTIMATOR_STATE, then its ring) in a
        simulation's root context."""
        mine = self.GetMyContextFromRoot(root_context)
        return mine.get_discrete_state(self._estimate).get_value()

    def pointing_heading(self, position):
        """The heading (rad, of b2 from the map's x axis) its pointing objective asks for at
        `position` (m, map frame): where a vehicle set down there should face."""
        return float(pointing_heading(self._gains[0], np.asarray(position, float)))

    def align(self, root_context, quaternion_wxyz, position, seed):
        """Start a simulation's estimate at its pre-flight alignment (Navigation.aligned)."""
        mine = self.GetMyMutableContextFromRoot(root_context)
        group = mine.get_mutable_discrete_state(self._estimate)
        group.SetFromVector(
            self.navigation.aligned(group.get_value(), quaternion_wxyz, position, seed)
        )

    def _update(self, context, state):
        # On entry `state` holds the current values (Drake's contract): one view of the
        # state, read and written, costs less than reading the Context's and setting anew.
        x = state.get_mutable_value(self._x)
        imu = self._imu.Eval(context)
        nav = self.navigation
        if nav is not None:  # [host] the estimate of now, then the law on it: one call
            x_est = state.get_mutable_value(self._estimate)
            x_est[:], x[:] = navigate_and_control(
                self._gains,
                nav.filters,
                x,
                x_est,
                imu,
                self._gnss.Eval(context) if nav.realistic else NO_FIX,
                NO_PV if nav.realistic else self._pv.Eval(context),
                self._ref.Eval(context),
                context.get_time(),
                self.period_s,
            )
            return
        if self._use_filter and x[S.filter_started] == 0.0:
            x[S.quaternion] = attitude_from_vectors(self.gains, imu[IMU.v1], imu[IMU.v2])
            x[S.filter_started] = 1.0
        controller_update(
            self._gains,
            x,
            imu,
            self._pv.Eval(context),
            self._ref.Eval(context),
            context.get_time(),
            self.period_s,
        )


def add_controller(builder, gains, period_s, navigation=None):
    """Add the controller to a DiagramBuilder. Returns (controller, ports): the LeafSystem
    `controller` (its inputs, see `GeometricController`), and its held state split in C++ (a
    Demultiplexer, in the same diagram: cheaper than an exported port of a sub-diagram) into
    one output port per group of signals.CONTROLLER_OUTPUTS: `command` (4): thrust f (N) and
    torque tau (N m, body frame) the law asks for; `pointing` (6): b2_d and b3_d (unit, map
    frame); `filter` (8): the filter's rate estimate (rad/s, body), quaternion (w, x, y, z)
    and started flag; `heading` (3): psi (rad), psi' (rad/s), started flag; `rotors` (4):
    rotor thrust commands (N); `integral` (3): the position error's integral (m s). With a
    `navigation`, its estimate split too (signals.ESTIMATOR_OUTPUTS): `estimate_imu` and
    `estimate_navigation` (position, velocity, attitude, bias, sigma, nominal state)."""
    law = builder.AddSystem(GeometricController(gains, period_s, navigation))
    ports = {}
    for port, prefix, parts in (
        ("state", "", CONTROLLER_OUTPUTS),
        ("estimate", "estimate_", ESTIMATOR_OUTPUTS if navigation is not None else None),
    ):
        if parts is None:
            continue
        sizes = [p.stop - p.start for p in parts.values()]
        rest = law.GetOutputPort(port).size() - sum(sizes)
        split = builder.AddSystem(Demultiplexer(sizes + ([rest] if rest else [])))
        split.set_name(f"{port}_outputs" if prefix else "controller_outputs")
        builder.Connect(law.GetOutputPort(port), split.get_input_port())
        ports.update({prefix + name: split.get_output_port(i) for i, name in enumerate(parts)})
    return law, ports
