"""The autopilot and GIS exports of a georeferenced mission (docs/flying.md), each read back
with a parser that is not ours (the `.plan` JSON, pymavlink's WPL loader, shapely, MAVSDK)
and checked against the plan's way-points, the map and the DEM read independently."""

import json
import math

import numpy as np
import pytest
import rasterio
import yaml
from autopilot import FakeAutopilot, free_udp_port
from fields import E0, N0, UTM32, planned, run, shifted_hexagon
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from pyproj import Transformer
from scipy.interpolate import RegularGridInterpolator
from scipy.ndimage import distance_transform_edt
from shapely.geometry import shape

from drake_gnc.errors import InputError
from drake_gnc.outputs.exports import corners, export_line, plan_exports, write_exports
from drake_gnc.outputs.plan_files import write_plan

TO_UTM = Transformer.from_crs("EPSG:4326", UTM32, always_xy=True)
AGL = 2.0  # the hexagon's altitude_agl
TAKEOFF_MARGIN = 0.5  # docs/flying.md: the take-off climbs this far above the first item
POSITIONS = (16, 21, 22)  # NAV_WAYPOINT, NAV_LAND, NAV_TAKEOFF


def _plan(tmp, name, extra="", dem=None):
    """The hexagon in UTM with `extra`, planned in this process and its files written as
    `plan` writes them (test_plan_command_writes_what_the_tests_read checks the command
    writes the same); returns (mission, folder, the export line `plan` prints)."""
    mission = shifted_hexagon(tmp / name, (E0, N0), UTM32, extra=extra, dem=dem)
    out = tmp / f"{name}_out"
    out.mkdir()
    plan = planned(mission)
    missions = plan_exports(plan)
    write_plan(plan, out, missions=missions)
    return mission, out, export_line(missions)


def test_plan_command_writes_what_the_tests_read(paper, tmp_path):
    """`drake-gnc plan`, run as a user runs it, writes the same autopilot and GIS files as the
    in-process planning the other tests read, and prints the same export line."""
    mission = shifted_hexagon(tmp_path / "m", (E0, N0), UTM32)
    r = run("plan", mission, "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    assert paper[2] in r.stdout
    for name in ("mission.plan", "mission.waypoints", "path.geojson", "waypoints.csv"):
        assert (tmp_path / "out" / name).read_bytes() == (paper[1] / name).read_bytes(), name


# Each test writes its own files from the shared plan (fields.planned): the exports run inside
# every test that reads them, so mutation testing runs each of them against the exports.
@pytest.fixture
def paper(tmp_path):
    """The hexagon in UTM flown as the paper flies it: from the first corner, no sorties."""
    return _plan(tmp_path, "paper")


@pytest.fixture
def sorties(tmp_path):
    return _plan(tmp_path, "sorties", "endurance: 150\n")


def _items(out, name="mission"):
    return json.loads((out / f"{name}.plan").read_text())["mission"]["items"]


def _waypoints(out):
    return np.loadtxt(out / "waypoints.csv", delimiter=",", skiprows=1)


def _home(out, name="mission"):
    return json.loads((out / f"{name}.plan").read_text())["mission"]["plannedHomePosition"]


def _local(items, home_amsl, kinds=(16,)):
    """The items of `kinds` as UTM (e, n) and height over the home's ground (N, 3)."""
    p = np.array([i["params"][4:] for i in items if i["command"] in kinds], float)
    e, n = TO_UTM.transform(p[:, 1], p[:, 0])
    return np.column_stack([e, n, p[:, 2] + home_amsl])


def _dist_to_polyline(points, line):
    """Each point's distance (m) to the polyline `line` (brute force over its segments)."""
    a, b = line[:-1][None], line[1:][None]
    p = points[:, None]
    ab = b - a
    s = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[..., None] * ab), axis=-1).min(axis=1)


