"""Figures of a flight computed from its log (DESIGN.md `metrics.json`).

Every number here is computed from the logged time series, never from the simulation's
internals, so a log written to `log.npz` and read back gives the same figures.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from drake_gnc.coverage import coverage_fraction
from drake_gnc.verdict import KINDS, TRANSIENT_S, Surroundings


def angle_deg(a, b):
    """Angle between rows of a and b (unit vectors), degrees."""
    c = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def settled(log, takeoff_s=(0.0,)):
    """The samples after each sortie's take-over transient: t over its take-off time
    (`takeoff_s`, per sortie from 1) plus TRANSIENT_S."""
    takeoff = np.asarray(takeoff_s, float)
    sortie = np.asarray(log["sortie"]) - 1 if "sortie" in log else np.zeros(len(log["t"]), int)
    return np.asarray(log["t"]) - takeoff[sortie] > TRANSIENT_S


def tracking_figures(log, window=None):
    """Max/RMS position error, max pointing error, peak/RMS torque per axis, over the samples
    of `window` (default: `settled`; the thrust's peak, over the whole flight, is in
    `flight_metrics`)."""
    w = settled(log) if window is None else window
    err = np.linalg.norm(log["position"][w] - log["reference_position"][w], axis=1)
    tau = log["torque"][w]
    return {
        "max_position_error_m": float(err.max()),
        "rms_position_error_m": float(np.sqrt(np.mean(err**2))),
        "max_pointing_error_deg": float(angle_deg(log["b2"][w], log["pointing_command"][w]).max()),
        "peak_torque_n_m": np.abs(tau).max(axis=0).tolist(),
        "rms_torque_n_m": np.sqrt(np.mean(tau**2, axis=0)).tolist(),
    }


def navigation_figures(log, window=None):
    """With an estimator (docs/estimator.md), over `window` (as tracking_figures): the
    tracking error against the position the controller read (the estimate), and the
    estimate's own errors: position (m), attitude (deg, the angle of R_hat^T R). Empty
    without one."""
    if "estimated_position" not in log:
        return {}
    w = settled(log) if window is None else window
    x, x_hat = log["position"][w], log["estimated_position"][w]
    q, q_hat = log["quaternion_wxyz"][w], log["estimated_quaternion_wxyz"][w]
    q_hat = q_hat / np.linalg.norm(q_hat, axis=1, keepdims=True)
    cos_half = np.clip(np.abs(np.einsum("ij,ij->i", q, q_hat)), 0.0, 1.0)
    return {
        "max_estimated_position_error_m": float(
            np.linalg.norm(x_hat - log["reference_position"][w], axis=1).max()
        ),
        "max_estimation_error_m": float(np.linalg.norm(x_hat - x, axis=1).max()),
        "rms_estimation_error_m": float(np.sqrt(np.mean(np.sum((x_hat - x) ** 2, axis=1)))),
        "max_attitude_estimation_error_deg": float(np.degrees(2.0 * np.arccos(cos_half)).max()),
    }


def corridor_excursion_m(field, xy):
    """How far each point lies past the inflated free space (0 inside it), m: the distance
    transform of the inflated obstacles, read at the points' cells."""
    g = field.inflated
    outside = ~g.free
    if not outside.any():
        return np.zeros(len(xy))
    dist = ndimage.distance_transform_edt(outside) * g.resolution
    i, j = g.to_cell(xy[:, 0], xy[:, 1])
    h, w = g.shape
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    out = np.full(len(xy), np.inf)
    out[inside] = np.maximum(dist[i[inside], j[inside]] - 0.5 * g.resolution, 0.0)
    return out


def surroundings(plan):
    """What the airframe must keep clear of, for `plan` (verdict.Surroundings)."""
    m = plan.mission
    return Surroundings(plan.field, plan.obstacles(), m.vehicle.radius_m)


