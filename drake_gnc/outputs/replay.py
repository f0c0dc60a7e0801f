"""`replay.html`: the flight as a Meshcat recording, saved with Drake's static HTML export.

The visualiser stays out of the simulation loop: after the flight, a small diagram holding
only the quadrotor's rigid body (plant + SceneGraph + MeshcatVisualizer) is posed from the
log at `fps` frames per second while Meshcat records; three.js interpolates in between. The
static scene (terrain from the DEM, vine rows from the map, obstacles, way-points, planned
path, S_p) is set once; the flown path is a trail drawn as it is flown, and the lidar's
returns off the obstacles (realistic sensors) appear when they were seen. A marker scaled to
the field keeps the vehicle in sight on a block, and a readout under the legend gives the
time, speed and tracking error of the frame shown. The file plays offline: Drake inlines
the viewer.
"""

from __future__ import annotations

import gc
import html
import json

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.geometry import (
    Cylinder,
    GeometryInstance,
    MakePhongIllustrationProperties,
    Meshcat,
    MeshcatParams,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Rgba,
    Role,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.perception import PointCloud
from pydrake.systems.framework import DiagramBuilder
from scipy import ndimage

from drake_gnc.signals import PLANT_STATE
from drake_gnc.sim.diagram import lidar_period_s
from drake_gnc.sim.flight_log import length, read_rows, rows_at, sortie_rows, take
from drake_gnc.systems.perception import (
    World,
    beam_directions,
    explained_by_maps,
    lidar_scan,
    scan_counter,
)
from drake_gnc.systems.plant import add_rigid_body

VINE_HEIGHT_M = 1.6  # drawn height of the canopy (the map is 2D)
TERRAIN_RGBA = Rgba(0.55, 0.75, 0.35, 1.0)  # the browser test looks for this green
VINE_RGBA = Rgba(0.12, 0.38, 0.10, 1.0)
OBSTACLE_RGBA = Rgba(0.8, 0.4, 0.1, 1)
WAYPOINT_RGBA = Rgba(0.95, 0.85, 0.1, 1)
PLANNED_RGBA = Rgba(0.1, 0.3, 0.9, 1)
FLOWN_RGBA = Rgba(0.9, 0.1, 0.1, 1)
POINTING_RGBA = Rgba(0.9, 0.1, 0.6, 1)
MARKER_RGBA = Rgba(1.0, 0.45, 0.0, 0.6)
LIDAR_RGBA = Rgba(0.0, 0.8, 0.95, 1)

MARKER_SHARE = 0.01  # the marker's radius, of the field's longer side
TRAIL_S = 2.0  # the trail's lines: one a TRAIL_S of flight, 200 to 2000 of them
READOUT_HZ, READOUT_ROWS = 10.0, 20_000  # the readout's samples: at most so many, so often
LIDAR_BIN_S = 1.0  # the lidar's returns shown together, a point cloud each this long
MAX_LIDAR_POINTS = 60_000


MAX_TERRAIN_SIDE = 150  # terrain vertices a side at most: a block's replay stays small
MAX_VINE_BOXES = 4000


def terrain_mesh(field, spacing_m=0.5):
    """Vertices (3, N) and faces (3, M) of the ground over the map, from the DEM."""
    x0, x1, y0, y1 = field.grid.extent
    spacing_m = max(spacing_m, max(x1 - x0, y1 - y0) / MAX_TERRAIN_SIDE)
    xs = np.linspace(x0, x1, max(int((x1 - x0) / spacing_m), 1) + 1)
    ys = np.linspace(y0, y1, max(int((y1 - y0) / spacing_m), 1) + 1)
    X, Y = np.meshgrid(xs, ys)
    Z = field.terrain.height(X, Y) - 0.01  # just under the canopy and paths
    V = np.vstack([X.ravel(), Y.ravel(), Z.ravel()])
    nx = len(xs)
    i, j = np.meshgrid(np.arange(len(ys) - 1), np.arange(nx - 1), indexing="ij")
    a = (i * nx + j).ravel()
    F = np.hstack([np.vstack([a, a + 1, a + nx + 1]), np.vstack([a, a + nx + 1, a + nx])])
    return V, F.astype(np.int32)


def vine_mesh(field):
    """Boxes over the occupied cells that are not the outside of the field (the occupied
    region touching the map's edge): one per run of cells along the grid's rows. On a big
    block the cells are first merged f x f (a block with any vine is vine) so that there are
    at most about MAX_VINE_BOXES boxes."""
    grid = field.grid
    occ = ~grid.free
    labels, _ = ndimage.label(occ)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    vines = occ & ~np.isin(labels, edge[edge > 0])
    runs = int((np.diff(vines.astype(np.int8), axis=1) == 1).sum()) + int(vines[:, 0].sum())
    n = max(1, int(np.ceil(runs / MAX_VINE_BOXES)))
    if n > 1:
        h, w = -(-np.array(vines.shape) // n) * n
        padded = np.zeros((h, w), bool)
        padded[: vines.shape[0], : vines.shape[1]] = vines
        vines = padded.reshape(h // n, n, w // n, n).any(axis=(1, 3))
    verts, faces = [], []
    f = np.pad(vines, ((0, 0), (1, 1))).astype(np.int8)
    d = np.diff(f, axis=1)
    rows, starts = np.nonzero(d == 1)
    _, ends = np.nonzero(d == -1)
    unit = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
        float,
    )
    tri = np.array(
        [
            [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
            [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
        ]
    )  # fmt: skip
    r = grid.resolution * n
    for k, (i, a, b) in enumerate(zip(rows, starts, ends, strict=True)):
        xa, ya = grid.origin[0] + a * r, grid.origin[1] + i * r
        size = np.array([(b - a) * r, r, VINE_HEIGHT_M])
        zg = float(field.terrain.height(xa + size[0] / 2, ya + r / 2))
        verts.append(unit * size + [xa, ya, zg])
        faces.append(tri + 8 * k)
    if not verts:
        return np.zeros((3, 0)), np.zeros((3, 0), np.int32)
    return np.vstack(verts).T, np.vstack(faces).T.astype(np.int32)


MAX_FRAMES_PER_SORTIE = 15_000  # 20 min at 12 frames/s
MAX_FRAMES = 100_000  # in all: Meshcat holds the whole animation in memory while it is built


# The legend's entries: what each colour of the scene is.
LEGEND = [
    ("terrain (DEM)", TERRAIN_RGBA),
    ("vine rows (the map)", VINE_RGBA),
    ("obstacles the map does not show", OBSTACLE_RGBA),
    ("way-points", WAYPOINT_RGBA),
    ("planned trajectory", PLANNED_RGBA),
    ("flown path (a trail, drawn as it is flown)", FLOWN_RGBA),
    ("pointing target S_p and the commanded pointing ray", POINTING_RGBA),
]
MARKER_ENTRY = ("the vehicle's marker, scaled to the field", MARKER_RGBA)
LIDAR_ENTRY = ("lidar returns off the obstacles, as they were seen", LIDAR_RGBA)


def marker_radius_m(plan):
    """The radius of the marker drawn round the vehicle (m), or None where the vehicle itself
    is the larger: a share of the field's longer side, so it shows at any field's scale."""
    x0, x1, y0, y1 = plan.field.grid.extent
    r = MARKER_SHARE * max(x1 - x0, y1 - y0)
    return r if r > plan.mission.vehicle.radius_m else None


def readout_rows(log):
    """The readout's samples (t s, speed m/s, tracking error mm), at most READOUT_HZ and
    READOUT_ROWS of them, over the whole log."""
    n = length(log)
    t0, t1 = float(read_rows(log, "t", 0, 1)[0]), float(read_rows(log, "t", n - 1, n)[0])
    count = int(min(READOUT_ROWS, max(2, (t1 - t0) * READOUT_HZ + 1)))
    idx = np.unique(rows_at(log, np.linspace(t0, t1, count)))
    t = take(log, "t", idx)
    speed = np.linalg.norm(take(log, "velocity", idx), axis=1)
    err = np.linalg.norm(take(log, "position", idx) - take(log, "reference_position", idx), axis=1)
    return t, speed, 1e3 * err


_READOUT_JS = """
(function () {
  const d = JSON.parse(document.getElementById("readout-data").textContent);
  const el = document.getElementById("readout");
  function row(t) {  // the last sample at or before t
    let lo = 0, hi = d.t.length - 1;
    while (lo < hi) { const m = (lo + hi + 1) >> 1; if (d.t[m] <= t) lo = m; else hi = m - 1; }
    return lo;
  }
  function show() {
    const a = viewer.animator;
    const t = a && a.actions.length ? a.actions[0].time : d.t[0];
    const k = row(t);
    el.textContent = "t " + d.t[k].toFixed(1) + " s   speed " + d.speed[k].toFixed(2) +
      " m/s   tracking error " + d.error_mm[k].toFixed(1) + " mm";
    requestAnimationFrame(show);
  }
  show();
})();
"""


def _decorate(html_text, plan, metrics, readout, legend):
    """The page titled by mission and verdict, a legend over the scene and the readout under
    it (Meshcat's own page has none of them)."""
    name = plan.mission.path.parent.name
    if metrics is None:
        verdict = ""
    elif metrics["mission_completed"]:
        verdict = "completed"
    else:
        verdict = f"not completed: {metrics.get('failure')}"
    title = f"drake_gnc replay: {name}" + (f", {verdict}" if verdict else "")

    def swatch(c):
        rgb = ",".join(str(round(255 * v)) for v in (c.r(), c.g(), c.b()))
        style = f"display:inline-block;width:0.8em;height:0.8em;background:rgb({rgb})"
        return f'<span style="{style}"></span>'

    rows = "".join(f"<div>{swatch(c)} {html.escape(label)}</div>" for label, c in legend)
    box = (
        '<div id="legend" style="position:fixed;left:0.5rem;top:0.5rem;z-index:10;'
        "background:rgba(255,255,255,0.85);padding:0.4rem 0.6rem;font:12px sans-serif;"
        f'border-radius:4px"><b>{html.escape(title)}</b>{rows}'
        '<div id="readout" style="font:12px monospace;margin-top:0.3rem"></div></div>'
    )
    t, speed, err = readout
    data = json.dumps({"t": np.round(t, 3).tolist(), "speed": np.round(speed, 3).tolist(),
                       "error_mm": np.round(err, 2).tolist()})  # fmt: skip
    script = (
        f'<script type="application/json" id="readout-data">{data}</script>\n'
        f"<script>{_READOUT_JS}</script>\n</body>"
    )
    out = html_text.replace(
        "<title>Drake MeshCat</title>", f"<title>{html.escape(title)}</title>", 1
    )
    out = out.replace("<body>", "<body>\n" + box, 1)
    head, sep, tail = out.rpartition("</body>")
    return head + script + tail if sep else out


def write_replay(path, plan, log, fps=12.0, metrics=None):
    """Record the flight in Meshcat and write the self-contained HTML, titled by the mission
    and its verdict (`metrics`) with a legend and a readout; returns its size."""
    # An ephemeral port on localhost: processes writing replays side by side (a campaign's
    # workers) would otherwise race for the first free port from 7000.
    meshcat = Meshcat(MeshcatParams(host="localhost", port=0))
    legend = list(LEGEND)
    try:
        _static_scene(meshcat, plan)
        seen = lidar_returns(plan, log, (metrics or {}).get("seed", plan.mission.seed))
        marker = marker_radius_m(plan)
        legend += [MARKER_ENTRY] * (marker is not None) + [LIDAR_ENTRY] * (seen is not None)
        page = _record(meshcat, plan, log, fps, marker, seen)
        html_text = _decorate(page, plan, metrics, readout_rows(log), legend)
    finally:
        # Meshcat must be destroyed on the thread that made it (Drake asserts it, and the
        # process ends). The recording's diagram holds it in a reference cycle, which the
        # garbage collector would free on whatever thread it runs next: in a campaign's
        # worker, not the task's. Collect it here.
        del meshcat
        gc.collect()
    path.write_text(html_text)
    return path.stat().st_size


def _static_scene(meshcat, plan):
    field = plan.field
    V, F = terrain_mesh(field)
    meshcat.SetTriangleMesh("/field/terrain", V, F, TERRAIN_RGBA)
    V, F = vine_mesh(field)
    if V.shape[1]:
        meshcat.SetTriangleMesh("/field/vines", V, F, VINE_RGBA)
    for k, c in enumerate(plan.obstacles()):
        meshcat.SetObject(
            f"/field/obstacles/{k}", Cylinder(c.radius, c.top - c.base), OBSTACLE_RGBA
        )
        meshcat.SetTransform(
            f"/field/obstacles/{k}", RigidTransform([c.x, c.y, 0.5 * (c.base + c.top)])
        )
    # The way-points as one point cloud: an object each would cost the replay ~0.5 kB apiece.
    cloud = PointCloud(len(plan.waypoints))
    cloud.mutable_xyzs()[:] = plan.waypoints.position.T
    meshcat.SetObject("/plan/waypoints", cloud, 0.12, WAYPOINT_RGBA)
    planned = plan.dense(4000)[1].T
    meshcat.SetLine("/plan/trajectory", np.ascontiguousarray(planned), 2.0, PLANNED_RGBA)
    sp = plan.pointing_target()
    meshcat.SetObject("/plan/pointing_target", Sphere(0.15), POINTING_RGBA)
    meshcat.SetTransform("/plan/pointing_target", RigidTransform(sp))
    x0, x1, y0, y1 = field.grid.extent
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2, float(sp[2])])
    span = max(x1 - x0, y1 - y0)
    meshcat.SetCameraPose(c + [-0.1 * span, -0.7 * span, 0.55 * span], c)
    meshcat.SetProperty("/Grid", "visible", False)
    meshcat.SetProperty("/Axes", "visible", False)


class ReplayedLidar:
    """The flight's lidar cast again after the flight: a scan is a pure function of the true
    pose, the seed and the scan's number (systems.perception.lidar_scan), so the replay shows
    the returns the flight's lidar measured, not a likeness of them."""

    def __init__(self, plan):
        m = plan.mission
        self.obstacles = plan.obstacles()
        w = World.of(plan.field, self.obstacles)
        self._world = (w.clearance, w.origin, w.resolution, w.heights, w.dem, w.cylinders)
        self.dirs, _ = beam_directions(m.sensors)
        self.far_m, self.std_m = m.sensors.lidar_range_m, m.sensors.lidar_noise_std_m
        self.period_s = lidar_period_s(m)
        self._origin = np.asarray(plan.field.frame_origin, float)

    def scan(self, position, quaternion_wxyz, seed, index):
        """The ranges (m; NaN: no return) of scan `index` from the pose (map frame)."""
        state = np.zeros(PLANT_STATE.size)
        state[PLANT_STATE.quaternion] = quaternion_wxyz
        state[PLANT_STATE.position] = np.asarray(position, float) - self._origin
        return lidar_scan(
            state, self.dirs, self.far_m, self.std_m, self._world, int(seed), scan_counter(index)
        )

    def off_the_maps(self, position, quaternion_wxyz, ranges):
        """The returns (K, 3, map frame) the maps do not explain: on the obstacles."""
        hit = np.isfinite(ranges)
        q = np.asarray(quaternion_wxyz, float)
        R = RotationMatrix(Quaternion(q / np.linalg.norm(q))).matrix()
        p = np.asarray(position, float) - self._origin + (self.dirs[hit] * ranges[hit, None]) @ R.T
        keep = ~explained_by_maps(p, np.full(len(p), 3.0 * self.std_m), *self._world[:5])
        return p[keep] + self._origin

    def near(self, positions):
        """Which positions (K, 3, map frame) have an obstacle within the lidar's range."""
        local = np.asarray(positions, float) - self._origin
        out = np.zeros(len(local), bool)
        for c in self.obstacles:
            out |= np.hypot(local[:, 0] - c.x, local[:, 1] - c.y) < self.far_m + c.radius
        return out


def lidar_returns(plan, log, seed):
    """The lidar's returns off the obstacles over the flight (ReplayedLidar): (times (K,) s,
    points (K, 3) map frame), at most MAX_LIDAR_POINTS; None without a lidar."""
    if plan.mission.sensors.model != "realistic" or not plan.mission.obstacles:
        return None
    lidar = ReplayedLidar(plan)
    n = length(log)
    t_end = float(read_rows(log, "t", n - 1, n)[0])
    scans = np.arange(0, int(np.floor(t_end / lidar.period_s + 1e-9)) + 1)
    flying = np.zeros(len(scans), bool)  # no scan over a battery swap
    for a, b in sortie_rows(log).values():
        t0, t1 = read_rows(log, "t", a, a + 1)[0], read_rows(log, "t", b - 1, b)[0]
        flying |= (scans * lidar.period_s >= t0 - 1e-9) & (scans * lidar.period_s <= t1 + 1e-9)
    scans = scans[flying]
    idx = rows_at(log, scans * lidar.period_s)
    pos, quat = take(log, "position", idx), take(log, "quaternion_wxyz", idx)
    times, points = [np.zeros(0)], [np.zeros((0, 3))]
    for k in np.flatnonzero(lidar.near(pos)):  # only the scans that can reach an obstacle
        ranges = lidar.scan(pos[k], quat[k], seed, int(scans[k]))
        p = lidar.off_the_maps(pos[k], quat[k], ranges)
        times.append(np.full(len(p), scans[k] * lidar.period_s))
        points.append(p)
    t, p = np.concatenate(times), np.concatenate(points)
    pick = np.linspace(0, len(t) - 1, min(len(t), MAX_LIDAR_POINTS)).round().astype(int)
    return t[pick], p[pick]


def _marker(plant, scene_graph, body, radius_m):
    """A translucent sphere on the vehicle's body (moves with it at no cost per frame)."""
    source = plant.get_source_id()
    frame = plant.GetBodyFrameIdOrThrow(body.index())
    geometry = scene_graph.RegisterGeometry(
        source, frame, GeometryInstance(RigidTransform(), Sphere(radius_m), "marker")
    )
    rgba = MARKER_RGBA
    scene_graph.AssignRole(
        source, geometry, MakePhongIllustrationProperties([rgba.r(), rgba.g(), rgba.b(), rgba.a()])
    )


def _trail(meshcat, log):
    """The flown path in pieces, each hidden until its last point is flown (an animated
    "visible": a line's points cannot be animated): the trail lags the vehicle by a piece at
    most, and never shows what is not flown yet."""
    n = length(log)
    idx = np.arange(0, n, max(n // 4000, 1))
    pts, ts = take(log, "position", idx), take(log, "t", idx)
    pieces = int(np.clip((ts[-1] - ts[0]) / TRAIL_S, 200, 2000))
    cuts = np.unique(np.linspace(0, len(idx) - 1, pieces + 1).round().astype(int))
    for k, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
        path = f"/flight/trail/{k}"
        meshcat.SetLine(path, np.ascontiguousarray(pts[a : b + 1].T), 2.0, FLOWN_RGBA)
        meshcat.SetProperty(path, "visible", False, float(ts[0]))
        meshcat.SetProperty(path, "visible", True, float(ts[b]))


def _lidar_clouds(meshcat, seen):
    """The returns in clouds of LIDAR_BIN_S, each shown from its last scan on (never before
    they were seen)."""
    t, p = seen
    if not len(t):
        return
    bins = np.floor((t - t[0]) / LIDAR_BIN_S).astype(int)
    for k, b in enumerate(np.unique(bins)):
        sel = bins == b
        cloud = PointCloud(int(sel.sum()))
        cloud.mutable_xyzs()[:] = p[sel].T
        path = f"/flight/lidar/{k}"
        meshcat.SetObject(path, cloud, 0.05, LIDAR_RGBA)
        meshcat.SetProperty(path, "visible", False, 0.0)
        meshcat.SetProperty(path, "visible", True, float(t[sel][-1]))


def _record(meshcat, plan, log, fps, marker_m, seen):
    b = DiagramBuilder()
    plant, scene_graph, body = add_rigid_body(b, plan.mission.vehicle)
    if marker_m is not None:
        _marker(plant, scene_graph, body, marker_m)
    params = MeshcatVisualizerParams(publish_period=1.0 / fps, role=Role.kIllustration)
    params.prefix = "flight/vehicle"
    vis = MeshcatVisualizer.AddToBuilder(b, scene_graph, meshcat, params)
    diagram = b.Build()
    ctx = diagram.CreateDefaultContext()
    pctx = plant.GetMyMutableContextFromRoot(ctx)
    vctx = vis.GetMyContextFromRoot(ctx)
    meshcat.SetObject("/flight/pointing_command", Cylinder(0.01, 1.5), POINTING_RGBA)
    # Frames within the sorties only (not over the battery swaps), at most MAX_FRAMES_PER_SORTIE
    # a sortie and MAX_FRAMES in all: a replay of hours stays a few MB a sortie, and the
    # animation of a day's sorties within memory.
    spans = [(read_rows(log, "t", a, a + 1)[0], read_rows(log, "t", b - 1, b)[0])
             for a, b in sortie_rows(log).values()]  # fmt: skip
    flown = sum(last - first for first, last in spans)
    fps = min(fps, min(MAX_FRAMES_PER_SORTIE * len(spans), MAX_FRAMES) / max(flown, 1e-9))
    frames = np.concatenate([np.arange(first, last + 1e-9, 1.0 / fps) for first, last in spans])
    idx = rows_at(log, frames)
    quat, pos = take(log, "quaternion_wxyz", idx), take(log, "position", idx)
    pointing = take(log, "pointing_command", idx)
    vis.StartRecording(set_transforms_while_recording=False)
    _trail(meshcat, log)
    if seen is not None:
        _lidar_clouds(meshcat, seen)
    for tk, q, p, d in zip(frames, quat, pos, pointing, strict=True):
        ctx.SetTime(float(tk))
        plant.SetPositions(pctx, np.concatenate([q, p]))
        vis.ForcedPublish(vctx)
        # The commanded pointing direction b2d as a ray from the vehicle (Figs. 16-17).
        R = RotationMatrix.MakeFromOneVector(d, 2)
        meshcat.SetTransform("/flight/pointing_command", RigidTransform(R, p + 0.75 * d), float(tk))
    vis.StopRecording()
    vis.PublishRecording()
    return meshcat.StaticHtml()
