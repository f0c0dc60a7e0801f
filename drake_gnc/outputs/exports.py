"""Files for real flight and for GIS, written for georeferenced missions (docs/flying.md,
docs/georeference.md [exports]):

- `mission.plan`: a QGroundControl plan (JSON): take-off at home, the region of interest at
  the pointing target S_p, the coverage's corners in WGS84, speed changes where the planned
  speed changes, the way home at mission height and a landing at home; the field's boundary
  as an inclusion geofence.
- `mission.waypoints`: the same items as a `QGC WPL 110` text file (ArduPilot's Mission
  Planner and QGroundControl load it).
- `path.geojson`: the coverage path, the way-points, every file's mission items and, after a
  flight, the flown path, in WGS84 (RFC 7946), for QGIS.

The items are the planned path's corners: a straight stretch is one item, and every turn and
change of height or speed is kept, the items' straight legs within CORNER_TOLERANCE_M of the
way-points. Heights are relative to home (the ground below the first way-point, or the
mission's `home`) or, with `export.altitude_reference: terrain`, over the DEM's ground.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from drake_gnc.errors import InputError
from drake_gnc.planning.sorties import way_home
from drake_gnc.planning.waypoints import make_waypoints
from drake_gnc.sim.flight_log import length, read_rows, take

# MAVLink's MAV_CMD, MAV_FRAME, MAV_AUTOPILOT and MAV_TYPE values used here (common.xml).
NAV_WAYPOINT = 16
NAV_LAND = 21
NAV_TAKEOFF = 22
DO_CHANGE_SPEED = 178
DO_SET_ROI_LOCATION = 195
DO_SET_ROI_NONE = 197
FRAME_GLOBAL = 0  # altitude above mean sea level
FRAME_MISSION = 2  # not a position
FRAME_GLOBAL_RELATIVE_ALT = 3  # altitude relative to home
FRAME_GLOBAL_TERRAIN_ALT = 10  # altitude over the ground
AUTOPILOT_PX4 = 12
TYPE_QUADROTOR = 2
SPEED_TYPE_GROUND = 1
# QGroundControl's altitude modes (QGroundControlQmlGlobal::AltMode) of the two frames.
QGC_ALTITUDE_MODE = {FRAME_GLOBAL_RELATIVE_ALT: 1, FRAME_GLOBAL_TERRAIN_ALT: 4}

# A speed change is commanded when the planned speed of a leg at least SPEED_LEG_M long
# differs from the last one by more (a shorter leg, a few seconds of flight, keeps the speed
# in force: an autopilot does not settle to a speed over it anyway).
SPEED_STEP_M_S = 0.1
SPEED_LEG_M = 1.0
# The items' straight legs keep within this of the planned way-points (m).
CORNER_TOLERANCE_M = 0.01
# The take-off climbs this far above the first way-point's height: an autopilot ends a
# take-off within an altitude acceptance of its target (PX4: NAV_MC_ALT_RAD), and should not
# start along the first row below the planned height, nearer the canopy (docs/flying.md).
TAKEOFF_MARGIN_M = 0.5
# Steps (m) at which a leg's height over the DEM is measured for the printed height error.
_HEIGHT_CHECK_STEP_M = 0.25


@dataclass(frozen=True)
class Item:
    """One MAVLink mission item: command, frame, params 1-4, latitude, longitude, altitude.
    A NaN param is the item's "unchanged" (yaw: keep the heading)."""

    command: int
    frame: int
    params: tuple = (0.0, 0.0, 0.0, 0.0)
    lat: float = 0.0
    lon: float = 0.0
    alt: float = 0.0


@dataclass(frozen=True)
class AutopilotMission:
    name: str  # the files' stem: mission or mission_sortie_<k>
    sortie: int | None
    home_lat_lon_amsl: tuple
    items: list
    cruise_speed_m_s: float
    fence_lat_lon: np.ndarray  # (M, 2) the field's boundary, deg
    altitude_reference: str  # home or terrain
    # With heights relative to home: the largest difference (m) between the height over the
    # DEM the items' straight legs fly and altitude_agl (None with the terrain frame).
    max_height_error_m: float | None