def _dem(mission):
    """Bilinear heights of the mission's DEM, read with rasterio (pixel centres)."""
    with rasterio.open(mission.parent / "dem.tif") as ds:
        z, t = ds.read(1).astype(float), ds.transform
    e = t.c + (np.arange(z.shape[1]) + 0.5) * t.a
    n = t.f + (np.arange(z.shape[0]) + 0.5) * t.e
    f = RegularGridInterpolator((n[::-1], e), z[::-1], bounds_error=False, fill_value=None)
    return lambda ee, nn: f(np.column_stack([nn, ee]))


def test_mission_plan_has_qgroundcontrols_fields(paper):
    """Every key QGroundControl's plan format documents as required, with its values."""
    plan = json.loads((paper[1] / "mission.plan").read_text())
    assert plan["fileType"] == "Plan" and plan["version"] == 1
    m = plan["mission"]
    for key in ("version", "firmwareType", "vehicleType", "cruiseSpeed", "hoverSpeed", "items",
                "plannedHomePosition", "globalPlanAltitudeMode"):  # fmt: skip
        assert key in m, key
    assert m["version"] == 2 and len(m["plannedHomePosition"]) == 3
    assert m["globalPlanAltitudeMode"] == 1  # relative to home
    assert m["cruiseSpeed"] == yaml.safe_load(paper[0].read_text())["cruise_speed"]
    assert plan["geoFence"]["version"] == 2 and plan["rallyPoints"] == {"version": 2, "points": []}
    for item in m["items"]:
        assert item["type"] == "SimpleItem" and item["autoContinue"] is True
        assert {"autoContinue", "command", "doJumpId", "frame", "params"} <= set(item)
        assert len(item["params"]) == 7
    assert [i["doJumpId"] for i in m["items"]] == list(range(1, len(m["items"]) + 1))
    (poly,) = plan["geoFence"]["polygons"]
    assert poly["inclusion"] is True and len(poly["polygon"]) >= 3 and poly["version"] == 1
    # What `plan` prints: one file of that many items.
    assert f"1 file(s) of {len(m['items'])} items" in paper[2]


def test_no_return_to_launch_home_at_mission_height_and_land(paper):
    """No RETURN_TO_LAUNCH (PX4 climbs to 60 m first): after the last row the mission flies
    home at altitude_agl through the free space (each leg keeps the airframe and safety
    radii from the rows of the map's image) and lands at the take-off point."""
    mission, out, _ = paper
    items, home = _items(out), _home(out)
    commands = [i["command"] for i in items]
    assert 20 not in commands
    assert commands[0] == 22 and commands[-2:] == [197, 21]
    csv = _waypoints(out)
    home_e, home_n = csv[0, 1:3]  # home: the ground below the first way-point
    p = _local(items, home[2])
    land = _local(items, home[2], (21,))[0]
    assert math.hypot(land[0] - home_e, land[1] - home_n) < 0.01
    assert math.hypot(p[-1, 0] - home_e, p[-1, 1] - home_n) < 0.01
    # The way home starts at the last coverage way-point, and keeps altitude_agl.
    k = int(np.argmin(np.hypot(p[:, 0] - csv[-1, 1], p[:, 1] - csv[-1, 2])))
    assert math.hypot(p[k, 0] - csv[-1, 1], p[k, 1] - csv[-1, 2]) < 0.01 and k < len(p) - 1
    back = p[k:]
    dem = _dem(mission)
    np.testing.assert_allclose(back[:, 2] - dem(back[:, 0], back[:, 1]), AGL, atol=0.01)
    ros = yaml.safe_load((mission.parent / "ogm.yaml").read_text())
    img = np.asarray(Image.open(mission.parent / ros["image"]).convert("L"), float) / 255.0
    occupied = (1.0 - img) > ros["occupied_thresh"]
    res = ros["resolution"]
    clearance = distance_transform_edt(~occupied) * res
    e0, n0 = ros["origin"][0], ros["origin"][1]
    for a, b in zip(back[:-1], back[1:], strict=True):
        s = np.linspace(0, 1, max(2, int(np.hypot(*(b - a)[:2]) / 0.02)))[:, None]
        q = a + s * (b - a)
        col = ((q[:, 0] - e0) / res).astype(int)
        row = img.shape[0] - 1 - ((q[:, 1] - n0) / res).astype(int)
        assert clearance[row, col].min() >= 0.435 + 0.3 - res, (a, b)
    # The take-off climbs above the first way-point by the stated margin.
    first = next(i for i in items if i["command"] == 16)
    assert items[0]["params"][6] == pytest.approx(first["params"][6] + TAKEOFF_MARGIN, abs=1e-9)


