"""`replay.html`: the flight as a Meshcat recording, saved with Drake's static HTML export.

The visualiser stays out of the simulation loop: after the flight, a small diagram holding
only the quadrotor's rigid body (plant + SceneGraph + MeshcatVisualizer) is posed from the
log at `fps` frames per second while Meshcat records; three.js interpolates in between. The
static scene (terrain from the DEM, vine rows from the map, obstacles, way-points, planned and
flown paths, S_p) is set once. The file plays offline: Drake inlines the viewer.
"""

from __future__ import annotations

import gc

import numpy as np
from pydrake.geometry import (
    Cylinder,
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

from drake_gnc.sim.flight_log import length, read_rows, rows_at, sortie_rows, take
from drake_gnc.systems.plant import add_rigid_body

VINE_HEIGHT_M = 1.6  # drawn height of the canopy (the map is 2D)
TERRAIN_RGBA = Rgba(0.55, 0.75, 0.35, 1.0)  # the browser test looks for this green
VINE_RGBA = Rgba(0.12, 0.38, 0.10, 1.0)
OBSTACLE_RGBA = Rgba(0.8, 0.4, 0.1, 1)
WAYPOINT_RGBA = Rgba(0.95, 0.85, 0.1, 1)
PLANNED_RGBA = Rgba(0.1, 0.3, 0.9, 1)
FLOWN_RGBA = Rgba(0.9, 0.1, 0.1, 1)
POINTING_RGBA = Rgba(0.9, 0.1, 0.6, 1)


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
    ("flown path", FLOWN_RGBA),
    ("pointing target S_p and the commanded pointing ray", POINTING_RGBA),
]


def _title_and_legend(html_text, plan, metrics):
    """The page titled by mission and verdict, and a legend over the scene (Meshcat's own
    page has neither)."""
    import html as h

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

    rows = "".join(f"<div>{swatch(c)} {h.escape(label)}</div>" for label, c in LEGEND)
    box = (
        '<div id="legend" style="position:fixed;left:0.5rem;bottom:0.5rem;z-index:10;'
        "background:rgba(255,255,255,0.85);padding:0.4rem 0.6rem;font:12px sans-serif;"
        f'border-radius:4px"><b>{h.escape(title)}</b>{rows}</div>'
    )
    out = html_text.replace("<title>Drake MeshCat</title>", f"<title>{h.escape(title)}</title>", 1)
    return out.replace("<body>", "<body>\n" + box, 1)


def write_replay(path, plan, log, fps=12.0, metrics=None):
    """Record the flight in Meshcat and write the self-contained HTML, titled by the mission
    and its verdict (`metrics`) with a legend; returns its size."""
    # An ephemeral port on localhost: processes writing replays side by side (a campaign's
    # workers) would otherwise race for the first free port from 7000.
    meshcat = Meshcat(MeshcatParams(host="localhost", port=0))
    try:
        _static_scene(meshcat, plan, log)
        html = _title_and_legend(_record(meshcat, plan, log, fps), plan, metrics)
    finally:
        # Meshcat must be destroyed on the thread that made it (Drake asserts it, and the
        # process ends). The recording's diagram holds it in a reference cycle, which the
        # garbage collector would free on whatever thread it runs next: in a campaign's
        # worker, not the task's. Collect it here.
        del meshcat
        gc.collect()
    path.write_text(html)
    return path.stat().st_size


def _static_scene(meshcat, plan, log):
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
    flown = take(log, "position", np.arange(0, length(log), max(length(log) // 4000, 1))).T
    meshcat.SetLine("/flight/flown", np.ascontiguousarray(flown), 2.0, FLOWN_RGBA)
    sp = plan.pointing_target()
    meshcat.SetObject("/plan/pointing_target", Sphere(0.15), POINTING_RGBA)
    meshcat.SetTransform("/plan/pointing_target", RigidTransform(sp))
    x0, x1, y0, y1 = field.grid.extent
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2, float(sp[2])])
    span = max(x1 - x0, y1 - y0)
    meshcat.SetCameraPose(c + [-0.1 * span, -0.55 * span, 0.4 * span], c)
    meshcat.SetProperty("/Grid", "visible", False)
    meshcat.SetProperty("/Axes", "visible", False)


def _record(meshcat, plan, log, fps):
    b = DiagramBuilder()
    plant, scene_graph, _ = add_rigid_body(b, plan.mission.vehicle)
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
