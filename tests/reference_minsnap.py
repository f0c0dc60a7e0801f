"""Independent references for the min-snap optimum; they share no code with
drake_gnc.planning.riccati.

- `kkt_min_snap`: with Q = 0 the optimum is a degree-7 polynomial per interval
  (docs/trajectory.md [polynomial]);
  minimise J directly over those polynomials with b..b''' continuous (a KKT system).
- `zoh_min_snap`: any Q; snap piecewise constant on a fine grid, J as an exact quadratic in
  those values (discretised by the exact ZOH transition), solved by least squares.
- `sweep_ode`: the paper's Eqs. 8-13 integrated numerically with solve_ivp, with switches that
  put back the misprinted Eq. 10 (A^T instead of A) and Eq. 13 (P(t_i^+) instead of eta).
"""

from math import factorial

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import expm

DEG = 7


def _basis(tau, order, h=1.0):
    """Row vector of d^order/dtau^order of [1, s, ..., s^7], s = tau / h (scaled for
    conditioning)."""
    row = np.zeros(DEG + 1)
    for j in range(order, DEG + 1):
        row[j] = factorial(j) / factorial(j - order) * tau ** (j - order) / h**j
    return row


def kkt_min_snap(t_wp, Y, x0, S, R):
    t_wp = np.asarray(t_wp, float)
    K = len(t_wp) - 1
    h = np.diff(t_wp)
    nv = K * 3 * (DEG + 1)

    def idx(k, a):
        base = (k * 3 + a) * (DEG + 1)
        return slice(base, base + DEG + 1)

    def D(k, tau):
        """(9, nv): [b, b', b''] of all three axes at offset tau of interval k."""
        out = np.zeros((9, nv))
        for order in range(3):
            for a in range(3):
                out[3 * order + a, idx(k, a)] = _basis(tau, order, h[k])
        return out

    rows_E, rhs_E = [], []
    for a in range(3):  # initial state
        for order in range(4):
            r = np.zeros(nv)
            r[idx(0, a)] = _basis(0.0, order, h[0])
            rows_E.append(r)
            rhs_E.append(x0[3 * order + a])
    for k in range(K - 1):  # continuity of b..b'''
        for a in range(3):
            for order in range(4):
                r = np.zeros(nv)
                r[idx(k, a)] = _basis(h[k], order, h[k])
                r[idx(k + 1, a)] -= _basis(0.0, order, h[k + 1])
                rows_E.append(r)
                rhs_E.append(0.0)
    E = np.array(rows_E)
    e = np.array(rhs_E)
    # Assembled in extended precision (see _refined_solve).
    ld = np.longdouble
    E = E.astype(ld)
    e = e.astype(ld)
    S_ext, R_ext, Y_ext = S.astype(ld), R.astype(ld), Y.astype(ld)
    Hc = np.zeros((nv, nv), dtype=ld)
    g = np.zeros(nv, dtype=ld)
    Ds = [D(0, 0.0).astype(ld)] + [D(k, h[k]).astype(ld) for k in range(K)]
    for i, Di in enumerate(Ds):
        Hc += Di.T @ S_ext @ Di
        g += Di.T @ S_ext @ Y_ext[i]
    Hsnap = np.zeros((nv, nv), dtype=ld)
    for k in range(K):
        M = np.zeros((DEG + 1, DEG + 1), dtype=ld)
        hk = ld(h[k])
        for j in range(4, DEG + 1):
            for m in range(4, DEG + 1):
                cj = ld(factorial(j) // factorial(j - 4))
                cm = ld(factorial(m) // factorial(m - 4))
                p = j + m - 8
                M[j, m] = cj * cm * hk ** (p + 1) / (p + 1) / hk ** (j + m)
        for a in range(3):
            for b in range(3):
                Hsnap[idx(k, a), idx(k, b)] += R_ext[a, b] * M
    Hc += Hsnap
    n_e = len(e)
    KKT = np.block([[Hc, E.T], [E, np.zeros((n_e, n_e), dtype=ld)]])
    rhs = np.concatenate([g, e])
    c = _refined_solve(KKT, rhs)[:nv]
    res = np.array([(Di @ c).astype(float) for Di in Ds]) - Y
    J = float(0.5 * (np.einsum("ij,jk,ik->", res, S, res) + c @ Hsnap @ c))
    c = c.astype(float)

    def position(t):
        t = np.atleast_1d(t)
        k = np.clip(np.searchsorted(t_wp, t, side="right") - 1, 0, K - 1)
        out = np.zeros((len(t), 3))
        for n, (kk, tt) in enumerate(zip(k, t, strict=True)):
            for a in range(3):
                out[n, a] = _basis(tt - t_wp[kk], 0, h[kk]) @ c[idx(kk, a)]
        return out

    return J, position


def _refined_solve(M, b, sweeps=6):
    """Solve M x = b with iterative refinement, residuals in extended precision: the KKT
    system's condition number (~1e10 with S = 1e6) would otherwise cost 1e-7 in the answer."""
    from scipy.linalg import lu_factor, lu_solve

    lu = lu_factor(M.astype(float))
    x = lu_solve(lu, b.astype(float)).astype(np.longdouble)
    for _ in range(sweeps):
        x = x + lu_solve(lu, (b - M @ x).astype(float)).astype(np.longdouble)
    return x


def _AB():
    A = np.zeros((12, 12))
    A[:9, 3:] = np.eye(9)
    B = np.zeros((12, 3))
    B[9:] = np.eye(3)
    return A, B


def zoh_min_snap(t_wp, Y, x0, S, Q, R, steps_per_interval):
    """Snap constant on each of `steps_per_interval` sub-steps; returns J and x at t_wp."""
    A, B = _AB()
    t_wp = np.asarray(t_wp, float)
    K = len(t_wp) - 1
    dt = (t_wp[1] - t_wp[0]) / steps_per_interval
    n = K * steps_per_interval
    # Exact ZOH transition and exact cost of one sub-step (Van Loan on [x; u]).
    F = np.zeros((15, 15))
    F[:12, :12] = A
    F[:12, 12:] = B
    Phi = expm(F * dt)
    Ad, Bd = Phi[:12, :12], Phi[:12, 12:]
    Wc = np.zeros((15, 15))
    Wc[:12, :12] = Q
    Wc[12:, 12:] = R
    L = expm(np.block([[-F.T, Wc], [np.zeros((15, 15)), F]]) * dt)
    Gq = L[15:, 15:].T @ L[:15, 15:]  # int over a step of [x;u]^T Wc [x;u]
    # x_k = Tx[k] x0 + Tu[k] U
    Tx = [np.eye(12)]
    Tu = [np.zeros((12, 3 * n))]
    for k in range(n):
        Tx.append(Ad @ Tx[-1])
        nxt = Ad @ Tu[-1]
        nxt[:, 3 * k : 3 * k + 3] += Bd
        Tu.append(nxt)
    Hm = np.zeros((3 * n, 3 * n))
    gv = np.zeros(3 * n)
    c0 = 0.0
    C = np.zeros((9, 12))
    C[:, :9] = np.eye(9)
    for i in range(K + 1):
        k = i * steps_per_interval
        Dx, Du = C @ Tx[k], C @ Tu[k]
        r0 = Dx @ x0 - Y[i]
        Hm += Du.T @ S @ Du
        gv += Du.T @ S @ r0
        c0 += r0 @ S @ r0
    for k in range(n):
        Mx = np.zeros((15, 12))
        Mx[:12] = Tx[k]
        Mu = np.zeros((15, 3 * n))
        Mu[:12] = Tu[k]
        Mu[12:, 3 * k : 3 * k + 3] = np.eye(3)
        a = Mx @ x0
        Hm += Mu.T @ Gq @ Mu
        gv += Mu.T @ Gq @ a
        c0 += a @ Gq @ a
    U = np.linalg.solve(Hm, -gv)
    J = 0.5 * (U @ Hm @ U + 2 * gv @ U + c0)
    xs = np.array(
        [Tx[i * steps_per_interval] @ x0 + Tu[i * steps_per_interval] @ U for i in range(K + 1)]
    )
    return J, xs


def sweep_ode(t_wp, Y, x0, S, Q, R, misprint_eq10=False, misprint_eq13=False):
    """Eqs. 8-13 integrated with solve_ivp (rtol 1e-11); returns x at the way-points."""
    A, B = _AB()
    C = np.zeros((9, 12))
    C[:, :9] = np.eye(9)
    G = B @ np.linalg.solve(R, B.T)
    N = len(t_wp)
    P = C.T @ S @ C
    eta = -C.T @ S @ Y[-1]
    store = [None] * N
    for i in range(N - 1, 0, -1):

        def rhs(t, w):
            Pm = w[:144].reshape(12, 12)
            e = w[144:]
            dP = -Pm @ A - A.T @ Pm - Q + Pm @ G @ Pm
            de = (-A.T + Pm @ G) @ e
            return np.concatenate([dP.ravel(), de])

        sol = solve_ivp(
            rhs,
            (t_wp[i], t_wp[i - 1]),
            np.concatenate([P.ravel(), eta]),
            rtol=1e-11,
            atol=1e-11,
            dense_output=True,
            method="DOP853",
        )
        store[i - 1] = sol
        Pp = sol.y[:144, -1].reshape(12, 12)
        ep = sol.y[144:, -1]
        P = Pp + C.T @ S @ C
        # As printed, Eq. 13 subtracts a vector from the matrix P(t_i^+); read it as P acting
        # on the offset, eta^- = P(t_i^+) eta(t_i^+) - C^T S y_i.
        carried = Pp @ ep if misprint_eq13 else ep
        eta = carried - C.T @ S @ Y[i - 1]
    xs = [np.asarray(x0, float)]
    x = np.asarray(x0, float)
    for i in range(N - 1):
        sol = store[i]
        Am = A.T if misprint_eq10 else A

        def fwd(t, xx, sol=sol, Am=Am):
            w = sol.sol(t)
            Pm = w[:144].reshape(12, 12)
            return (Am - G @ Pm) @ xx - G @ w[144:]

        r = solve_ivp(fwd, (t_wp[i], t_wp[i + 1]), x, rtol=1e-11, atol=1e-11, method="DOP853")
        x = r.y[:, -1]
        xs.append(x)
    return np.array(xs)