@pytest.mark.parametrize("case", ["paper", "sorties"])
def test_items_are_the_plans_corners_within_a_centimetre(case, request):
    """The items' legs lie within 1 cm of the planned way-points (both ways, in 3-D), a
    straight stretch is one item (no item between two others on their line, unless the
    speed changes there), and there are no more way-point items than the path's corners
    (waypoints.csv's `corner`: the ground is a plane, so heights change only at corners)."""
    mission, out, _ = request.getfixturevalue(case)
    csv = _waypoints(out)
    n_files = int(csv[:, 11].max()) if case == "sorties" else 1
    for k in range(1, n_files + 1):
        name = f"mission_sortie_{k}" if case == "sorties" else "mission"
        items, home = _items(out, name), _home(out, name)
        p = _local(items, home[2])
        mine = csv[csv[:, 11] == k]
        if case == "sorties":  # the pad and the vertical legs are the take-off and landing
            at_home = np.hypot(*(mine[:, 1:3] - csv[0, 1:3]).T) < 1e-6
            mine = mine[~(at_home & (mine[:, 3] < mine[at_home, 3].max() - 1e-6))]
        wp = mine[:, 1:4]
        assert _dist_to_polyline(wp, p).max() < 0.01
        # (The paper's flight ends at its last corner; the items after it are the way home.)
        last = int(np.argmin(np.linalg.norm(p - wp[-1], axis=1))) if case == "paper" else -1
        covering = p[: len(p) if last < 0 else last + 1]
        assert _dist_to_polyline(covering, wp).max() < 0.01
        assert len(covering) <= mine[:, 10].sum()
        seq = [i["command"] for i in items]
        at = [j for j, c in enumerate(seq) if c == 16]
        for j in range(1, len(at) - 1):
            speed_change = 178 in seq[at[j - 1] : at[j + 1]]
            off = _dist_to_polyline(p[j : j + 1], p[[j - 1, j + 1]])[0]
            assert off > 0.01 or speed_change, j


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 40), st.integers(0, 2**31 - 1), st.floats(0.001, 0.5))
def test_corners_keep_every_dropped_vertex_within_the_tolerance(n, seed, tol):
    """On random 3-D polylines: the ends and the marked vertices are kept, and every vertex
    left out is within `tol` of the polyline through those kept; a straight line with
    noise under tol / 2 keeps only its ends and marks."""
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(size=(n, 3)) * rng.choice([0.01, 1.0], size=(n, 1)), axis=0)
    marks = rng.random(n) < 0.2
    keep = corners(p, tol, marks)
    assert keep[0] == 0 and keep[-1] == n - 1 and set(np.flatnonzero(marks)) <= set(keep)
    assert np.all(np.diff(keep) > 0)
    dropped = np.setdiff1d(np.arange(n), keep)
    if len(dropped):
        assert _dist_to_polyline(p[dropped], p[keep]).max() <= tol + 1e-12
    s = np.sort(rng.random(n))
    line = np.column_stack([s * 10, s * 3, s]) + rng.uniform(-tol / 4, tol / 4, size=(n, 3))
    assert set(corners(line, tol, marks)) == {0, n - 1, *np.flatnonzero(marks)}


