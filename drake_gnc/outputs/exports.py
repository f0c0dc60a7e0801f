"""Files for real flight and for GIS, written for georeferenced missions (docs/georeference.md
[exports]):

- `mission.plan`: a QGroundControl plan (JSON): take-off at home, the region of interest at
  the pointing target S_p, the way-points in WGS84 with altitudes relative to home, speed
  changes where the planned speed changes, return to launch and land; the field's boundary
  as an inclusion geofence.
- `mission.waypoints`: the same mission items as a `QGC WPL 110` text file, written by
  pymavlink's `mavwp` (ArduPilot's Mission Planner and QGroundControl load it).
- `path.geojson`: the coverage path, the way-points and, after a flight, the flown path, in
  WGS84 (RFC 7946), for QGIS.

Home is on the ground below the first way-point.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from drake_gnc.sim.flight_log import length, read_rows, take

# MAVLink's MAV_CMD, MAV_FRAME, MAV_AUTOPILOT and MAV_TYPE values used here (common.xml).
NAV_WAYPOINT = 16
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
DO_CHANGE_SPEED = 178
DO_SET_ROI_LOCATION = 195
DO_SET_ROI_NONE = 197
FRAME_GLOBAL = 0  # altitude above mean sea level
FRAME_MISSION = 2  # not a position
FRAME_GLOBAL_RELATIVE_ALT = 3  # altitude relative to home
AUTOPILOT_PX4 = 12
TYPE_QUADROTOR = 2
SPEED_TYPE_GROUND = 1

# A speed change is commanded when the planned speed differs from the last one by more.
SPEED_STEP_M_S = 0.1


@dataclass(frozen=True)
class Item:
    """One MAVLink mission item: command, frame, params 1-4, latitude, longitude, altitude."""

    command: int
    frame: int
    params: tuple = (0.0, 0.0, 0.0, 0.0)
    lat: float = 0.0
    lon: float = 0.0
    alt: float = 0.0


@dataclass(frozen=True)
class AutopilotMission:
    home_lat_lon_amsl: tuple
    items: list
    cruise_speed_m_s: float
    fence_lat_lon: np.ndarray  # (M, 2) the field's boundary, deg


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


def autopilot_mission(plan, sortie=None) -> AutopilotMission:
    """The plan's way-points as MAVLink mission items (altitudes relative to home): all of
    them, or the airborne ones of one sortie (a mission a battery)."""
    field, w = plan.field, plan.waypoints
    geo = field.georef
    keep = np.arange(len(w)) if sortie is None else airborne(plan, sortie)
    p_local, t_wp = w.position[keep], w.t[keep]
    home_xy = p_local[0, :2] if sortie is None else sortie.polyline[0]
    home_local = np.array([home_xy[0], home_xy[1], 0.0])
    home_local[2] = float(field.terrain.height(home_local[0], home_local[1]))
    to_wgs = geo.to_lon_lat_alt
    lon_lat_h = to_wgs(field.to_map(p_local))
    home_lon, home_lat, home_h = to_wgs(field.to_map(home_local))[0]
    rel = p_local[:, 2] - home_local[2]
    sp_lon, sp_lat, sp_h = to_wgs(field.to_map(plan.pointing_target()))[0]
    speed = plan.mission.cruise_speed_m_s
    items = [
        Item(
            NAV_TAKEOFF,
            FRAME_GLOBAL_RELATIVE_ALT,
            (0.0, 0.0, 0.0, np.nan),
            home_lat,
            home_lon,
            float(rel[0]),
        ),
        Item(
            DO_SET_ROI_LOCATION,
            FRAME_GLOBAL_RELATIVE_ALT,
            lat=sp_lat,
            lon=sp_lon,
            alt=float(sp_h - home_h),
        ),
        Item(DO_CHANGE_SPEED, FRAME_MISSION, (SPEED_TYPE_GROUND, speed, -1.0, 0.0)),
    ]
    current = speed
    for k in range(len(p_local)):
        if k > 0:
            leg = np.linalg.norm(p_local[k] - p_local[k - 1]) / (t_wp[k] - t_wp[k - 1])
            if abs(leg - current) > SPEED_STEP_M_S:
                current = float(leg)
                items.append(
                    Item(DO_CHANGE_SPEED, FRAME_MISSION, (SPEED_TYPE_GROUND, current, -1.0, 0.0))
                )
        lon, lat, _ = lon_lat_h[k]
        items.append(
            Item(
                NAV_WAYPOINT,
                FRAME_GLOBAL_RELATIVE_ALT,
                (0.0, 0.0, 0.0, np.nan),
                lat,
                lon,
                float(rel[k]),
            )
        )
    # Return, and land where the autopilot's return ends above home (ArduPilot's
    # RTL_ALT_FINAL, for one, may leave it hovering there).
    items += [
        Item(DO_SET_ROI_NONE, FRAME_MISSION),
        Item(NAV_RETURN_TO_LAUNCH, FRAME_MISSION),
        Item(NAV_LAND, FRAME_GLOBAL_RELATIVE_ALT, (0.0, 0.0, 0.0, np.nan), home_lat, home_lon),
    ]
    edge = np.asarray(field.outline().exterior.coords)
    edge = np.column_stack([edge, np.zeros(len(edge))])
    fence = to_wgs(field.to_map(edge))[:-1, 1::-1]  # (lat, lon), open ring
    return AutopilotMission((home_lat, home_lon, home_h), items, speed, fence)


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
        if it.frame == FRAME_GLOBAL_RELATIVE_ALT:
            item.update({"AltitudeMode": 1, "Altitude": it.alt, "AMSLAltAboveTerrain": None})
        items.append(item)
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "drake_gnc",
        "mission": {
            "version": 2,
            "firmwareType": AUTOPILOT_PX4,
            "vehicleType": TYPE_QUADROTOR,
            "globalPlanAltitudeMode": 1,  # relative to home, as the items' frame 3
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


def write_waypoints_file(m: AutopilotMission, path):
    """`QGC WPL 110` via pymavlink: item 0 is home (AMSL), then the mission's items."""
    from pymavlink import mavutil, mavwp

    loader = mavwp.MAVWPLoader()
    mission_item = mavutil.mavlink.MAVLink_mission_item_message
    lat, lon, amsl = m.home_lat_lon_amsl
    rows = [Item(NAV_WAYPOINT, FRAME_GLOBAL, lat=lat, lon=lon, alt=amsl), *m.items]
    for seq, it in enumerate(rows):
        p1, p2, p3, p4 = (0.0 if np.isnan(v) else v for v in it.params)
        loader.add(
            mission_item(
                1,
                0,
                seq,
                it.frame,
                it.command,
                int(seq == 0),
                1,
                p1,
                p2,
                p3,
                p4,
                it.lat,
                it.lon,
                it.alt,
            )
        )
    loader.save(str(path))


