"""The files `drake-gnc plan` writes (docs/contracts.md): `waypoints.csv`, `trajectory.npz`,
`plan.json`, `plan.png`, and a georeferenced mission's autopilot and GIS exports.
"""

from __future__ import annotations

import json

import numpy as np

from drake_gnc.planning.plan import Plan
from drake_gnc.signals import TRAJECTORY_STATE, WAYPOINT_OUTPUT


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
            "max_residual_position_m": float(res[:, WAYPOINT_OUTPUT.position].max()),
            "max_residual_velocity_m_s": float(res[:, WAYPOINT_OUTPUT.velocity].max()),
            "max_residual_acceleration_m_s2": float(res[:, WAYPOINT_OUTPUT.acceleration].max()),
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
        "sorties": sortie_summary(plan),
        "corridor_width_needed_m": 2.0 * plan.field.inflation_m,
        "corridor_coverage_fraction": p.corridor_coverage_fraction,
        "corridors": corridor_table(plan.field, p.corridors),
        "unreachable": [
            {"at": np.round(plan.field.to_map(at), 4).tolist(), "length_m": length}
            for at, length in p.unreachable
        ],
    }


def corridor_table(field, corridors, flown=None):
    """plan.json's `corridors` (and metrics.json's with `flown`, the flown path's share of
    each): one entry a corridor part, across the rows and along each, in the map frame."""
    out = []
    for k, c in enumerate(corridors):
        entry = {
            "corridor": c.index,
            "part": c.part,
            "centre_line": np.round(field.to_map(c.centre), 4).tolist(),
            "length_m": c.length_m,
            "width_m": c.width_m,
            "mean_width_m": c.mean_width_m,
            "narrowest": np.round(field.to_map(c.narrowest), 4).tolist(),
            "flyable": c.flyable,
            "reason": c.reason,
            "planned_coverage": c.planned_coverage,
        }
        if flown is not None:
            entry["flown_coverage"] = flown[k]
        out.append(entry)
    return out


def corridor_line(plan) -> str:
    """One line for the terminal: corridors found, flyable, covered; the ones skipped."""
    cs = plan.path.corridors
    if not cs:
        return "corridors: none (no rows on the map): the ISOA covers the open ground"
    fly = [c for c in cs if c.flyable]
    line = (
        f"corridors: {len(cs)} found, {len(fly)} flyable ({2.0 * plan.field.inflation_m:.2f} m "
        f"needed), {plan.path.corridor_coverage_fraction:.1%} of them covered by the plan"
    )
    skipped = [c for c in cs if not c.flyable]
    if skipped:
        line += "; skipped: " + ", ".join(
            f"{c.index}{'' if c.part == 1 else f'.{c.part}'} ({c.reason})" for c in skipped[:8]
        )
        if len(skipped) > 8:
            line += f" and {len(skipped) - 8} more"
    for at, length in plan.path.unreachable[:4]:
        x, y = plan.field.to_map(at)
        line += f"; left out: {length:.1f} m of ground at ({x:.2f}, {y:.2f}) m, no way in"
    return line


def sortie_summary(plan: Plan) -> dict:
    """plan.json's `sorties`: the endurance, the transits against their lower bound, and each
    sortie's segments, times and lengths (positions in the map frame)."""
    m = plan.mission
    out = {
        "from_home": m.sorties,
        "endurance_s": m.endurance_s,
        "endurance_reserve": m.endurance_reserve if m.endurance_s is not None else None,
        "battery_swap_s": m.battery_swap_s if len(plan.sorties) > 1 else None,
        "count": len(plan.sorties),
    }
    if plan.sortie_figures is not None:
        f = plan.sortie_figures
        out.update(
            {
                "home": plan.field.to_map(plan.sorties[0].polyline[0]).tolist(),
                "transit_m": f["transit_m"],
                "transit_lower_bound_m": f["transit_lower_bound_m"],
                "min_sorties": f["min_sorties"],
            }
        )
    out["each"] = [
        {
            "sortie": s.index,
            "main_segments": [s.first + 1, s.last + 1],
            "t_takeoff_s": s.t_takeoff_s,
            "t_landing_s": s.t_landing_s,
            "flight_time_s": s.flight_time_s,
            "path_length_m": float(np.linalg.norm(np.diff(s.polyline, axis=0), axis=1).sum()),
            "transit_m": s.transit_m,
        }
        for s in plan.sorties
    ]
    return out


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


def write_plan(plan: Plan, folder, log=None, missions=None):
    """Write waypoints.csv, trajectory.npz, plan.json and plan.png into `folder`, positions in
    the map frame (the planner's local frame shifted back by `frame_origin`); a georeferenced
    mission's autopilot and GIS files too (`exports`: `missions`, computed when None, with
    the flown path of `log`)."""
    from drake_gnc.outputs.exports import write_exports
    from drake_gnc.outputs.report import plot_plan

    w = plan.waypoints
    to_map = plan.field.to_map
    rows = np.column_stack(
        [w.t, to_map(w.position), w.velocity, w.acceleration, w.corner.astype(int), w.sortie]
    )
    np.savetxt(
        folder / "waypoints.csv",
        rows,
        delimiter=",",
        header="t,x,y,z,vx,vy,vz,ax,ay,az,corner,sortie",
        comments="",
        fmt=["%.6f"] * 10 + ["%d", "%d"],
    )
    S, Q, R = plan.weights
    x0, Y, X = plan.x0.copy(), w.Y.copy(), plan.samples_X.copy()
    for a in (x0, Y, X):
        a[..., TRAJECTORY_STATE.position] = to_map(a[..., TRAJECTORY_STATE.position])
    pieces = plan.reference.shifted(plan.field.frame_origin)
    np.savez_compressed(
        folder / "trajectory.npz",
        breaks=pieces.breaks,
        coeffs=pieces.coeffs,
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
        write_exports(plan, folder, log, missions)