def test_a_vertex_exactly_at_the_tolerance_is_left_out():
    """corners' rule pinned: a vertex exactly `tol` off the line through its neighbours is
    within the tolerance (left out), one 1e-9 m further is a corner; without marks the same
    as with none set."""
    tol = 0.5
    for off, want in ((tol, [0, 2]), (tol + 1e-9, [0, 1, 2])):
        p = np.array([[0.0, 0.0, 0.0], [1.0, off, 0.0], [2.0, 0.0, 0.0]])
        assert list(corners(p, tol)) == want
        assert list(corners(p, tol, np.zeros(3, bool))) == want


def test_a_speed_item_comes_where_a_long_enough_leg_changes_the_speed_enough():
    """The speed in force on each leg (docs/flying.md): a leg of at least 1 m whose planned
    speed differs by more than 0.1 m/s from the one in force sets it; a shorter leg, or a
    change of exactly 0.1 m/s, does not."""
    from drake_gnc.outputs.exports import _commanded_speeds

    # From 0 m/s in force (0.1 is exactly 0.1 away, in floating point as on paper).
    planned = [0.1, 0.1 + 1e-6, 0.9, 0.9, 2.0]
    legs = [5.0, 5.0, 1.0 - 1e-9, 1.0, 1.0]
    got = _commanded_speeds(np.array(planned), np.array(legs), 0.0)
    assert got.tolist() == [0.0, 0.1 + 1e-6, 0.1 + 1e-6, 0.9, 2.0]


def test_files_agree_item_by_item(paper):
    """`.plan`, WPL (pymavlink's loader) and GeoJSON (shapely) carry the same items: commands,
    frames, positions, heights, params; a yaw left unset is null in the `.plan`, NaN in WPL
    (never 0, north) and null in GeoJSON; GeoJSON's speed and ROI in force at each item are
    the `.plan`'s."""
    from pymavlink import mavwp

    out = paper[1]
    items = _items(out)
    loader = mavwp.MAVWPLoader()
    assert loader.load(str(out / "mission.waypoints")) == len(items) + 1  # home first
    home = loader.wp(0)  # the .plan's planned home, absolute; the current item
    lat, lon, amsl = json.loads((out / "mission.plan").read_text())["mission"][
        "plannedHomePosition"
    ]
    assert (home.current, home.frame, home.command) == (1, 0, 16)
    assert (home.x, home.y, home.z) == pytest.approx((lat, lon, amsl), abs=1e-8)
    assert all(loader.wp(k).current == 0 for k in range(1, len(items) + 1))
    cruise = json.loads((out / "mission.plan").read_text())["mission"]["cruiseSpeed"]
    features = [
        f
        for f in json.loads((out / "path.geojson").read_text())["features"]
        if f["properties"]["name"] == "mission item"
    ]
    speed, roi, positional = cruise, None, []
    for k, item in enumerate(items, start=1):
        wp = loader.wp(k)
        assert (wp.command, wp.frame) == (item["command"], item["frame"])
        for got, want in zip(
            [wp.param1, wp.param2, wp.param3, wp.param4, wp.x, wp.y, wp.z], item["params"],
            strict=True,
        ):  # fmt: skip
            assert math.isnan(got) if want is None else got == pytest.approx(want, abs=5e-9)
        if item["command"] == 178:
            speed = item["params"][1]
        if item["command"] == 195:
            roi = item["params"][4:7]
        if item["command"] == 197:
            roi = None
        if item["frame"] != 2:
            positional.append((k, item, speed, roi))
    assert len(features) == len(positional)
    for f, (k, item, speed, roi) in zip(features, positional, strict=True):
        props, point = f["properties"], shape(f["geometry"])
        assert props["seq"] == k and props["command"] == item["command"]
        assert point.x == pytest.approx(item["params"][5], abs=1e-12)
        assert point.y == pytest.approx(item["params"][4], abs=1e-12)
        assert props["altitude_m"] == pytest.approx(item["params"][6], abs=1e-12)
        assert props["yaw_deg"] == item["params"][3]
        assert props["speed_m_s"] == pytest.approx(speed, abs=1e-12)
        assert (props["roi"] is None) == (roi is None)
        if roi is not None:  # GeoJSON's order: lon, lat, height
            np.testing.assert_allclose(props["roi"], [roi[1], roi[0], roi[2]], atol=1e-12)
    yaw = [line.split("\t")[7] for line in (out / "mission.waypoints").read_text().splitlines()[2:]]
    commands = [i["command"] for i in items]
    assert all(y == "NaN" for y, c in zip(yaw, commands, strict=True) if c in POSITIONS)


