"""Riccati (LQR) minimum-snap trajectory generator (paper Sec. 2.3.2; our reasons
where the paper is misprinted or silent are in docs/trajectory.md, cited as [name]).

State x = [b, b', b'', b'''] (12), input u = snap (3), output y = C x = [b, b', b''] (9):
x' = A x + B u (Eq. 5). Minimise [cost]

    J = 1/2 sum_i (C x(t_i) - y_i)^T S (C x(t_i) - y_i) + 1/2 int (x^T Q x + u^T R u) dt,

x(t_0) = x_0. With lambda = P x + eta (Eqs. 8-13, with [eq10] and [eq13]):
    P' = -P A - A^T P - Q + P G P,  G = B R^-1 B^T          (Eq. 8)
    eta' = (-A^T + P G) eta                                 (Eq. 9)
    x' = (A - G P) x - G eta                                (Eq. 10 [eq10])
    u = -R^-1 B^T (P x + eta)                               (Eq. 11)
    P(t_i^-) = P(t_i^+) + C^T S C                           (Eq. 12)
    eta(t_i^-) = eta(t_i^+) - C^T S y_i                     (Eq. 13 [eq13])
    P(t_N) = C^T S C,  eta(t_N) = -C^T S y_N.

Every interval is solved exactly through the Hamiltonian flow z = [x; lambda],
z' = H z, H = [[A, -G], [-Q, -A^T]]: the transition expm(H tau) is computed once per
distinct interval length (with Q = 0, H is nilpotent, H^8 = 0 [nilpotent], so it is a
polynomial of degree 7 and the optimum is piecewise degree-7 polynomial [polynomial]).
The backward sweep maps (P, eta) through that transition; the forward pass re-anchors
lambda = P x + eta at every way-point. The work is linear in the number of way-points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.linalg import cho_factor, cho_solve, expm

NX, NU, NY = 12, 3, 9


def system_matrices():
    """A, B, C of Eq. 5 (quadruple integrator per axis, output position..acceleration)."""
    A = np.zeros((NX, NX))
    A[:9, 3:] = np.eye(9)
    B = np.zeros((NX, NU))
    B[9:, :] = np.eye(3)
    C = np.zeros((NY, NX))
    C[:, :9] = np.eye(9)
    return A, B, C


def default_weights(s_position, s_velocity, s_acceleration, q, r):
    """S = diag(s_b I3, s_v I3, s_a I3), Q = q I12, R = r I3."""
    S = np.diag(np.repeat([s_position, s_velocity, s_acceleration], 3)).astype(float)
    return S, q * np.eye(NX), r * np.eye(NU)


def _check_inputs(t_wp, Y, x0, S, Q, R):
    t_wp = np.asarray(t_wp, float)
    Y = np.asarray(Y, float)
    x0 = np.asarray(x0, float)
    for name, a in (("t_wp", t_wp), ("Y", Y), ("x0", x0), ("S", S), ("Q", Q), ("R", R)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} holds NaN or infinite values")
    if t_wp.ndim != 1 or len(t_wp) < 1:
        raise ValueError("t_wp must be a non-empty 1-D array")
    if Y.shape != (len(t_wp), NY):
        raise ValueError(f"Y must be {len(t_wp)}x{NY}, got {Y.shape}")
    if x0.shape != (NX,):
        raise ValueError(f"x0 must have {NX} entries")
    if np.any(np.diff(t_wp) <= 0):
        raise ValueError("way-point times must be strictly increasing")
    for name, M, n, strict in (("S", S, NY, False), ("Q", Q, NX, False), ("R", R, NU, True)):
        M = np.asarray(M, float)
        if M.shape != (n, n):
            raise ValueError(f"{name} must be {n}x{n}")
        if not np.allclose(M, M.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(M).max())):
            raise ValueError(f"{name} must be symmetric")
        ev = np.linalg.eigvalsh(M)
        if strict and ev.min() <= 0:
            raise ValueError(f"{name} must be positive definite")
        if ev.min() < -1e-12 * max(1.0, ev.max()):
            raise ValueError(f"{name} must be positive semidefinite")
    if np.linalg.eigvalsh(S).min() <= 0:
        raise ValueError("S must be positive definite")
    return t_wp, Y, x0


@dataclass
class MinSnapTrajectory:
    """The optimum: knots, the Hamiltonian state at each interval start, P and eta there."""

    knots: np.ndarray  # (K+1,) s: t0 and the way-point times
    z: np.ndarray  # (K, 24) [x(t_k); lambda(t_k^+)] at each interval's start
    P_plus: np.ndarray  # (K, 12, 12) P(t_k^+)
    eta_plus: np.ndarray  # (K, 12) eta(t_k^+)
    H: np.ndarray  # (24, 24) Hamiltonian matrix
    Rinv_Bt: np.ndarray  # (3, 12)
    cost: float  # J of [cost]
    residuals: np.ndarray  # (N, 9) C x(t_i) - y_i
    t_wp: np.ndarray
    x_end: np.ndarray  # x(t_N)

    @property
    def t0(self):
        return float(self.knots[0])

    @property
    def t_final(self):
        return float(self.knots[-1])

    def _locate(self, t):
        t = np.asarray(t, float)
        k = np.clip(np.searchsorted(self.knots, t, side="right") - 1, 0, len(self.z) - 1)
        return k, t - self.knots[k]

    def _z(self, t):
        t = np.atleast_1d(np.asarray(t, float))
        k, tau = self._locate(t)
        out = np.empty((len(t), 2 * NX))
        # One matrix exponential per distinct offset: 100 Hz samples on 4 s intervals share 400.
        keys = np.round(tau, 12)
        uniq, inv = np.unique(keys, return_inverse=True)
        for m, tv in enumerate(uniq):
            sel = inv == m
            out[sel] = self.z[k[sel]] @ expm(self.H * tv).T
        return out

    def state(self, t):
        """x(t) = [b, b', b'', b'''] (K, 12); t beyond the last knot extrapolates the optimum."""
        return self._z(t)[:, :NX]

    def snap(self, t):
        """u(t) = b''''(t) (K, 3), right-continuous at the knots."""
        return -self._z(t)[:, NX:] @ self.Rinv_Bt.T

    def derivatives(self, t):
        """(K, 15): position, velocity, acceleration, jerk, snap."""
        z = self._z(t)
        return np.hstack([z[:, :NX], -z[:, NX:] @ self.Rinv_Bt.T])

    def taylor_coefficients(self, tol=1e-14, max_order=40):
        """Per interval, position coefficients of the exact series in (t - t_k): (K, n, 3).
        Finite and exact (order 7) when Q = 0; otherwise summed to relative `tol`."""
        zs = [self.z.copy()]
        fact = 1.0
        h = float(np.max(np.diff(self.knots)))
        scale = np.abs(self.z[:, :3]).max() + 1.0
        for j in range(1, max_order + 1):
            nxt = zs[-1] @ self.H.T
            fact *= j
            zs.append(nxt)
            if not np.any(nxt) or (np.abs(nxt[:, :3]).max() * h**j / fact < tol * scale and j >= 8):
                break
        coeffs = np.stack([zz[:, :3] for zz in zs], axis=1)
        facts = np.cumprod([1.0] + list(range(1, len(zs))))
        return coeffs / facts[None, :, None]


def solve_min_snap(t_wp, Y, x0, S, Q, R, t0=None) -> MinSnapTrajectory:
    """Minimise J ([cost]) exactly; `t0` defaults to the first way-point's time."""
    t_wp, Y, x0 = _check_inputs(t_wp, Y, x0, S, Q, R)
    S, Q, R = (np.asarray(M, float) for M in (S, Q, R))
    t0 = float(t_wp[0]) if t0 is None else float(t0)
    if t0 > t_wp[0]:
        raise ValueError("t0 must not be after the first way-point")
    A, B, C = system_matrices()
    Rinv_Bt = cho_solve(cho_factor(R), B.T)
    G = B @ Rinv_Bt
    H = np.block([[A, -G], [-Q, -A.T]])
    knots = t_wp if t0 == t_wp[0] else np.concatenate([[t0], t_wp])
    wp_of_knot = np.arange(len(knots)) - (len(knots) - len(t_wp))  # -1 for a t0 knot
    if len(knots) == 1:
        raise ValueError("need at least one way-point after t0")
    h = np.diff(knots)
    # The flows over each distinct interval length (to 1e-12 s), computed once ([nilpotent]).
    lengths, which = np.unique(np.round(h, 12), return_inverse=True)
    back = np.array([expm(-H * key) for key in lengths])
    fwd = np.array([expm(H * key) for key in lengths])
    CtS = C.T @ S
    maps, offsets, P_plus, eta_plus = _backward_sweep(back, which, wp_of_knot, CtS @ C, CtS, Y)
    z, x_end = _forward_pass(fwd, which, maps, offsets, np.asarray(x0, float))
    xs_wp = np.vstack([z[:, :NX], x_end])[wp_of_knot >= 0]
    residuals = xs_wp @ C.T - Y
    cost = _cost(H, Q, R, Rinv_Bt, lengths, which, z, residuals, S)
    return MinSnapTrajectory(
        knots, z, P_plus, eta_plus, H, Rinv_Bt, float(cost), residuals, t_wp, x_end
    )


@numba.njit(cache=True)
def _backward_sweep(back, which, wp_of_knot, CtSC, CtS, Y):
    """Eqs. 8-9 exactly over each interval (its flow `back[which[k]]` = expm(-H h)), from
    P(t_N) = C^T S C, eta(t_N) = -C^T S y_N, with the jumps of Eqs. 12-13 at the way-points
    (Eq. 13 corrected, docs/trajectory.md). Returns each interval's closed-loop map (M, f:
    x(t_{k+1}) = M^-1 (x(t_k) - f), Eq. 10) for the forward pass, and P, eta at its start.
    Compiled: a 10 ha field has ten thousand intervals."""
    K = len(which)
    P = CtSC.copy()
    eta = -(CtS @ Y[-1])
    maps = np.empty((K, NX, NX))
    offsets = np.empty((K, NX))
    P_plus = np.empty((K, NX, NX))
    eta_plus = np.empty((K, NX))
    for k in range(K - 1, -1, -1):
        Phi = back[which[k]]
        F11, F12 = Phi[:NX, :NX].copy(), Phi[:NX, NX:].copy()
        F21, F22 = Phi[NX:, :NX].copy(), Phi[NX:, NX:].copy()
        M = F11 + F12 @ P
        N = F21 + F22 @ P
        maps[k], offsets[k] = M, F12 @ eta
        P = np.linalg.solve(M.T.copy(), N.T.copy()).T.copy()  # N M^-1
        P = 0.5 * (P + P.T)
        eta = (F22 - P @ F12) @ eta
        P_plus[k], eta_plus[k] = P, eta
        i = wp_of_knot[k]
        if i >= 0:  # Eqs. 12-13 at a way-point (a constant at t0 when t0 is one)
            P = P + CtSC
            eta = eta - CtS @ Y[i]
    return maps, offsets, P_plus, eta_plus


@numba.njit(cache=True)
def _forward_pass(fwd, which, maps, offsets, x0):
    """Eq. 10 (with A, not A^T) through the stored closed-loop maps: the state and costate
    at each interval's start (z, (K, 2 NX)) and the end state. lambda(t_k^+) = P x + eta
    would cancel catastrophically (P reaches 1e9 with S = 1e6), so the costate is recovered
    from the two end states instead: x_{k+1} = E11 x_k + E12 lambda_k with E = expm(H h)
    (`fwd[which[k]]`)."""
    K = len(which)
    xs = np.empty((K + 1, NX))
    xs[0] = x0
    for k in range(K):
        xs[k + 1] = np.linalg.solve(maps[k], xs[k] - offsets[k])
    z = np.empty((K, 2 * NX))
    z[:, :NX] = xs[:-1]
    for k in range(K):
        E = fwd[which[k]]
        E11, E12 = E[:NX, :NX].copy(), E[:NX, NX:].copy()
        z[k, NX:] = np.linalg.solve(E12, xs[k + 1] - E11 @ xs[k])
    return z, xs[-1]


def _cost(H, Q, R, Rinv_Bt, lengths, which, z, residuals, S):
    """J exactly: the way-point penalty and, per interval (of length lengths[which[k]]), the
    integral of x^T Q x + u^T R u along the Hamiltonian flow (Van Loan's integral, one
    exponential per interval length)."""
    W = np.zeros((2 * NX, 2 * NX))
    W[:NX, :NX] = Q
    W[NX:, NX:] = Rinv_Bt.T @ R @ Rinv_Bt
    grams = []
    for key in lengths:
        # Van Loan: int_0^h e^{H^T s} W e^{H s} ds from one exponential.
        E = expm(np.block([[-H.T, W], [np.zeros_like(H), H]]) * key)
        grams.append(E[2 * NX :, 2 * NX :].T @ E[: 2 * NX, 2 * NX :])
    integral = sum(z[k] @ grams[i] @ z[k] for k, i in enumerate(which))
    penalty = np.einsum("ij,jk,ik->", residuals, S, residuals)
    return 0.5 * (penalty + integral)


def knot_sample_times(traj: MinSnapTrajectory):
    """The knots and every interval's mid-point, in order (the plan file's samples)."""
    k = np.asarray(traj.knots, float)
    t = np.empty(2 * len(k) - 1)
    t[0::2], t[1::2] = k, 0.5 * (k[:-1] + k[1:])
    return t


def corridor_deviation(positions_xy, vertices_xy, piece):
    """Largest horizontal distance (m) of trajectory samples from the polyline they fly:
    sample i is measured against its own piece `piece[i]` (vertices k -> k + 1) and the two
    beside it (a smoothed corner cuts from one piece to the next), not against every piece:
    a trajectory that strays into the next corridor has strayed, however near that
    corridor's own line is. Returns (max, per-sample distances)."""
    p = np.ascontiguousarray(np.asarray(positions_xy, float)[:, :2])
    v = np.ascontiguousarray(np.asarray(vertices_xy, float)[:, :2])
    best = _deviation(p, v, np.asarray(piece, np.int64))
    return float(best.max()) if len(best) else 0.0, best


@numba.njit(cache=True)
def _deviation(p, v, piece):
    """corridor_deviation's distances, compiled (a plan checks millions of samples)."""
    n_pieces = max(len(v) - 1, 1)
    out = np.empty(len(p))
    for i in range(len(p)):
        best = np.inf
        for side in (-1, 0, 1):
            k = min(max(piece[i] + side, 0), n_pieces - 1)
            ax, ay = v[k, 0], v[k, 1]
            bx, by = v[min(k + 1, len(v) - 1), 0], v[min(k + 1, len(v) - 1), 1]
            dx, dy = bx - ax, by - ay
            L2 = dx * dx + dy * dy
            s = ((p[i, 0] - ax) * dx + (p[i, 1] - ay) * dy) / L2 if L2 > 0 else 0.0
            s = min(max(s, 0.0), 1.0)
            ex, ey = p[i, 0] - (ax + s * dx), p[i, 1] - (ay + s * dy)
            best = min(best, np.sqrt(ex * ex + ey * ey))
        out[i] = best
    return out
