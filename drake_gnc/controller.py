"""Geometric SE(3) tracking from raw vector measurements (paper Sec. 2.4.2, ERRATA 13-20).

The controller never reads the attitude: its inputs are the measured body-frame directions
b_i = R^T r_i (i = 1: "up", i = 2: the magnetic field), the gyro, position and velocity, and
the reference. 3-vector algebra is written out on tuples: at this size it is ~10x faster than
numpy, and this runs 500 times per simulated second.

Choices where the paper is silent or misprinted (see README):
- Eq. 23 with a = x_d'' (ERRATA 13).
- Pointing (Eqs. 21-22, ERRATA 14): b2d is a commanded heading projected normal to b3d, the
  heading a state that follows the bearing of S_p with bounded rate and acceleration and is
  held near S_p (docs/pointing.md: any memoryless law has a singular point somewhere).
- The mixer (`allocate`): rotor thrusts within [0, rotor_max_thrust], yaw given up first.
- Omega_d, Omega_d' analytic from the reference's jerk and snap (ERRATA 18), plus the
  derivative of the position feedback's position term (-k_x e_v, from the measured velocity).
- Eq. 23's feedback saturated in two stages (ERRATA 20): the closing speed, then the force.
- Eq. 27 with the gain k_Omega (ERRATA 16) and Lee's transported rate error
  e_Omega = Omega - E Omega_d, E = R^T R_d (ERRATA 15), where E comes from the measurements
  alone by TRIAD (b_i = E b_id). Its feed-forward is E Omega_d' - Omega x E Omega_d, which at
  E = I is Omega_d' + Omega_d x Omega (the printed e_Omega2 = Omega_d x Omega has the other sign).
- Thrust f = F_d . (R e3) = |F_d| E_33 (ERRATA 17): the projection, from the measurements.
- Measured vectors are used as they come (not re-normalised, ERRATA 19): their noise is part
  of the paper's test; TRIAD normalises its own frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.math import RotationMatrix
from pydrake.systems.framework import LeafSystem
from pydrake.systems.primitives import Demultiplexer

from drake_gnc.plant import allocation_matrix
from drake_gnc.sensors import rotate_to_body


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _add(a, b, k=1.0):
    return (a[0] + k * b[0], a[1] + k * b[1], a[2] + k * b[2])


def _scale(a, k):
    return (a[0] * k, a[1] * k, a[2] * k)


def _unit_derivs(w, w1, w2):
    """u = w/|w| and its first two time derivatives from w, w', w'' (written out: hot path)."""
    wx, wy, wz = w
    ax, ay, az = w1
    bx, by, bz = w2
    k = 1.0 / math.sqrt(wx * wx + wy * wy + wz * wz)
    ux, uy, uz = wx * k, wy * k, wz * k
    n1 = ux * ax + uy * ay + uz * az
    vx, vy, vz = (ax - n1 * ux) * k, (ay - n1 * uy) * k, (az - n1 * uz) * k
    n2 = vx * ax + vy * ay + vz * az + ux * bx + uy * by + uz * bz
    return (
        (ux, uy, uz),
        (vx, vy, vz),
        (
            (bx - n2 * ux - 2.0 * n1 * vx) * k,
            (by - n2 * uy - 2.0 * n1 * vy) * k,
            (bz - n2 * uz - 2.0 * n1 * vz) * k,
        ),
    )


def _project_derivs(s, s1, s2, b, b1, b2):
    """p = s - (s.b) b and two derivatives (b a unit vector), written out."""
    c = _dot(s, b)
    c1 = _dot(s1, b) + _dot(s, b1)
    c2 = _dot(s2, b) + 2.0 * _dot(s1, b1) + _dot(s, b2)
    p = (s[0] - c * b[0], s[1] - c * b[1], s[2] - c * b[2])
    p1 = (
        s1[0] - c1 * b[0] - c * b1[0],
        s1[1] - c1 * b[1] - c * b1[1],
        s1[2] - c1 * b[2] - c * b1[2],
    )
    p2 = (
        s2[0] - c2 * b[0] - 2.0 * c1 * b1[0] - c * b2[0],
        s2[1] - c2 * b[1] - 2.0 * c1 * b1[1] - c * b2[1],
        s2[2] - c2 * b[2] - 2.0 * c1 * b1[2] - c * b2[2],
    )
    return p, p1, p2