def test_the_geojson_path_and_way_points_are_the_plans(paper):
    """path.geojson (read with shapely, back to UTM with pyproj): the coverage path on the
    ground of the DEM (rasterio's) with its length summed here, every way-point of
    waypoints.csv in order with its time and corner flag; and, given a flight's log, the
    flown path at every `len // max_points`-th sample with the flight's duration."""
    from drake_gnc.outputs.exports import path_geojson

    mission, out, _ = paper
    datum = json.loads((out / "plan.json").read_text())["georeference"]["height_datum_m"]
    features = json.loads((out / "path.geojson").read_text())["features"]

    def named(name):
        return [f for f in features if f["properties"]["name"] == name]

    (path,) = named("coverage path")
    lon, lat, h = np.array(shape(path["geometry"]).coords).T
    e, n = TO_UTM.transform(lon, lat)
    np.testing.assert_allclose(h - datum, _dem(mission)(e, n), atol=0.01)
    length = np.hypot(np.diff(e), np.diff(n)).sum()
    assert path["properties"]["length_m"] == pytest.approx(length, abs=1e-3)
    csv = _waypoints(out)
    points = named("way-point")
    assert len(points) == len(csv)
    for k, (f, row) in enumerate(zip(points, csv, strict=True)):  # 1e-9 deg: 0.1 mm
        p = shape(f["geometry"])
        pe, pn = TO_UTM.transform(p.x, p.y)
        assert math.hypot(pe - row[1], pn - row[2]) < 1e-4
        assert p.z - datum == pytest.approx(row[3], abs=1e-6)
        props = f["properties"]
        assert props["index"] == k and props["t_s"] == pytest.approx(row[0], abs=1e-6)
        assert props["corner"] is bool(row[10])
    plan = planned(mission)
    t = np.linspace(0.0, 9.9, 100)
    position = plan.waypoints.position[0] + np.column_stack([t, 0.5 * t, 0.1 * t])
    got = path_geojson(plan, log={"t": t, "position": position}, max_points=30)
    (flown,) = [f for f in got["features"] if f["properties"]["name"] == "flown path"]
    lon, lat, h = np.array(flown["geometry"]["coordinates"]).T
    want = plan.field.to_map(position[::3])  # 100 // 30: every third sample
    np.testing.assert_allclose(np.column_stack(TO_UTM.transform(lon, lat)), want[:, :2], atol=1e-4)
    np.testing.assert_allclose(h - datum, want[:, 2], atol=1e-9)
    assert flown["properties"]["duration_s"] == 9.9
    write_exports(plan, out, log={"t": t, "position": position})  # as `fly` writes them
    again = json.loads((out / "path.geojson").read_text())["features"]
    (flown,) = [f for f in again if f["properties"]["name"] == "flown path"]
    assert len(flown["geometry"]["coordinates"]) == 100  # under max_points: every sample