def flight_metrics(plan, log, wall_s, seed, failure=None, around=None):
    """`metrics.json` (DESIGN.md), every figure from the log. The mission is completed only
    when the flight broke none of the verdict's rules (`failure` is None: simulate checked
    them as it flew) and ended at the last way-point."""
    t = np.asarray(log["t"])
    last = plan.waypoints.position[-1]
    final_err = float(np.linalg.norm(log["position"][-1] - last))
    around = surroundings(plan) if around is None else around
    hull = around.hull_clearance(log["position"])
    airframe = np.minimum.reduce(list(hull.values()))
    if failure is None and airframe.min() < 0.0:  # the flight's checks should have said so
        k = int(np.argmin(airframe))
        kind = min(hull, key=lambda n: hull[n][k])
        failure = f"collision: the airframe touched {KINDS[kind]} at t = {t[k]:.3f} s"
    if failure is None and final_err >= 0.1:
        failure = f"ended {final_err:.3f} m from the last way-point"
    reached = failure is None and t[-1] >= plan.trajectory.t_final - 0.01
    if failure is None and not reached:
        failure = f"ended at t = {t[-1]:.2f} s, before the mission's end"
    m = {"mission_completed": bool(reached), "failure": failure}
    window = settled(log, [s.t_takeoff_s for s in plan.sorties])
    track = tracking_figures(log, window) if window.any() else {}
    # The hull's clearance plus its radius: the centre's, to the nearest obstacle surface.
    clear = hull["obstacles"] + around.radius_m if around.cylinders else None
    exc = corridor_excursion_m(plan.field, log["position"][:, :2])
    sorties = sortie_figures(plan, log, window, airframe)
    flown = float(sum(s["flight_time_s"] for s in sorties))
    step = max(len(t) // 20000, 1)
    m.update(
        {
            "max_position_error_m": track.get("max_position_error_m"),
            "rms_position_error_m": track.get("rms_position_error_m"),
            "max_pointing_error_deg": track.get("max_pointing_error_deg"),
            "min_obstacle_clearance_m": None if clear is None else float(clear.min()),
            "min_airframe_clearance_m": float(airframe.min()),
            # null for a kind that is absent (no obstacles): JSON has no infinity.
            "min_airframe_clearance_by_kind_m": {
                k: float(v.min()) if np.isfinite(v.min()) else None for k, v in hull.items()
            },
            "max_corridor_excursion_m": float(exc.max()),
            "coverage_fraction": coverage_fraction(
                plan.field.grid, log["position"][::step, :2], plan.mission.swath_width_m
            ),
            "path_length_m": float(plan.path.length_m),
            "flight_time_s": flown,
            "sim_wall_time_s": float(wall_s),
            "realtime_factor": flown / wall_s if wall_s > 0 else None,
            "seed": int(seed),
            "final_waypoint_error_m": final_err,
            "peak_torque_n_m": track.get("peak_torque_n_m"),
            "rms_torque_n_m": track.get("rms_torque_n_m"),
            "peak_thrust_n": float(log["thrust"].max()),
            "rotor_thrust_range_n": [
                float(log["rotor_thrust"].min()),
                float(log["rotor_thrust"].max()),
            ],  # fmt: skip
            "rotor_thrust_demand_range_n": [
                float(log["rotor_thrust_demand"].min()),
                float(log["rotor_thrust_demand"].max()),
            ],  # fmt: skip
            "peak_yaw_rate_command_rad_s": float(np.abs(log["heading_rate_rad_s"]).max()),
        }
    )
    if window.any():
        m.update(navigation_figures(log, window))
    m["sorties"] = sorties
    return m


def sortie_figures(plan, log, window, airframe):
    """Per sortie flown: its take-off and last sample (s), flown time, how far from its
    planned landing point it ended, and its worst tracking error and airframe clearance."""
    out = []
    sortie = np.asarray(log["sortie"])
    bounds = np.flatnonzero(np.diff(sortie)) + 1
    for a, b in zip(np.r_[0, bounds], np.r_[bounds, len(sortie)], strict=True):
        s = plan.sorties[int(sortie[a]) - 1]
        landing = plan.waypoints.position[np.searchsorted(plan.waypoints.t, s.t_landing_s)]
        w = np.asarray(window[a:b])
        err = np.linalg.norm(log["position"][a:b] - log["reference_position"][a:b], axis=1)
        out.append(
            {
                "sortie": s.index,
                "t_takeoff_s": s.t_takeoff_s,
                "t_end_s": float(log["t"][b - 1]),
                "flight_time_s": float(log["t"][b - 1]) - s.t_takeoff_s,
                "planned_flight_time_s": s.flight_time_s,
                "landing_error_m": float(np.linalg.norm(log["position"][b - 1] - landing)),
                "max_position_error_m": float(err[w].max()) if w.any() else None,
                "min_airframe_clearance_m": float(airframe[a:b].min()),
            }
        )
    return out
