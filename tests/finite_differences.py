"""Omega_d and Omega_d' (Eq. 31, docs/controller.md [omega-d]) against central differences
of R_d(t)."""

import numpy as np

from drake_gnc.systems.controller import desired_attitude


def turning_heading(t):
    """A commanded heading with a known rate and acceleration: psi = 0.3 + 0.4 t - 0.05 t^2."""
    return 0.3 + 0.4 * t - 0.05 * t * t, 0.4 - 0.1 * t, -0.1


def assert_desired_rates_match(gains, traj, times, atol_w, atol_dw, h=1e-4):
    """Along the reference `traj` with the vehicle on it (zero feedback) and the heading
    `turning_heading`: Omega_d against vex(R_d^T dR_d/dt) and Omega_d' against dOmega_d/dt,
    both by central differences."""

    def rd(t):
        y = traj.derivatives([t])[0]
        _, (b1, b2, b3), W, dW = desired_attitude(
            gains, y[:3], y[3:6], y, turning_heading(t), np.zeros(3)
        )
        return np.column_stack([b1, b2, b3]), np.array(W), np.array(dW)

    for t in times:
        R0, W, dW = rd(t)
        Rp, Wp, _ = rd(t + h)
        Rm, Wm, _ = rd(t - h)
        S = R0.T @ (Rp - Rm) / (2 * h)
        np.testing.assert_allclose(W, [S[2, 1], S[0, 2], S[1, 0]], atol=atol_w)
        np.testing.assert_allclose(dW, (Wp - Wm) / (2 * h), atol=atol_dw)
