"""The offline half of the pipeline: mission -> terrain -> ISOA path -> way-points -> trajectory.

`plan_mission` runs the stages; `write_plan` writes the files of DESIGN.md (`waypoints.csv`,
`trajectory.npz`, `plan.json`, `plan.png`) into a folder.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass

import numpy as np

from drake_gnc.config import Mission
from drake_gnc.coverage import CoveragePath, plan_coverage
from drake_gnc.errors import InputError, NothingToCover
from drake_gnc.riccati import (
    MinSnapTrajectory,
    corridor_deviation,
    default_weights,
    sample_times,
    solve_min_snap,
)
from drake_gnc.terrain import Field, load_field
from drake_gnc.waypoints import Waypoints, make_waypoints


@dataclass
class Plan:
    mission: Mission
    field: Field
    path: CoveragePath
    waypoints: Waypoints
    trajectory: MinSnapTrajectory
    weights: tuple  # S, Q, R
    x0: np.ndarray
    samples_t: np.ndarray
    samples_X: np.ndarray  # (K, 12)
    samples_U: np.ndarray  # (K, 3)
    corridor_deviation_m: float
    planning_margin_m: float  # kept inside the inflated free space by the coverage path
    trajectory_time_s: float

    def obstacles(self):
        """The mission's obstacles in the local frame, standing on the DEM's ground."""
        return local_obstacles(self.mission, self.field)

    def pointing_target(self):
        """S_p (Sec. 3.4), local frame: the field polygon's centroid at ground height, or the
        mission's."""
        pt = self.mission.pointing_target
        if pt != "centroid":
            return np.array(pt, float) - self.field.frame_origin
        x, y = self.field.centroid()
        return np.array([x, y, float(self.field.terrain.height(x, y))])


def local_obstacles(mission: Mission, field):
    """The mission's obstacles (map frame) in the field's local frame, on its ground."""
    ox, oy, _ = field.frame_origin
    return [
        dataclasses.replace(ob, x=ob.x - ox, y=ob.y - oy).standing_on(field.terrain)
        for ob in mission.obstacles
    ]


def check_obstacles(mission: Mission, field):
    """Obstacles must stand in the field's free space: not off the map, not in a vine row."""
    x0, x1, y0, y1 = field.grid.extent
    for i, (ob, local) in enumerate(
        zip(mission.obstacles, local_obstacles(mission, field), strict=True)
    ):
        key = f"obstacles[{i}]"
        if not (x0 <= local.x <= x1 and y0 <= local.y <= y1):
            raise InputError(mission.path, key, f"({ob.x}, {ob.y}) is off the map")
        if not field.grid.is_free(np.array([local.x]), np.array([local.y]))[0]:
            raise InputError(
                mission.path, key, f"({ob.x}, {ob.y}) is inside a vine row or outside the field"
            )


# Margins (m) inside the inflated free space that the coverage path keeps, tried in turn: the
# smoothed trajectory cuts or overshoots corners by centimetres, and a path on the inflated
# boundary would take it out. The first margin whose trajectory stays inside is flown; where
# no margin leaves room for a path, the path on the boundary itself (0) is the last try.
PLANNING_MARGINS_M = (0.1, 0.2, 0.3, 0.0)


def plan_mission(mission: Mission) -> Plan:
    field = load_field(mission)
    check_obstacles(mission, field)
    tc = mission.trajectory
    S, Q, R = default_weights(tc.s_position, tc.s_velocity, tc.s_acceleration, tc.q, tc.r)
    margins = list(PLANNING_MARGINS_M)
    while margins:
        margin = margins.pop(0)
        try:
            roomy = field.grid.inflated(field.inflation_m + margin)
            path = plan_coverage(field.grid, roomy, mission.swath_width_m)
        except NothingToCover as e:
            if not margins:
                raise InputError(mission.map, "image", f"nothing to cover: {e}") from None
            margins = [0.0]  # a wider margin fits no better
            continue
        wps = make_waypoints(
            path.vertices,
            field.terrain,
            mission.altitude_agl_m,
            mission.cruise_speed_m_s,
            mission.waypoint_interval_s,
        )
        x0 = np.zeros(12)
        x0[:3] = wps.position[0]
        t_start = time.perf_counter()
        traj = solve_min_snap(wps.t, wps.Y, x0, S, Q, R)
        t_solve = time.perf_counter() - t_start
        t = sample_times(traj, 100.0)
        D = traj.derivatives(t)
        outside = ~field.inflated.is_free(D[:, 0], D[:, 1])
        if not outside.any():
            break
    else:  # a plan that would take the airframe into a row is not flown
        k = int(np.argmax(outside))
        raise InputError(
            mission.path,
            "trajectory",
            f"the planned trajectory leaves the free space inflated by vehicle.radius + "
            f"safety_radius ({field.inflation_m:.3f} m) at ({D[k, 0]:.2f}, {D[k, 1]:.2f}) m, "
            f"t = {t[k]:.2f} s: widen the corridors or lower the radii",
        )
    dev, _ = corridor_deviation(D[:, :2], path.vertices)
    return Plan(
        mission=mission,
        field=field,
        path=path,
        waypoints=wps,
        trajectory=traj,
        weights=(S, Q, R),
        x0=x0,
        samples_t=t,
        samples_X=D[:, :12],
        samples_U=D[:, 12:],
        corridor_deviation_m=dev,
        planning_margin_m=margin,
        trajectory_time_s=t_solve,
    )