def _saturate(y, y1, ny, limit):
    """y limit/|y| and its time derivative (limit/|y|) (y' - yhat (yhat . y'))."""
    k = limit / ny
    yh = _scale(y, 1.0 / ny)
    return _scale(y, k), _scale(_add(y1, yh, -_dot(yh, y1)), k)


def triad(v1, v2):
    """Orthonormal frame (rows t1, t2, t3) from two non-collinear vectors, v1 exact in t1."""
    k = 1.0 / math.sqrt(v1[0] * v1[0] + v1[1] * v1[1] + v1[2] * v1[2])
    t1 = (v1[0] * k, v1[1] * k, v1[2] * k)
    c = _cross(v1, v2)
    k = 1.0 / math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    t2 = (c[0] * k, c[1] * k, c[2] * k)
    return t1, t2, _cross(t1, t2)


def _frame_product(T, U):
    """E = T^T U for frames given as rows: E maps U's frame onto T's (written out)."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = T
    (u0, u1, u2), (v0, v1, v2), (w0, w1, w2) = U
    return (
        (a0 * u0 + b0 * v0 + c0 * w0, a0 * u1 + b0 * v1 + c0 * w1, a0 * u2 + b0 * v2 + c0 * w2),
        (a1 * u0 + b1 * v0 + c1 * w0, a1 * u1 + b1 * v1 + c1 * w1, a1 * u2 + b1 * v2 + c1 * w2),
        (a2 * u0 + b2 * v0 + c2 * w0, a2 * u1 + b2 * v1 + c2 * w1, a2 * u2 + b2 * v2 + c2 * w2),
    )


def _apply(E, x):
    return (
        E[0][0] * x[0] + E[0][1] * x[1] + E[0][2] * x[2],
        E[1][0] * x[0] + E[1][1] * x[1] + E[1][2] * x[2],
        E[2][0] * x[0] + E[2][1] * x[1] + E[2][2] * x[2],
    )


@dataclass(frozen=True)
class Gains:
    mass: float
    inertia: tuple  # (Jxx, Jyy, Jzz), kg m^2
    gravity: float
    k_x: float
    k_v: float
    rho: tuple  # (rho_1, rho_2)
    k_omega: tuple  # (roll, pitch, yaw) rate gains, 1/s
    max_feedback: float  # N, saturation of -k_x e_x - k_v e_v (ERRATA 20)
    max_closing: float  # m/s, saturation of (k_x / k_v) e_x inside it
    r1: tuple  # inertial direction seen by sensor 1 (unit)
    r2: tuple  # inertial direction seen by sensor 2 (unit)
    heading_scale: float  # 1 / |r1 x r2|^2
    pointing_target: tuple  # S_p, m
    fallback_heading_rad: float  # heading held when the flight starts over S_p
    max_yaw_rate: float  # rad/s, bound on the commanded heading's rate
    max_yaw_accel: float  # rad/s^2, bound on its acceleration (the yaw torque it asks)
    hold_radius: float  # m: within it of S_p (horizontally) the heading is held
    allocation: tuple  # rows: (f, tau) = allocation @ rotor thrusts
    mixer: tuple  # rows of the allocation's inverse: rotor thrusts = mixer @ (f, tau)
    rotor_max_thrust: float  # N per rotor


def desired_attitude(g: Gains, x, v, ref, heading):
    """Eqs. 21-26 and 31: b3d from the position loop, b2d from the commanded heading
    `heading` = (psi, psi', psi'') (rad, rad/s, rad/s^2: b2d's horizontal direction
    (cos psi, sin psi, 0) and its rates, from `heading_step`), and Omega_d, Omega_d' (body
    frame of R_d). Returns (|F|, (b1d, b2d, b3d), Omega_d, dOmega_d)."""
    xd, vd, ad, jd, sd = ref[0:3], ref[3:6], ref[6:9], ref[9:12], ref[12:15]
    m = g.mass
    # -k_x e_x - k_v e_v written as -k_v (e_v + (k_x / k_v) e_x), with the position term
    # (a closing speed) saturated first: a PD saturated only as a whole overshoots metres
    # after a large upset (it brakes too late); nested, it closes at most at max_closing.
    kk = g.k_x / g.k_v
    ex = (x[0] - xd[0], x[1] - xd[1], x[2] - xd[2])
    ev = (v[0] - vd[0], v[1] - vd[1], v[2] - vd[2])
    u = _scale(ex, kk)
    u1 = _scale(ev, kk)
    nu = math.sqrt(_dot(u, u))
    if nu > g.max_closing:
        u, u1 = _saturate(u, u1, nu, g.max_closing)
    fb = _scale(_add(ev, u), -g.k_v)
    # The derivative of the position term, -k_v u' = -k_x e_v (projected where saturated),
    # from the measured velocity: without it R_d turns faster than Omega_d says whenever the
    # feedback turns, and after a large upset the attitude's lag sustains a circling. The
    # velocity term's derivative needs the acceleration; a model of it (e_a = fb / m) made the
    # loop unstable in the fast yaw over S_p, so it and the second derivative are left out.
    fb1 = _scale(u1, -g.k_v)
    nfb = math.sqrt(_dot(fb, fb))
    if nfb > g.max_feedback:
        fb, fb1 = _saturate(fb, fb1, nfb, g.max_feedback)
    F = (fb[0] + m * ad[0], fb[1] + m * ad[1], fb[2] + m * (ad[2] + g.gravity))  # Eq. 23
    F1 = _add(fb1, jd, m)
    F2 = _scale(sd, m)
    b3, b31, b32 = _unit_derivs(F, F1, F2)
    # Eqs. 21-22 with memory (docs/pointing.md): b2d is the heading h(psi) projected normal to b3d;
    # psi follows the bearing of S_p through `heading_step`, never a function of x_d alone.
    psi, w_psi, a_psi = heading
    c, sn = math.cos(psi), math.sin(psi)
    h, hp = (c, sn, 0.0), (-sn, c, 0.0)
    h1 = _scale(hp, w_psi)
    h2 = _add(_scale(hp, a_psi), h, -w_psi * w_psi)
    p, p1, p2 = _project_derivs(h, h1, h2, b3, b31, b32)
    b2, b21, b22 = _unit_derivs(p, p1, p2)
    b1 = _cross(b2, b3)  # Eq. 26
    b11 = _add(_cross(b21, b3), _cross(b2, b31))
    b12 = _add(_add(_cross(b22, b3), _cross(b21, b31), 2.0), _cross(b2, b32))
    # Eq. 31, Omega_d = vex(R_d^T R_d'), and its derivative vex(skew(R_d^T R_d'')).
    Wd = (
        0.5 * (_dot(b3, b21) - _dot(b2, b31)),
        0.5 * (_dot(b1, b31) - _dot(b3, b11)),
        0.5 * (_dot(b2, b11) - _dot(b1, b21)),
    )
    dWd = (
        0.5 * (_dot(b3, b22) - _dot(b2, b32)),
        0.5 * (_dot(b1, b32) - _dot(b3, b12)),
        0.5 * (_dot(b2, b12) - _dot(b1, b22)),
    )
    return math.sqrt(_dot(F, F)), (b1, b2, b3), Wd, dWd


def control_law(g: Gains, bm1, bm2, omega, x, v, ref, heading):
    """Eqs. 27-31 with ERRATA 15-17: (f, tau, b2d, b3d) from measurements, the reference and
    the commanded heading (see `desired_attitude`)."""
    fmag, (b1, b2, b3), Wd, dWd = desired_attitude(g, x, v, ref, heading)
    r1, r2 = g.r1, g.r2
    # b_id = R_d^T r_i: the directions as the desired body frame would see them.
    bd1 = (_dot(b1, r1), _dot(b2, r1), _dot(b3, r1))
    bd2 = (_dot(b1, r2), _dot(b2, r2), _dot(b3, r2))
    rho1, rho2 = g.rho
    z = _add(_scale(_cross(bd1, bm1), rho1), _scale(_cross(bd2, bm2), rho2))  # Eq. 28
    E = _frame_product(triad(bm1, bm2), triad(bd1, bd2))
    EWd = _apply(E, Wd)
    EdWd = _apply(E, dWd)
    f = fmag * E[2][2]  # ERRATA 17: F_d . R e3 = |F_d| (R^T R_d)_33 = |F_d| E_33
    eW = _add(omega, EWd, -1.0)
    Jx, Jy, Jz = g.inertia
    JW = (Jx * omega[0], Jy * omega[1], Jz * omega[2])
    kw = g.k_omega
    acc = _add(_add(EdWd, _cross(omega, EWd), -1.0), z)
    acc = (acc[0] - kw[0] * eW[0], acc[1] - kw[1] * eW[1], acc[2] - kw[2] * eW[2])
    gyro = _cross(omega, JW)
    tau = (gyro[0] + Jx * acc[0], gyro[1] + Jy * acc[1], gyro[2] + Jz * acc[2])  # Eq. 27
    return f, tau, b2, b3


# The commanded heading (docs/pointing.md). Gains of its second-order filter: psi'' =
# k_w (psi'*_ff + k_psi e - psi'), a double pole at 4 1/s, before the rate and acceleration
# bounds; the bearing's own rate is fed forward, so a steady turn is followed with no lag.
_K_PSI = 2.0  # 1/s
_K_W = 8.0  # 1/s
_REVERSAL = 0.2  # rad: within this of a half-turn, keep turning the way the heading turns


def _bearing(g: Gains, xd, vd):
    """Bearing psi* of S_p seen from the reference (rad), its rate (rad/s), and the weight of
    the pointing objective: 0 within `hold_radius` of S_p horizontally, where the bearing is
    undefined or turns faster than the heading may, rising smoothly to 1 at twice it."""
    wx, wy = g.pointing_target[0] - xd[0], g.pointing_target[1] - xd[1]
    rho2 = wx * wx + wy * wy
    x = (math.sqrt(rho2) - g.hold_radius) / g.hold_radius
    if x <= 0.0:
        return 0.0, 0.0, 0.0
    weight = 1.0 if x >= 1.0 else x * x * (3.0 - 2.0 * x)
    return math.atan2(wy, wx), (wy * vd[0] - wx * vd[1]) / rho2, weight


def pointing_heading(g: Gains, xd):
    """The heading the pointing objective asks for at x_d: toward S_p, or the fallback within
    the hold radius (where a hovering vehicle settles)."""
    psi, _, weight = _bearing(g, xd, (0.0, 0.0, 0.0))
    return psi if weight > 0.0 else g.fallback_heading_rad


def measured_heading(g: Gains, bm1, bm2, xd):
    """The vehicle's own heading from the measured vectors (TRIAD), where the commanded heading
    starts: the horizontal direction of b2 (pointing_heading when b2 is near vertical)."""
    R = _rotation_from_vectors(g, bm1, bm2)
    if math.hypot(R[0, 1], R[1, 1]) < 0.1:
        return pointing_heading(g, xd)
    return math.atan2(R[1, 1], R[0, 1])


def heading_rates(g: Gains, psi, w_psi, xd, vd):
    """psi'' commanded now for the heading (psi, psi'): toward the bearing of S_p, with the
    rate bounded by max_yaw_rate and the acceleration by max_yaw_accel. Near a half-turn the
    heading keeps the sense it is already turning in (hysteresis: no dithering between the
    two ways round when S_p passes under the vehicle)."""
    target, rate, weight = _bearing(g, xd, vd)
    e = (target - psi + math.pi) % (2.0 * math.pi) - math.pi
    if abs(e) > math.pi - _REVERSAL and e * w_psi < 0.0:
        e += math.copysign(2.0 * math.pi, w_psi)
    w_max = g.max_yaw_rate
    w_star = max(-w_max, min(w_max, weight * (rate + _K_PSI * e)))
    a_max = g.max_yaw_accel
    return max(-a_max, min(a_max, _K_W * (w_star - w_psi)))


def heading_step(psi, w_psi, a_psi, dt):
    """The heading one tick on, psi'' held over the tick (the rates Omega_d assumes)."""
    return psi + dt * (w_psi + 0.5 * dt * a_psi), w_psi + dt * a_psi


def heading_profile(g: Gains, ref, dt):
    """The commanded heading along reference samples `ref` (K, >= 6: position, velocity)
    `dt` apart, as the controller runs it once its heading points at S_p: (K, 3) of psi,
    psi', psi''."""
    out = np.empty((len(ref), 3))
    psi, w = pointing_heading(g, ref[0][:3]), 0.0
    for k, y in enumerate(ref):
        a = heading_rates(g, psi, w, y[:3], y[3:6])
        out[k] = psi, w, a
        psi, w = heading_step(psi, w, a, dt)
    return out


def allocate(g: Gains, f, tau):
    """Rotor thrusts for (f, tau) within [0, rotor_max_thrust]; when the rotors can't give
    all of it, yaw torque is given up first. Then, where thrust and roll/pitch torque don't
    fit together, the collective moves as little as lets the roll/pitch torque fit (with no
    thrust, rotors that can't pull give no torque: an inverted vehicle could never right
    itself), and only what no collective allows is scaled off roll and pitch together (the
    tilt keeps its axis). Returns the four thrusts (N) and whether all of (f, tau) was
    given."""
    M, top = g.mixer, g.rotor_max_thrust

    def thrusts(w):
        return [row[0] * w[0] + row[1] * w[1] + row[2] * w[2] + row[3] * w[3] for row in M]

    def largest(base, extra):
        """Largest k in [0, 1] with base + k extra within the limits (base within them)."""
        k = 1.0
        for b, d in zip(base, extra, strict=True):
            if b + d > top:
                k = min(k, (top - b) / d)
            elif b + d < 0.0:
                k = min(k, -b / d)
        return max(k, 0.0)

    def within(u):
        return all(0.0 <= x <= top for x in u)

    u = thrusts((f, *tau))
    if within(u):
        return u, True
    roll_pitch = thrusts((f, tau[0], tau[1], 0.0))
    if within(roll_pitch):
        k = largest(roll_pitch, thrusts((0.0, 0.0, 0.0, tau[2])))
        return thrusts((f, tau[0], tau[1], k * tau[2])), False
    d = thrusts((0.0, tau[0], tau[1], 0.0))  # each rotor's share of the roll/pitch torque
    spread = max(d) - min(d)
    k = 1.0 if spread <= top else top / spread
    lo, hi = -k * min(d), top - k * max(d)  # where a rotor's collective share may lie
    share = max(lo, min(hi, 0.25 * f))
    return [max(0.0, min(top, share + k * x)) for x in d], False


def mahony_step(g: Gains, k_p, k_rate, dt, q, W, bm1, bm2, omega_m, tau):
    """Our improvement: one step of a complementary attitude filter on the raw vectors.

    R_hat follows the rate estimate corrected by the measured vectors (Mahony et al. 2008),
    R_hat' = R_hat [Omega_hat + k_p c]x, b_hat_i = R_hat^T r_i, with the correction split as
    magnetometer-aided filters do: tilt from the first direction alone, c_1 = b_1 x b_hat_1,
    heading from the second about the estimated vertical only, scaled by 1/|r_1 x r_2|^2
    so that tilt and heading errors both decay at the rate k_p (weighted by rho, heading
    would decay 12 times slower: a 2 deg start-up error would linger for 20 s). The rate is
    a model-based observer driven by the commanded torque,
    Omega_hat' = J^-1 (tau - Omega_hat x J Omega_hat) + k_rate (Omega_m - Omega_hat).
    Returns the new (q, Omega_hat) and the filtered vectors b_hat_1, b_hat_2, which feed the
    unchanged control law."""
    bh1, bh2 = rotate_to_body(q, g.r1), rotate_to_body(q, g.r2)
    heading = _dot(_cross(bm2, bh2), bh1) * g.heading_scale
    corr = _add(_cross(bm1, bh1), bh1, heading)
    Jx, Jy, Jz = g.inertia
    gyro = _cross(W, (Jx * W[0], Jy * W[1], Jz * W[2]))
    W = (
        W[0] + dt * ((tau[0] - gyro[0]) / Jx + k_rate * (omega_m[0] - W[0])),
        W[1] + dt * ((tau[1] - gyro[1]) / Jy + k_rate * (omega_m[1] - W[1])),
        W[2] + dt * ((tau[2] - gyro[2]) / Jz + k_rate * (omega_m[2] - W[2])),
    )
    rate = _add(W, corr, k_p)
    speed = math.sqrt(_dot(rate, rate))
    w, x, y, z = q
    if speed > 1e-15:
        half = 0.5 * speed * dt
        k = math.sin(half) / speed
        a, b, c, d = math.cos(half), rate[0] * k, rate[1] * k, rate[2] * k
        w, x, y, z = (
            w * a - x * b - y * c - z * d,
            w * b + x * a + y * d - z * c,
            w * c - x * d + y * a + z * b,
            w * d + x * c - y * b + z * a,
        )
        n = math.sqrt(w * w + x * x + y * y + z * z)
        q = (w / n, x / n, y / n, z / n)
    return q, W, rotate_to_body(q, g.r1), rotate_to_body(q, g.r2)


def attitude_from_vectors(g: Gains, bm1, bm2):
    """Quaternion (w, x, y, z) of R from two measured directions alone (TRIAD): with rows
    t_k^b = R^T t_k^r, R = T_r^T T_b. Starts the filter where the vectors put it."""
    return tuple(RotationMatrix(_rotation_from_vectors(g, bm1, bm2)).ToQuaternion().wxyz())


def _rotation_from_vectors(g: Gains, bm1, bm2):
    """R (body to map) from the two measured directions by TRIAD, R = T_r^T T_b."""
    return np.array(triad(g.r1, g.r2)).T @ np.array(triad(bm1, bm2))


def fallback_heading_rad(theta_rad):
    """The heading held when a flight starts within the hold radius of S_p, where its bearing
    is undefined: across the main lines (orientation theta_rad)."""
    return theta_rad + 0.5 * math.pi


def make_gains(mission, pointing_target, fallback_heading) -> Gains:
    """The controller's model and gains; `fallback_heading` in rad (`fallback_heading_rad`)."""
    v, c, s = mission.vehicle, mission.controller, mission.sensors

    def unit(a):
        a = tuple(float(x) for x in a)
        n = math.sqrt(_dot(a, a))
        return tuple(x / n for x in a)

    c12 = _cross(unit(s.gravity_direction), unit(s.magnetic_direction))
    allocation = allocation_matrix(v.arm_length_m, v.moment_ratio_m)
    return Gains(
        mass=v.mass_kg,
        inertia=tuple(v.inertia_kg_m2),
        gravity=v.gravity_m_s2,
        k_x=c.k_x,
        k_v=c.k_v,
        rho=tuple(c.rho),
        k_omega=tuple(c.k_omega),
        max_feedback=c.max_position_feedback_n,
        max_closing=c.max_closing_speed_m_s,
        r1=unit(s.gravity_direction),
        r2=unit(s.magnetic_direction),
        heading_scale=1.0 / _dot(c12, c12),
        pointing_target=tuple(float(x) for x in pointing_target),
        fallback_heading_rad=float(fallback_heading),
        max_yaw_rate=c.max_yaw_rate_rad_s,
        max_yaw_accel=c.max_yaw_accel_rad_s2,
        hold_radius=c.pointing_hold_radius_m,
        allocation=tuple(tuple(float(x) for x in row) for row in allocation),
        mixer=tuple(tuple(float(x) for x in row) for row in np.linalg.inv(allocation)),
        rotor_max_thrust=v.rotor_max_thrust_n,
    )


_STARTUP_S = 0.3  # s, time constant of the filter's start-up gain

# The controller's state: one vector, one read and one write per tick.
COMMAND = slice(0, 4)  # thrust f (N) and torque tau (N m, body frame) the law asks for
POINTING = slice(4, 10)  # commanded pointing direction b2d, thrust direction b3d (map frame)
FILTER = slice(10, 18)  # attitude filter: rate estimate (rad/s, body), quaternion, started
HEADING = slice(18, 21)  # commanded heading psi (rad), psi' (rad/s), started
ROTORS = slice(21, 25)  # rotor thrust commands (N), within the rotors' limits
STATE_SIZE = 25


class GeometricController(LeafSystem):
    """Discrete-time (zero-order hold) vector-measurement SE(3) controller with its mixer.

    Inputs: `imu` (9): measured b_1, b_2 (body frame, unitless) and gyro (rad/s, body);
    `position_velocity` (6): measured position (m) and velocity (m/s), map frame;
    `reference` (15): position, velocity, acceleration, jerk, snap (m, s), map frame.
    No input carries the attitude. Output `state` (25, held between ticks, a C++ state port),
    laid out as COMMAND, POINTING, FILTER, HEADING, ROTORS above; ROTORS drives the rotors.
    Period: 1 / sensors.rate_hz."""

    def __init__(self, gains: Gains, period, use_filter, k_p, k_rate):
        super().__init__()
        self.set_name("controller")
        self.gains, self.period = gains, period
        self.use_filter, self.k_p, self.k_rate = use_filter, k_p, k_rate
        self._imu = self.DeclareVectorInputPort("imu", 9)
        self._pv = self.DeclareVectorInputPort("position_velocity", 6)
        self._ref = self.DeclareVectorInputPort("reference", 15)
        x0 = np.zeros(STATE_SIZE)
        x0[0] = gains.mass * gains.gravity
        x0[POINTING] = [0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        x0[FILTER.start + 3] = 1.0  # identity quaternion
        x0[ROTORS] = 0.25 * gains.mass * gains.gravity
        self._x = self.DeclareDiscreteState(x0)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        # State output ports are evaluated in C++: no Python on the plant's hot path.
        self.DeclareStateOutputPort("state", self._x)

    def _update(self, context, state):
        g = self.gains
        # Python floats: arithmetic on numpy scalars is several times slower.
        m = self._imu.Eval(context).tolist()
        pv = self._pv.Eval(context).tolist()
        ref = self._ref.Eval(context).tolist()
        bm1, bm2, om = (m[0], m[1], m[2]), (m[3], m[4], m[5]), (m[6], m[7], m[8])
        x = context.get_discrete_state(self._x).get_value().tolist()
        flt = x[FILTER]
        if self.use_filter:
            if flt[7] == 0.0:
                flt[3:7] = attitude_from_vectors(g, bm1, bm2)
            # The filter's model is driven by the torque the rotors gave at the last tick.
            u = x[ROTORS]
            tau = tuple(sum(a * b for a, b in zip(row, u, strict=True)) for row in g.allocation[1:])
            q, W, bm1, bm2 = mahony_step(
                g,
                # Start-up: a vector gain decaying from 10 k_p over the first second
                # averages out the noise of the TRIAD start (about 2 deg) quickly, then
                # hands over to the gain that filters best in flight.
                self.k_p * (1.0 + 9.0 * math.exp(-context.get_time() / _STARTUP_S)),
                self.k_rate,
                self.period,
                (flt[3], flt[4], flt[5], flt[6]),
                (flt[0], flt[1], flt[2]),
                bm1,
                bm2,
                om,
                tau,
            )
            om = W
            flt = (*W, *q, 1.0)
        psi, w_psi, started = x[HEADING]
        if started == 0.0:  # from the heading the vehicle has: no yaw step on the first tick
            psi, w_psi = measured_heading(g, (m[0], m[1], m[2]), (m[3], m[4], m[5]), ref), 0.0
        a_psi = heading_rates(g, psi, w_psi, ref, (ref[3], ref[4], ref[5]))
        f, tau, b2d, b3d = control_law(
            g, bm1, bm2, om, (pv[0], pv[1], pv[2]), (pv[3], pv[4], pv[5]), ref, (psi, w_psi, a_psi)
        )
        rotors, _ = allocate(g, f, tau)
        psi, w_psi = heading_step(psi, w_psi, a_psi, self.period)
        state.get_mutable_vector(self._x).SetFromVector(
            (f, *tau, *b2d, *b3d, *flt, psi, w_psi, 1.0, *rotors)
        )


def add_controller(builder, gains, period, use_filter, k_p, k_rate):
    """Add the controller to a DiagramBuilder. Returns (controller, ports): the LeafSystem
    `controller` (its inputs, see `GeometricController`), and its held state split in C++ (a
    Demultiplexer, in the same diagram: cheaper than an exported port of a sub-diagram) into
    output ports `command` (4): thrust f (N) and torque tau (N m, body frame) the law asks
    for; `pointing` (6): b2d and b3d (unit, map frame); `filter` (8): the attitude filter's
    rate estimate (rad/s, body), quaternion (w, x, y, z) and started flag; `heading` (3):
    psi (rad), psi' (rad/s), started flag; `rotors` (4): rotor thrust commands (N)."""
    law = builder.AddSystem(GeometricController(gains, period, use_filter, k_p, k_rate))
    parts = {"command": COMMAND, "pointing": POINTING, "filter": FILTER}
    parts.update({"heading": HEADING, "rotors": ROTORS})
    split = builder.AddSystem(Demultiplexer([p.stop - p.start for p in parts.values()]))
    split.set_name("controller_outputs")
    builder.Connect(law.GetOutputPort("state"), split.get_input_port())
    return law, {name: split.get_output_port(i) for i, name in enumerate(parts)}