def airborne(plan, sortie):
    """Indices of the way-points an autopilot flies in `sortie` (sorties.Sortie): from the top
    of the climb to the top of the descent (the pad and the vertical legs are its own
    take-off and landing)."""
    w = plan.waypoints
    i, j = np.searchsorted(w.t, [sortie.t_takeoff_s, sortie.t_landing_s])
    home = sortie.polyline[0]
    top = float(plan.field.terrain.height(*home)) + plan.mission.altitude_agl_m
    k = np.arange(i, j + 1)
    at_home = np.linalg.norm(w.position[k, :2] - home, axis=1) < 1e-9
    below = w.position[k, 2] < top - 1e-6
    return k[~(at_home & below)]


def _flown_waypoints(plan, sortie):
    """(positions (N, 3), times (N,), home (x, y)) of what one file flies, local frame: one
    sortie's airborne way-points, or the paper's whole flight and the way home from its last
    corner (home below the first way-point)."""
    w, mission = plan.waypoints, plan.mission
    if sortie is not None:
        k = airborne(plan, sortie)
        return w.position[k], w.t[k], np.asarray(sortie.polyline[0], float)
    home = w.position[0, :2].copy()
    leg = way_home(plan.path, plan.field.inflated, home)
    if leg is None:
        raise RuntimeError("no way home from the coverage path's end: the path starts there")
    back = make_waypoints(
        leg,
        plan.field.terrain,
        mission.altitude_agl_m,
        mission.cruise_speed_m_s,
        mission.waypoint_interval_s,
    )
    p = np.vstack([w.position, back.position[1:]])
    t = np.concatenate([w.t, w.t[-1] + back.t[1:]])
    return p, t, home


def _commanded_speeds(planned, legs, cruise):
    """The speed (m/s) in force on each leg: the planned one where a leg at least
    SPEED_LEG_M long changes it by more than SPEED_STEP_M_S, else the last one."""
    out, current = np.empty(len(planned)), cruise
    for k, (v, L) in enumerate(zip(planned, legs, strict=True)):
        if L >= SPEED_LEG_M and abs(v - current) > SPEED_STEP_M_S:
            current = float(v)
        out[k] = current
    return out


def corners(points, tol_m, keep=None):
    """Indices of the vertices of the polyline `points` (N, D) an item list needs: the ends,
    those `keep` marks, and enough others (Ramer-Douglas-Peucker) that every vertex left out
    is within `tol_m` of the polyline through the ones kept, and so the whole polyline is
    (distance to a segment is convex)."""
    n = len(points)
    marked = np.zeros(n, bool) if keep is None else np.asarray(keep, bool).copy()
    marked[[0, -1]] = True
    anchors = np.flatnonzero(marked)
    out = set(anchors.tolist())
    stack = list(zip(anchors[:-1], anchors[1:], strict=True))
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        inner = points[a + 1 : b]
        d = _distance_to_segment(inner, points[a], points[b])
        k = int(np.argmax(d))
        if d[k] > tol_m:
            m = a + 1 + k
            out.add(m)
            stack += [(a, m), (m, b)]
    return np.array(sorted(out))