def _feature(geometry_type, lon_lat_h, **properties):
    return {
        "type": "Feature",
        "geometry": {"type": geometry_type, "coordinates": np.round(lon_lat_h, 9).tolist()},
        "properties": properties,
    }


def path_geojson(plan, log=None, max_points=20000) -> dict:
    """The coverage path, the way-points and (with a flight's log) the flown path, WGS84."""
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
    if log is not None:
        n = length(log)
        flown = to_wgs(
            field.to_map(take(log, "position", np.arange(0, n, max(n // max_points, 1))))
        )
        t_end = float(read_rows(log, "t", n - 1, n)[0])
        features.append(_feature("LineString", flown, name="flown path", duration_s=t_end))
    return {"type": "FeatureCollection", "features": features}


def write_exports(plan, folder, log=None):
    """mission.plan, mission.waypoints and path.geojson into `folder`. A mission flown in
    sorties gets one autopilot mission a battery: `mission_sortie_<k>.plan` and
    `.waypoints` for each, `mission.plan` and `mission.waypoints` being the first's."""
    sorties = plan.sorties if plan.mission.sorties else [None]
    for s in sorties:
        m = autopilot_mission(plan, s)
        names = ["mission"] if s is None or s.index == 1 else []
        if len(sorties) > 1:
            names.append(f"mission_sortie_{s.index}")
        for name in names:
            (folder / f"{name}.plan").write_text(json.dumps(qgc_plan(m), indent=2) + "\n")
            write_waypoints_file(m, folder / f"{name}.waypoints")
    (folder / "path.geojson").write_text(json.dumps(path_geojson(plan, log)) + "\n")
