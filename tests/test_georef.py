"""Georeferenced missions: CRS and local frame, DEM reprojection, fields from vector data,
and the autopilot and GIS exports, each checked with pyproj / pymavlink / shapely
independently of the code that wrote them."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import shapely
from fields import E0, N0, UTM32, run, shifted_hexagon
from PIL import Image
from pyproj import CRS, Geod, Transformer
from shapely.geometry import LineString, Polygon

from drake_gnc.config import load_mission
from drake_gnc.planning.plan import plan_mission
from drake_gnc.world.dem import write_dem
from drake_gnc.world.field import load_field

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def utm_plan(tmp_path_factory):
    """`drake-gnc plan` of the hexagon placed at UTM coordinates (its DEM tagged UTM)."""
    tmp = tmp_path_factory.mktemp("utm")
    mission = shifted_hexagon(tmp / "sc", (E0, N0), UTM32)
    out = tmp / "out"
    r = run("plan", mission, "--out", out)
    assert r.returncode == 0, r.stderr
    return mission, out


def _waypoints(out):
    return np.loadtxt(out / "waypoints.csv", delimiter=",", skiprows=1)


def test_utm_offset_gives_the_local_frames_trajectory(tmp_path, utm_plan):
    """The same field at UTM coordinates plans the same trajectory, to 1e-6 m, as at the
    map frame's origin: the planner works in a local frame."""
    local = tmp_path / "local"
    r = run("plan", shifted_hexagon(tmp_path / "sc", (0.0, 0.0)), "--out", local)
    assert r.returncode == 0, r.stderr
    a, b = np.load(local / "trajectory.npz"), np.load(utm_plan[1] / "trajectory.npz")
    shift = np.array([E0, N0, 0.0])
    np.testing.assert_allclose(b["X"][:, :3] - shift, a["X"][:, :3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(b["X"][:, 3:], a["X"][:, 3:], rtol=0, atol=1e-6)
    np.testing.assert_allclose(b["Y"][:, :3] - shift, a["Y"][:, :3], rtol=0, atol=1e-6)
    wa, wb = _waypoints(local), _waypoints(utm_plan[1])
    wb[:, 1:4] -= shift
    np.testing.assert_allclose(wb, wa, rtol=0, atol=1e-6)


def test_origin_lla_is_a_local_level_frame(tmp_path):
    """With `origin_lla`, map (x, y) is east and north of that point: the exported way-points'
    geodesic distance and azimuth from it (pyproj's Geod) are hypot(x, y) and atan2(x, y)."""
    lat0, lon0, alt0 = 44.7, 8.05, 250.0
    mission = shifted_hexagon(
        tmp_path / "sc", (0.0, 0.0), extra=f"origin_lla: [{lat0}, {lon0}, {alt0}]\n"
    )
    out = tmp_path / "out"
    r = run("plan", mission, "--out", out)
    assert r.returncode == 0, r.stderr
    plan = json.loads((out / "mission.plan").read_text())
    features = json.loads((out / "path.geojson").read_text())["features"]
    wps = [f["geometry"]["coordinates"] for f in features if f["properties"]["name"] == "way-point"]
    wps = np.array(wps)[:, [1, 0, 2]]  # (lat, lon, h)
    csv = _waypoints(out)
    assert len(wps) == len(csv)
    az, _, dist = Geod(ellps="WGS84").inv(
        np.full(len(wps), lon0), np.full(len(wps), lat0), wps[:, 1], wps[:, 0]
    )
    np.testing.assert_allclose(dist, np.hypot(csv[:, 1], csv[:, 2]), atol=1e-3)
    bearing = np.degrees(np.arctan2(csv[:, 1], csv[:, 2]))
    # Across the bearing, to a millimetre (path.geojson keeps 1e-9 deg, about 0.1 mm).
    across = dist * np.angle(np.exp(1j * np.radians(az - bearing)))
    np.testing.assert_allclose(across, 0, atol=1e-3)
    # Heights: map z above alt0; plannedHomePosition is AMSL.
    home = plan["mission"]["plannedHomePosition"]
    np.testing.assert_allclose(home[2], alt0 + csv[0, 3] - 2.0, atol=1e-6)


def _plane(e, n):
    return 0.05 * (e - E0) - 0.03 * (n - N0) + 300.0


def test_dem_in_wgs84_is_reprojected_to_the_missions_crs(tmp_path):
    """A plane sampled on a WGS84 grid (degrees) and the same plane on a UTM grid give the
    same ground under the map (the reprojection is bilinear, exact on a plane up to the
    projection's curvature over a pixel)."""
    mission = shifted_hexagon(tmp_path / "sc", (E0, N0), UTM32)
    to_wgs = Transformer.from_crs(UTM32, "EPSG:4326", always_xy=True)
    to_utm = Transformer.from_crs("EPSG:4326", UTM32, always_xy=True)
    lon0, lat0 = to_wgs.transform(E0 - 10.0, N0 + 25.0)  # north-west corner, beyond the map
    dlon, dlat = 6e-6, 4.5e-6  # about 0.5 m
    lon = lon0 + (np.arange(200) + 0.5) * dlon
    lat = lat0 - (np.arange(200) + 0.5) * dlat
    LON, LAT = np.meshgrid(lon, lat)
    write_dem(
        tmp_path / "sc" / "dem.tif",
        _plane(*to_utm.transform(LON, LAT)),
        lon0,
        lat0,
        dlon,
        crs="EPSG:4326",
        pixel_height=dlat,
    )
    field = load_field(load_mission(mission))
    g = field.grid
    i, j = np.mgrid[0 : g.shape[0] : 7, 0 : g.shape[1] : 7]
    x, y = g.cell_centres(i.ravel(), j.ravel())
    e, n = x + field.frame_origin[0], y + field.frame_origin[1]
    np.testing.assert_allclose(field.terrain.height(x, y), _plane(e, n), atol=2e-3)


def test_geographic_dem_without_georeference_is_refused(tmp_path):
    d = tmp_path / "sc"
    mission = shifted_hexagon(d, (0.0, 0.0))
    write_dem(d / "dem.tif", np.zeros((50, 50)), 7.9, 44.7, 1e-5, crs="EPSG:4326")
    r = run("plan", mission, "--out", tmp_path / "out")
    assert r.returncode == 2 and ": crs: the DEM is in degrees" in r.stderr, r.stderr


def _cell_centre_grid(boundary, rows, res, origin, shape):
    """Free cells by shapely's point-in-polygon at each centre: inside the boundary, outside
    every row's canopy (an independent rasteriser)."""
    h, w = shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    pts = shapely.points(origin[0] + (jj + 0.5) * res, origin[1] + (ii + 0.5) * res)
    free = shapely.contains(boundary, pts)
    for line, width in rows:
        free &= ~shapely.contains(line.buffer(width / 2, cap_style="flat"), pts)
    return free


def _block(offset):
    boundary = Polygon([(0, 0), (18.3, -1.2), (21.0, 9.7), (2.4, 12.1)])
    rows = [
        (LineString([(3.0 + k * 0.4, 2.0 + 2.5 * k), (17.0 + k * 0.2, 1.5 + 2.5 * k)]), w)
        for k, w in enumerate((0.6, 0.5, 0.7, 0.6))
    ]
    move = shapely.affinity.translate
    return move(boundary, *offset), [(move(line, *offset), w) for line, w in rows]


def _write_geojson(path, boundary, rows, crs, canopy=True):
    import pyogrio.raw

    geoms = [boundary, *(line for line, _ in rows)]
    widths = np.array([np.nan, *(w for _, w in rows)])
    pyogrio.raw.write(
        path,
        shapely.to_wkb(np.array(geoms)),
        field_data=[widths] if canopy else [],
        fields=["canopy_width"] if canopy else [],
        crs=crs,
        driver="GeoJSON",
        geometry_type="Unknown",
    )


def test_geojson_field_rasterises_as_its_png_twin(tmp_path):
    """The vector field, rasterised, equals a PNG painted from the same geometry by a
    point-in-polygon test at every cell centre, with the same origin and cells."""
    res = 0.05
    boundary, rows = _block((E0 + 0.013, N0 + 0.027))  # bounds off the cell edges
    # The grid spans the boundary's bounds on whole multiples of the resolution.
    x0, y0 = (float(v) for v in np.floor(np.array(boundary.bounds[:2]) / res) * res)
    w = int(np.ceil((boundary.bounds[2] - x0) / res))
    h = int(np.ceil((boundary.bounds[3] - y0) / res))
    free = _cell_centre_grid(boundary, rows, res, (x0, y0), (h, w))
    png = tmp_path / "png"
    png.mkdir()
    Image.fromarray(np.where(free, 254, 0).astype(np.uint8)[::-1]).save(png / "ogm.png")
    (png / "ogm.yaml").write_text(
        f"image: ogm.png\nresolution: {res}\norigin: [{x0!r}, {y0!r}, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    (png / "mission.yaml").write_text(f"map: ogm.yaml\ncrs: {UTM32}\n")
    vec = tmp_path / "vec"
    vec.mkdir()
    _write_geojson(vec / "block.geojson", boundary, rows, UTM32)
    (vec / "mission.yaml").write_text(
        f"field: block.geojson\ncrs: {UTM32}\nfield_resolution: {res}\n"
    )
    a = load_field(load_mission(png / "mission.yaml"))
    b = load_field(load_mission(vec / "mission.yaml"))
    assert a.grid.free.shape == b.grid.free.shape
    np.testing.assert_array_equal(a.grid.free, b.grid.free)
    np.testing.assert_array_equal(a.frame_origin, b.frame_origin)
    np.testing.assert_array_equal(a.grid.origin, b.grid.origin)


def test_geojson_in_wgs84_is_projected_into_the_missions_crs(tmp_path):
    """The same block written in WGS84 degrees (RFC 7946) rasterises to the UTM one's grid but
    for cells whose centres lie within a millimetre of an edge."""
    boundary, rows = _block((E0 + 0.013, N0 + 0.027))
    to_wgs = Transformer.from_crs(UTM32, "EPSG:4326", always_xy=True)

    def wgs(g):
        return shapely.transform(g, lambda xy: np.column_stack(to_wgs.transform(*xy.T)))

    for name, b, r, crs in (
        ("utm", boundary, rows, UTM32),
        ("wgs", wgs(boundary), [(wgs(line), w) for line, w in rows], "EPSG:4326"),
    ):
        d = tmp_path / name
        d.mkdir()
        _write_geojson(d / "block.geojson", b, r, crs)
        (d / "mission.yaml").write_text(f"field: block.geojson\ncrs: {UTM32}\n")
    a = load_field(load_mission(tmp_path / "utm" / "mission.yaml"))
    b = load_field(load_mission(tmp_path / "wgs" / "mission.yaml"))
    differ = np.argwhere(a.grid.free != b.grid.free)
    x, y = a.grid.cell_centres(differ[:, 0], differ[:, 1])
    edges = shapely.union_all(
        [boundary.boundary, *(ln.buffer(w / 2, cap_style="flat").boundary for ln, w in rows)]
    )
    near = shapely.distance(edges, shapely.points(x + a.frame_origin[0], y + a.frame_origin[1]))
    assert len(differ) < 20 and (near < 1e-3).all()


def test_north_arrow_follows_the_meridian_convergence():
    """West of UTM 32's central meridian (9 E) true north leans east of grid north by about
    (9 - lon) sin(lat) deg (the convergence's first-order formula)."""
    from drake_gnc.world.georef import Georeference, projected_crs

    geo = Georeference(projected_crs(UTM32, "m", "crs"))
    for lon, lat in ((8.0, 44.7), (7.2, 46.0), (10.5, 45.0)):
        x, y = geo.from_lon_lat(lon, lat)
        expected = (lon - 9.0) * np.sin(np.radians(lat))
        assert abs(geo.north_deg(float(x), float(y)) - expected) < 0.01


def test_flight_writes_the_flown_path_in_wgs84(tmp_path):
    """After `fly`, path.geojson holds the flown path, which converted back (pyproj) is the
    log's position; log.npz and waypoints.csv are in the map frame (CRS coordinates)."""
    from drake_gnc.outputs.flight_folder import fly

    out = tmp_path / "out"
    fly(ROOT / "maps" / "curved_block" / "mission.yaml", out, t_final=6.0)
    gj = json.loads((out / "path.geojson").read_text())
    names = [f["properties"]["name"] for f in gj["features"]]
    assert names[0] == "coverage path" and names[-1] == "flown path"
    assert names.count("way-point") == len(_waypoints(out))
    flown = np.array(gj["features"][-1]["geometry"]["coordinates"])
    e, n = Transformer.from_crs("EPSG:4326", UTM32, always_xy=True).transform(*flown[:, :2].T)
    log = np.load(out / "log.npz")
    assert abs(log["position"][0, 0] - 416050) < 100 and abs(log["position"][0, 1] - 4940230) < 100
    assert len(flown) == len(log["t"])
    np.testing.assert_allclose(np.column_stack([e, n]), log["position"][:, :2], atol=1e-3)
    csv = _waypoints(out)
    np.testing.assert_allclose(log["reference_position"][0], csv[0, 1:4], atol=1e-6)
    assert CRS.from_user_input(json.loads((out / "plan.json").read_text())["georeference"]["crs"])


BAD_FIELD = '{"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": '


@pytest.mark.parametrize(
    "mission,files,key",
    [
        ("map: ogm.yaml\ncrs: EPSG:99999\n", {}, "crs"),
        ("map: ogm.yaml\ncrs: EPSG:4326\n", {}, "crs"),
        ("map: ogm.yaml\ncrs: not a crs\n", {}, "crs"),
        ("map: ogm.yaml\ncrs: EPSG:32632\norigin_lla: [44, 8, 0]\n", {}, "origin_lla"),
        ("map: ogm.yaml\norigin_lla: [95, 8, 0]\n", {}, "origin_lla[0]"),
        ("map: ogm.yaml\nfield: f.geojson\ncrs: EPSG:32632\n", {}, "field"),
        ("field: f.geojson\n", {"f.geojson": b"{}"}, "field"),
        ("field: f.geojson\ncrs: EPSG:32632\n", {"f.geojson": BAD_FIELD.encode()}, "(file)"),
        ("field: nope.geojson\ncrs: EPSG:32632\n", {}, "(file)"),
    ],
)
def test_bad_georeferenced_input(tmp_path, mission, files, key):
    d = tmp_path / "sc"
    shutil.copytree(ROOT / "maps" / "flat_rectangle", d)
    (d / "mission.yaml").write_text(mission)
    for name, content in files.items():
        (d / name).write_bytes(content)
    r = run("plan", d / "mission.yaml", "--out", tmp_path / "out")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert f": {key}:" in lines[0], lines[0]
    assert not (tmp_path / "out").exists()


def test_bad_vector_features(tmp_path):
    """A field without a boundary, a point feature, a negative canopy width: exit 2."""
    boundary, rows = _block((E0, N0))
    cases = {
        "rows only": ([line for line, _ in rows], None, "(features)"),
        "a point": ([boundary, shapely.Point(E0 + 5, N0 + 5)], None, "features[1]"),
        "negative width": ([boundary, rows[0][0]], [np.nan, -0.5], "features[1].canopy_width"),
    }
    for k, (geoms, widths, key) in enumerate(cases.values()):
        import pyogrio.raw

        d = tmp_path / f"c{k}"
        d.mkdir()
        pyogrio.raw.write(
            d / "f.geojson",
            shapely.to_wkb(np.array(geoms)),
            field_data=[] if widths is None else [np.array(widths)],
            fields=[] if widths is None else ["canopy_width"],
            crs=UTM32,
            driver="GeoJSON",
            geometry_type="Unknown",
        )
        (d / "mission.yaml").write_text(f"field: f.geojson\ncrs: {UTM32}\n")
        r = run("plan", d / "mission.yaml", "--out", d / "out")
        assert r.returncode == 2 and f": {key}:" in r.stderr, r.stderr


def test_dem_that_misses_the_field_after_reprojection(tmp_path):
    d = tmp_path / "sc"
    mission = shifted_hexagon(d, (E0, N0), UTM32)
    lon, lat = Transformer.from_crs(UTM32, "EPSG:4326", always_xy=True).transform(E0, N0)
    write_dem(d / "dem.tif", np.zeros((20, 20)), lon, lat, 1e-5, crs="EPSG:4326")  # too small
    r = run("plan", mission, "--out", tmp_path / "out")
    assert r.returncode == 2 and ": extent: " in r.stderr and "reprojection" in r.stderr, r.stderr


def test_plan_without_georeference_writes_no_geographic_files(tmp_path):
    out = tmp_path / "out"
    assert (
        run("plan", ROOT / "maps" / "flat_rectangle" / "mission.yaml", "--out", out).returncode == 0
    )
    assert not {"mission.plan", "mission.waypoints", "path.geojson"} & {
        p.name for p in out.iterdir()
    }
    assert json.loads((out / "plan.json").read_text())["georeference"] is None


def test_plan_mission_obstacle_in_crs_coordinates(utm_plan):
    """Obstacles are given in the CRS and used in the local frame."""
    plan = plan_mission(load_mission(utm_plan[0]))
    (ob,) = plan.obstacles()
    origin = plan.field.frame_origin
    assert abs(ob.x + origin[0] - (E0 + 12.0)) < 1e-9 and abs(ob.y + origin[1] - (N0 + 3.0)) < 1e-9