def test_each_item_is_what_docs_flying_md_says(paper):
    """The `.plan`'s items by docs/flying.md, each command's params written out here: the
    take-off at home (pyproj's latitude and longitude of waypoints.csv's first row), the ROI,
    the cruise speed (ground speed, throttle unchanged), the way-points (no hold, no radii, yaw
    NaN), ROI off, the landing at home on its ground; every later speed change a new,
    positive ground speed; the geofence the field's edge, an open (lat, lon) ring holding
    every way-point, of the area of the map's field (its free cells with the rows inside)."""
    from scipy.ndimage import binary_fill_holes
    from shapely.geometry import Point, Polygon

    mission, out, _ = paper
    plan = json.loads((out / "mission.plan").read_text())
    items = plan["mission"]["items"]
    csv = _waypoints(out)
    to_wgs = Transformer.from_crs(UTM32, "EPSG:4326", always_xy=True)
    home_lon, home_lat = to_wgs.transform(csv[0, 1], csv[0, 2])
    nav = [0.0, 0.0, 0.0, None]
    assert [i["command"] for i in items[:3]] == [22, 195, 178]
    take, _, speed = items[:3]
    assert take["frame"] == 3 and take["params"][:4] == nav
    np.testing.assert_allclose(take["params"][4:6], [home_lat, home_lon], atol=1e-9)
    cruise = yaml.safe_load(mission.read_text())["cruise_speed"]
    assert (speed["frame"], speed["params"]) == (2, [1, cruise, -1, 0, 0, 0, 0])
    current = cruise
    for i in items[3:-2]:
        if i["command"] == 16:
            assert i["frame"] == 3 and i["params"][:4] == nav
        elif i["command"] == 178:
            v = i["params"][1]
            assert i["params"][:1] + i["params"][2:] == [1, -1, 0, 0, 0, 0]
            assert v > 0 and v != current
            current = v
    roi_off, land = items[-2:]
    assert (roi_off["command"], roi_off["frame"], roi_off["params"]) == (197, 2, [0] * 7)
    assert (land["command"], land["frame"]) == (21, 3) and land["params"][:4] == nav
    np.testing.assert_allclose(land["params"][4:], [home_lat, home_lon, 0.0], atol=1e-9)
    (poly,) = plan["geoFence"]["polygons"]
    ring = np.array(poly["polygon"], float)
    assert ring.shape[1] == 2 and tuple(ring[0]) != tuple(ring[-1])  # open
    fence = Polygon(np.column_stack(TO_UTM.transform(ring[:, 1], ring[:, 0])))
    assert all(fence.contains(Point(e, n)) for e, n in csv[:, 1:3])
    ros = yaml.safe_load((mission.parent / "ogm.yaml").read_text())
    img = np.asarray(Image.open(mission.parent / ros["image"]).convert("L"), float) / 255.0
    field = binary_fill_holes((1.0 - img) <= ros["free_thresh"])
    assert fence.area == pytest.approx(field.sum() * ros["resolution"] ** 2, rel=0.01)


def test_roi_lands_on_the_known_target(tmp_path):
    """DO_SET_ROI_LOCATION is at the pointing target given in UTM: its latitude and
    longitude are pyproj's for that point, its height the target's over the home's ground,
    in all three files."""
    e, n, z = E0 + 10.0, N0 + 6.0, 1.25
    mission, out, _ = _plan(tmp_path, "roi", f"pointing_target: [{e!r}, {n!r}, {z!r}]\n")
    lon, lat = Transformer.from_crs(UTM32, "EPSG:4326", always_xy=True).transform(e, n)
    home_ground = _waypoints(out)[0, 3] - AGL
    (roi,) = [i for i in _items(out) if i["command"] == 195]
    assert roi["frame"] == 3
    np.testing.assert_allclose(roi["params"][4:6], [lat, lon], atol=1e-9)  # about 0.1 mm
    assert roi["params"][6] == pytest.approx(z - home_ground, abs=1e-6)
    wpl = [line.split("\t") for line in (out / "mission.waypoints").read_text().splitlines()[1:]]
    (row,) = [r for r in wpl if r[3] == "195"]
    np.testing.assert_allclose(
        [float(v) for v in row[8:11]], [lat, lon, z - home_ground], atol=1e-8
    )
    gj = json.loads((out / "path.geojson").read_text())["features"]
    rois = {tuple(f["properties"]["roi"]) for f in gj if f["properties"].get("roi")}
    assert len(rois) == 1
    np.testing.assert_allclose(rois.pop(), [lon, lat, z - home_ground], atol=1e-9)