def _distance_to_segment(p, a, b):
    ab = b - a
    L2 = float(ab @ ab)
    s = np.zeros(len(p)) if L2 == 0.0 else np.clip((p - a) @ ab / L2, 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


def _height_error(plan, p, ground_z):
    """The largest |height over the DEM - altitude_agl| (m) along the straight legs through
    `p` (N, 3; z relative to home's ground, at height `ground_z`)."""
    terrain, agl = plan.field.terrain, plan.mission.altitude_agl_m
    worst = 0.0
    for a, b in zip(p[:-1], p[1:], strict=True):
        n = max(2, math.ceil(np.linalg.norm(b[:2] - a[:2]) / _HEIGHT_CHECK_STEP_M) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        q = a + s * (b - a)
        h = q[:, 2] + ground_z - terrain.height(q[:, 0], q[:, 1])
        worst = max(worst, float(np.abs(h - agl).max()))
    return worst


def autopilot_mission(plan, sortie=None, name="mission") -> AutopilotMission:
    """The mission items of one file: the whole flight, or one sortie's (a battery each)."""
    field, mission = plan.field, plan.mission
    to_wgs = field.georef.to_lon_lat_alt
    p, t, home_xy = _flown_waypoints(plan, sortie)
    ground = float(field.terrain.height(*home_xy))
    reference = mission.export.altitude_reference
    if reference == "terrain":
        frame, h = FRAME_GLOBAL_TERRAIN_ALT, p[:, 2] - field.terrain.height(p[:, 0], p[:, 1])
    else:
        frame, h = FRAME_GLOBAL_RELATIVE_ALT, p[:, 2] - ground
    legs = np.linalg.norm(np.diff(p, axis=0), axis=1)
    speed = _commanded_speeds(legs / np.diff(t), legs, mission.cruise_speed_m_s)
    change = np.zeros(len(p), bool)
    change[1:-1] = speed[1:] != speed[:-1]
    keep = corners(np.column_stack([p[:, :2], h]), CORNER_TOLERANCE_M, change)
    lon_lat = to_wgs(field.to_map(p[keep]))
    home_lon, home_lat, home_h = to_wgs(field.to_map(np.array([*home_xy, ground])))[0]
    sp_lon, sp_lat, sp_h = to_wgs(field.to_map(plan.pointing_target()))[0]
    cruise = mission.cruise_speed_m_s
    items = [
        Item(NAV_TAKEOFF, frame, (0.0, 0.0, 0.0, np.nan), home_lat, home_lon,
             float(h[0]) + TAKEOFF_MARGIN_M),
        Item(DO_SET_ROI_LOCATION, FRAME_GLOBAL_RELATIVE_ALT, lat=sp_lat, lon=sp_lon,
             alt=float(sp_h - home_h)),
        Item(DO_CHANGE_SPEED, FRAME_MISSION, (SPEED_TYPE_GROUND, cruise, -1.0, 0.0)),
    ]  # fmt: skip
    current = cruise
    for n, k in enumerate(keep):
        if n > 0:
            leg = float(speed[keep[n - 1]])  # the legs between two items share a speed
            if leg != current:
                current = leg
                items.append(
                    Item(DO_CHANGE_SPEED, FRAME_MISSION, (SPEED_TYPE_GROUND, leg, -1.0, 0.0))
                )
        lon, lat, _ = lon_lat[n]
        items.append(Item(NAV_WAYPOINT, frame, (0.0, 0.0, 0.0, np.nan), lat, lon, float(h[k])))
    # The last item is above home at mission height: land there (no return-to-launch, which
    # first climbs to the autopilot's return altitude, 60 m on PX4 by default).
    items += [
        Item(DO_SET_ROI_NONE, FRAME_MISSION),
        Item(NAV_LAND, frame, (0.0, 0.0, 0.0, np.nan), home_lat, home_lon, 0.0),
    ]
    error = None
    if reference == "home":
        error = _height_error(plan, np.column_stack([p[keep, :2], h[keep]]), ground)
    edge = np.asarray(field.outline().exterior.coords)
    edge = np.column_stack([edge, np.zeros(len(edge))])
    fence = to_wgs(field.to_map(edge))[:-1, 1::-1]  # (lat, lon), open ring
    return AutopilotMission(
        name,
        None if sortie is None else sortie.index,
        (home_lat, home_lon, home_h),
        items,
        cruise,
        fence,
        reference,
        error,
    )


def autopilot_missions(plan) -> list:
    """One AutopilotMission a file: the flight's, or one a sortie (docs/sorties.md)."""
    if not plan.mission.sorties:
        return [autopilot_mission(plan)]
    if len(plan.sorties) == 1:
        return [autopilot_mission(plan, plan.sorties[0])]
    return [autopilot_mission(plan, s, f"mission_sortie_{s.index}") for s in plan.sorties]


def plan_exports(plan) -> list:
    """The autopilot missions of a georeferenced plan, checked (none for a local map)."""
    if plan.field.georef is None:
        return []
    missions = autopilot_missions(plan)
    check_missions(plan, missions)
    return missions


def check_missions(plan, missions):
    """Refuse (InputError) a file with more items than `export.max_items`."""
    limit = plan.mission.export.max_items
    for m in missions:
        if len(m.items) > limit:
            raise InputError(
                plan.mission.path,
                "export.max_items",
                f"{m.name} needs {len(m.items)} autopilot mission items, more than {limit}: "
                "raise it if the autopilot holds that many, or fly the field in sorties "
                "(`endurance`), a file each",
            )


def export_line(missions) -> str:
    """What `plan` and `fly` print of the exports."""
    counts = ", ".join(str(len(m.items)) for m in missions)
    line = f"autopilot missions: {len(missions)} file(s) of {counts} items"
    m = missions[0]
    if m.altitude_reference == "terrain":
        return line + ", heights over the ground (terrain frame)"
    worst = max(m.max_height_error_m for m in missions)
    return line + f", heights relative to home: at most {worst:.3f} m off altitude_agl"


def _json_number(v):
    return None if isinstance(v, float) and np.isnan(v) else float(v)


def qgc_plan(m: AutopilotMission) -> dict:
    """The QGroundControl plan file's object (its documented format, version 1)."""
    items = []
    for k, it in enumerate(m.items):
        item = {
            "type": "SimpleItem",
            "autoContinue": True,
            "command": it.command,
            "doJumpId": k + 1,
            "frame": it.frame,
            "params": [_json_number(v) for v in (*it.params, it.lat, it.lon, it.alt)],
        }
        if it.frame in QGC_ALTITUDE_MODE:
            item.update(
                {
                    "AltitudeMode": QGC_ALTITUDE_MODE[it.frame],
                    "Altitude": it.alt,
                    "AMSLAltAboveTerrain": None,
                }
            )
        items.append(item)
    position_frame = FRAME_GLOBAL_TERRAIN_ALT if m.altitude_reference == "terrain" else 3
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "drake_gnc",
        "mission": {
            "version": 2,
            "firmwareType": AUTOPILOT_PX4,
            "vehicleType": TYPE_QUADROTOR,
            "globalPlanAltitudeMode": QGC_ALTITUDE_MODE[position_frame],
            "cruiseSpeed": m.cruise_speed_m_s,
            "hoverSpeed": m.cruise_speed_m_s,
            "plannedHomePosition": list(m.home_lat_lon_amsl),
            "items": items,
        },
        "geoFence": {
            "version": 2,
            "circles": [],
            "polygons": [{"version": 1, "inclusion": True, "polygon": m.fence_lat_lon.tolist()}],
        },
        "rallyPoints": {"version": 2, "points": []},
    }


def _wpl_number(v):
    # 8 decimals: 1e-8 deg is about 1 mm (pymavlink's writer keeps 6, some 0.1 m).
    return "NaN" if math.isnan(v) else f"{v:.8f}"


def waypoints_text(m: AutopilotMission) -> str:
    """The `QGC WPL 110` text: item 0 is home (AMSL), then the mission's items; tab-separated
    seq, current, frame, command, params 1-4, latitude, longitude, altitude, autocontinue."""
    lat, lon, amsl = m.home_lat_lon_amsl
    rows = [Item(NAV_WAYPOINT, FRAME_GLOBAL, lat=lat, lon=lon, alt=amsl), *m.items]
    lines = ["QGC WPL 110"]
    for seq, it in enumerate(rows):
        numbers = "\t".join(_wpl_number(v) for v in (*it.params, it.lat, it.lon, it.alt))
        lines.append(f"{seq}\t{int(seq == 0)}\t{it.frame}\t{it.command}\t{numbers}\t1")
    return "\n".join(lines) + "\n"


def mission_features(m: AutopilotMission) -> list:
    """The mission's items with a place (GeoJSON Points, [lon, lat]), and the speed and the
    region of interest in force at each: the same numbers as the mission files."""
    features, speed = [], m.cruise_speed_m_s
    roi = None
    for seq, it in enumerate(m.items, start=1):
        if it.command == DO_CHANGE_SPEED:
            speed = float(it.params[1])
        if it.command in (DO_SET_ROI_LOCATION, DO_SET_ROI_NONE):
            roi = [it.lon, it.lat, it.alt] if it.command == DO_SET_ROI_LOCATION else None
        if it.frame == FRAME_MISSION:
            continue
        yaw = it.params[3]
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [it.lon, it.lat]},
                "properties": {
                    "name": "mission item",
                    "file": m.name,
                    "seq": seq,
                    "command": it.command,
                    "frame": it.frame,
                    "altitude_m": it.alt,
                    "altitude_reference": "home"
                    if it.frame == FRAME_GLOBAL_RELATIVE_ALT
                    else "terrain",
                    "yaw_deg": None if math.isnan(yaw) else yaw,
                    "speed_m_s": speed,
                    "roi": roi,
                },
            }
        )
    return features