def plan_summary(plan: Plan) -> dict:
    p, tr = plan.path, plan.trajectory
    res = np.abs(tr.residuals)
    return {
        "mission": str(plan.mission.path),
        "coverage": {
            "orientation_deg": p.theta_deg,
            "offset_m": p.offset_m,
            "main_segments": p.n_main_segments,
            "path_length_m": p.length_m,
            "turns": p.turns,
            "coverage_fraction": p.coverage_fraction,
            "min_clearance_m": p.min_clearance_m,
            "planning_time_s": p.planning_time_s,
        },
        "waypoints": {
            "count": len(plan.waypoints),
            "corners": int(plan.waypoints.corner.sum()),
            "duration_s": float(plan.waypoints.t[-1]),
        },
        "trajectory": {
            "cost_J": tr.cost,
            "max_residual_position_m": float(res[:, :3].max()),
            "max_residual_velocity_m_s": float(res[:, 3:6].max()),
            "max_residual_acceleration_m_s2": float(res[:, 6:].max()),
            "max_lateral_deviation_m": plan.corridor_deviation_m,
            "planning_margin_m": plan.planning_margin_m,
            "solve_time_s": plan.trajectory_time_s,
            "weights": {
                k: getattr(plan.mission.trajectory, k)
                for k in ("s_position", "s_velocity", "s_acceleration", "q", "r")
            },
        },
        "pointing_target": plan.field.to_map(plan.pointing_target()).tolist(),
        "georeference": georeference_summary(plan.field),
    }


def georeference_summary(field):
    """Where the map frame is (plan.json): its CRS and the local frame's origin in it."""
    g = field.georef
    if g is None:
        return None
    return {
        "crs": g.name,
        "height_datum_m": g.height_datum_m,
        "local_frame_origin": field.frame_origin.tolist(),
    }


def write_plan(plan: Plan, folder, log=None):
    """Write waypoints.csv, trajectory.npz, plan.json and plan.png into `folder`, positions in
    the map frame (the planner's local frame shifted back by `frame_origin`); a georeferenced
    mission's autopilot and GIS files too (`exports`, with the flown path of `log`)."""
    from drake_gnc.exports import write_exports
    from drake_gnc.report import plot_plan

    w = plan.waypoints
    to_map = plan.field.to_map
    rows = np.column_stack(
        [w.t, to_map(w.position), w.velocity, w.acceleration, w.corner.astype(int)]
    )
    np.savetxt(
        folder / "waypoints.csv",
        rows,
        delimiter=",",
        header="t,x,y,z,vx,vy,vz,ax,ay,az,corner",
        comments="",
        fmt=["%.6f"] * 10 + ["%d"],
    )
    S, Q, R = plan.weights
    x0, Y, X = plan.x0.copy(), w.Y.copy(), plan.samples_X.copy()
    for a in (x0, Y, X):
        a[..., :3] = to_map(a[..., :3])
    np.savez(
        folder / "trajectory.npz",
        t0=np.float64(plan.trajectory.t0),
        x0=x0,
        t_wp=w.t,
        Y=Y,
        S=S,
        Q=Q,
        R=R,
        t=plan.samples_t,
        X=X,
        U=plan.samples_U,
    )
    (folder / "plan.json").write_text(json.dumps(plan_summary(plan), indent=2) + "\n")
    plot_plan(plan, folder / "plan.png")
    if plan.field.georef is not None:
        write_exports(plan, folder, log)