def test_max_items_is_a_limit_at_the_count(paper, tmp_path):
    """A mission of N items plans with `export.max_items: N` and is refused with N - 1,
    naming the key and the count (in process: the rule itself)."""
    n = len(_items(paper[1]))
    mission, out, _ = _plan(tmp_path, "at", f"export: {{max_items: {n}}}\n")
    assert len(_items(out)) == n
    mission = shifted_hexagon(
        tmp_path / "over", (E0, N0), UTM32, f"export: {{max_items: {n - 1}}}\n"
    )
    with pytest.raises(InputError) as e:
        plan_exports(planned(mission))
    assert (e.value.file, e.value.key) == (str(mission), "export.max_items")
    assert f"needs {n} " in e.value.message and f"more than {n - 1}" in e.value.message


def test_a_mission_over_max_items_is_refused_by_the_command(paper, tmp_path):
    """The same refusal as `plan` gives it: exit 2, one line naming the file, the key and the
    count, no output folder."""
    n = len(_items(paper[1]))
    mission = shifted_hexagon(
        tmp_path / "over", (E0, N0), UTM32, f"export: {{max_items: {n - 1}}}\n"
    )
    r = run("plan", mission, "--out", tmp_path / "over_out")
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"error: {mission}: export.max_items: ")
    assert f"needs {n} " in line and f"more than {n - 1}" in line
    assert not (tmp_path / "over_out").exists()


@pytest.mark.parametrize(
    "section, message",
    [
        ("{max_items: 9}", "export.max_items: must be >= 10"),
        ("{max_items: 100.5}", "export.max_items: expected a whole number, got 100.5"),
        ("{altitude_reference: sea}", "export.altitude_reference: must be one of home, terrain"),
        ("{max_item: 100}", "export.max_item: unknown key"),
    ],
)
def test_bad_export_keys(tmp_path, section, message):
    mission = shifted_hexagon(tmp_path / "m", (E0, N0), UTM32, f"export: {section}\n")
    r = run("plan", mission, "--out", tmp_path / "out")
    assert r.returncode == 2 and r.stderr.strip() == f"error: {mission}: {message}"
    assert not (tmp_path / "out").exists()


def _bowl(e, n):
    return 0.01 * ((e - E0 - 12.0) ** 2 + (n - N0 - 6.0) ** 2) + 300.0


def test_altitude_reference_on_a_curved_field(tmp_path):
    """On a bowl-shaped ground: relative to home, the items' straight legs drift off
    altitude_agl over the ground, and `plan` prints the largest drift, which is measured
    here on the bowl itself; with `terrain` every item is in the terrain frame at
    altitude_agl (the take-off at altitude_agl plus the margin)."""
    mission, out, stdout = _plan(tmp_path, "home", dem=_bowl)
    items, home = _items(out), _home(out)
    p = _local(items, home[2])
    worst = 0.0
    for a, b in zip(p[:-1], p[1:], strict=True):
        s = np.linspace(0.0, 1.0, 200)[:, None]
        q = a + s * (b - a)
        worst = max(worst, float(np.abs(q[:, 2] - _bowl(q[:, 0], q[:, 1]) - AGL).max()))
    (line,) = [x for x in stdout.splitlines() if x.startswith("autopilot missions:")]
    printed = float(line.split("at most ")[1].split(" m")[0])
    assert worst > 0.003  # the bowl is curved enough to matter
    assert printed == pytest.approx(worst, abs=0.003)
    _, out_t, stdout_t = _plan(
        tmp_path, "terrain", "export: {altitude_reference: terrain}\n", _bowl
    )
    terrain = _items(out_t)
    assert "terrain frame" in stdout_t
    assert (
        json.loads((out_t / "mission.plan").read_text())["mission"]["globalPlanAltitudeMode"] == 4
    )
    for i in terrain:
        if i["command"] in POSITIONS:
            assert i["frame"] == 10
    alts = [i["params"][6] for i in terrain if i["command"] == 16]
    np.testing.assert_allclose(alts, AGL, atol=1e-6)
    assert terrain[0]["params"][6] == pytest.approx(AGL + TAKEOFF_MARGIN)
    assert len(terrain) <= len(items)