def _feature(geometry_type, lon_lat_h, **properties):
    return {
        "type": "Feature",
        "geometry": {"type": geometry_type, "coordinates": np.round(lon_lat_h, 9).tolist()},
        "properties": properties,
    }


def path_geojson(plan, missions=(), log=None, max_points=20000) -> dict:
    """The coverage path, the way-points, the mission files' items and (with a flight's log)
    the flown path, WGS84."""
    field, w = plan.field, plan.waypoints
    to_wgs = plan.field.georef.to_lon_lat_alt
    v = plan.path.vertices
    path = np.column_stack([v, field.terrain.height(v[:, 0], v[:, 1])])
    features = [
        _feature(
            "LineString",
            to_wgs(field.to_map(path)),
            name="coverage path",
            length_m=plan.path.length_m,
        ),
    ]
    points = to_wgs(field.to_map(w.position))
    for k in range(len(w)):
        features.append(
            _feature(
                "Point",
                points[k],
                name="way-point",
                index=k,
                t_s=float(w.t[k]),
                corner=bool(w.corner[k]),
            )
        )
    for m in missions:
        features += mission_features(m)
    if log is not None:
        n = length(log)
        flown = to_wgs(
            field.to_map(take(log, "position", np.arange(0, n, max(n // max_points, 1))))
        )
        t_end = float(read_rows(log, "t", n - 1, n)[0])
        features.append(_feature("LineString", flown, name="flown path", duration_s=t_end))
    return {"type": "FeatureCollection", "features": features}


def write_exports(plan, folder, log=None, missions=None):
    """mission.plan, mission.waypoints and path.geojson into `folder`. A mission flown in
    sorties gets one autopilot mission a battery: `mission_sortie_<k>.plan` and
    `.waypoints` for each, `mission.plan` and `mission.waypoints` being the first's."""
    missions = autopilot_missions(plan) if missions is None else missions
    check_missions(plan, missions)
    for m in missions:
        for name in dict.fromkeys([m.name, "mission" if m.sortie == 1 else m.name]):
            (folder / f"{name}.plan").write_text(json.dumps(qgc_plan(m), indent=2) + "\n")
            (folder / f"{name}.waypoints").write_text(waypoints_text(m))
    (folder / "path.geojson").write_text(json.dumps(path_geojson(plan, missions, log)) + "\n")
