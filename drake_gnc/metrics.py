"""Figures of a flight computed from its log (DESIGN.md `metrics.json`).

Every number here is computed from the logged time series, never from the simulation's
internals, so a log written to `log.npz` and read back gives the same figures.
"""

from __future__ import annotations

import numpy as np

TRANSIENT_S = 5.0  # the window of the accuracy figures starts after the take-over transient


def angle_deg(a, b):
    """Angle between rows of a and b (unit vectors), degrees."""
    c = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def tracking_figures(log, t_from=TRANSIENT_S):
    """Max/RMS position error, max pointing error, peak/RMS torque per axis, for t > t_from."""
    t = log["t"]
    w = t > t_from
    err = np.linalg.norm(log["position"][w] - log["reference_position"][w], axis=1)
    tau = log["torque"][w]
    return {
        "max_position_error_m": float(err.max()),
        "rms_position_error_m": float(np.sqrt(np.mean(err**2))),
        "max_pointing_error_deg": float(angle_deg(log["b2"][w], log["pointing_command"][w]).max()),
        "peak_torque_n_m": np.abs(tau).max(axis=0).tolist(),
        "rms_torque_n_m": np.sqrt(np.mean(tau**2, axis=0)).tolist(),
        "peak_thrust_n": float(log["thrust"].max()),
    }