def test_sorties_export_one_autopilot_mission_a_battery(sorties):
    """With `endurance`, each sortie is its own mission (mission_sortie_<k>.plan, mission.plan
    the first's): take-off at home above the flight height, no return-to-launch, the last
    item above home at the flight height, then landing at home."""
    _, out, _ = sorties
    csv = _waypoints(out)
    n = int(csv[:, 11].max())
    assert n >= 2
    assert (out / "mission.plan").read_text() == (out / "mission_sortie_1.plan").read_text()
    home = csv[0, 1:3]
    for k in range(1, n + 1):
        items = _items(out, f"mission_sortie_{k}")
        commands = [i["command"] for i in items]
        assert commands[0] == 22 and commands[-2:] == [197, 21] and 20 not in commands
        assert items[0]["params"][6] == pytest.approx(AGL + TAKEOFF_MARGIN, abs=1e-6)
        p = _local(items, _home(out, f"mission_sortie_{k}")[2])
        assert np.hypot(*(p[-1, :2] - home)) < 0.01
        for item in (items[0], items[-1]):
            e, n_ = TO_UTM.transform(item["params"][5], item["params"][4])
            assert np.hypot(e - home[0], n_ - home[1]) < 0.01


def _mavsdk_upload(path, importer):
    """The items MAVSDK imports from `path` and the fake autopilot received in the upload."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission_raw.mission_raw import MissionRaw

    port = free_udp_port()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    fake = None
    try:
        assert int(sdk.add_any_connection(f"udpin://127.0.0.1:{port}")) == 0  # SUCCESS
        fake = FakeAutopilot(port)
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK did not see the fake autopilot"
        mission_raw = MissionRaw(system)
        imported = getattr(mission_raw, importer)(str(path)).mission_items
        mission_raw.upload_mission(imported)
        assert fake.uploaded.wait(10.0)
        return imported, [fake.items[k] for k in range(len(fake.items))]
    finally:
        if fake is not None:
            fake.close()
        sdk.destroy()


def _same(uploaded, command, frame, params, lat, lon, alt):
    assert (uploaded.command, uploaded.frame) == (command, frame)
    for got, want in zip(
        [uploaded.param1, uploaded.param2, uploaded.param3, uploaded.param4], params, strict=True
    ):
        assert (
            math.isnan(got)
            if want is None or math.isnan(want)
            else got == pytest.approx(want, rel=1e-6, abs=1e-6)
        )
    if frame != 2:
        assert (uploaded.x, uploaded.y) == (round(lat * 1e7), round(lon * 1e7))
        assert uploaded.z == pytest.approx(alt, abs=1e-5)  # float32 on the wire


def test_mavsdk_imports_the_files_and_uploads_them_to_an_autopilot(sorties):
    """MAVSDK imports `mission.plan` and `mission.waypoints` and uploads them to a fake
    autopilot (pymavlink, the MAVLink mission protocol): every item it received is the
    file's, in order."""
    from pymavlink import mavwp

    out = sorties[1]
    items = _items(out)
    imported, got = _mavsdk_upload(out / "mission.plan", "import_qgroundcontrol_mission")
    assert len(imported) == len(got) == len(items)
    for g, item in zip(got, items, strict=True):
        _same(g, item["command"], item["frame"], item["params"][:4], *item["params"][4:])
    assert [g.seq for g in got] == list(range(len(items)))
    loader = mavwp.MAVWPLoader()
    n = loader.load(str(out / "mission.waypoints"))
    imported, got = _mavsdk_upload(out / "mission.waypoints", "import_mission_planner_mission")
    assert len(got) == n  # home first, as ArduPilot keeps it
    for k, g in enumerate(got):
        w = loader.wp(k)
        _same(g, w.command, w.frame, [w.param1, w.param2, w.param3, w.param4], w.x, w.y, w.z)
