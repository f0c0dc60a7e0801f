"""Synthetic vineyards for the tests: occupancy grids built directly (no files), and the
shipped hexagon moved into a CRS (files)."""

import dataclasses
import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import rasterio
import yaml
from matplotlib.path import Path as Polygon

from drake_gnc.world.dem import write_dem
from drake_gnc.world.grid import OccupancyGrid

RES = 0.1


def vineyard(polygon, theta_deg, row_offsets, headland=1.5, canopy=0.6, gaps=(), margin=1.0):
    """Free inside `polygon` except vine rows (bands `canopy` wide at cross-track
    `row_offsets`, direction theta) kept `headland` inside the boundary; `gaps` are
    (row_index, u_from, u_to) stretches of a row left out."""
    poly = np.asarray(polygon, float)
    x0, y0 = poly.min(axis=0) - margin
    x1, y1 = poly.max(axis=0) + margin
    w, h = int(round((x1 - x0) / RES)), int(round((y1 - y0) / RES))
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    x, y = x0 + (jj + 0.5) * RES, y0 + (ii + 0.5) * RES
    pts = np.column_stack([x.ravel(), y.ravel()])
    inside = Polygon(poly).contains_points(pts).reshape(h, w)
    shrunk = _inset(poly, headland)
    deep = Polygon(shrunk).contains_points(pts).reshape(h, w)
    t = np.radians(theta_deg)
    s = -np.sin(t) * x + np.cos(t) * y
    u = np.cos(t) * x + np.sin(t) * y
    rows = np.zeros_like(inside)
    for k, off in enumerate(row_offsets):
        band = np.abs(s - off) <= canopy / 2
        for gk, ua, ub in gaps:
            if gk == k:
                band &= ~((u >= ua) & (u <= ub))
        rows |= band
    free = inside & ~(rows & deep)
    return OccupancyGrid(free, RES, np.array([x0, y0]))


def _inset(poly, d):
    """Polygon shrunk by d (convex or mildly concave, vertices counter-clockwise)."""
    n = len(poly)
    lines = []
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        e = (b - a) / np.linalg.norm(b - a)
        nrm = np.array([-e[1], e[0]])
        lines.append((a + d * nrm, e))
    out = []
    for i in range(n):
        (p1, e1), (p2, e2) = lines[i - 1], lines[i]
        M = np.column_stack([e1, -e2])
        s = np.linalg.solve(M, p2 - p1)
        out.append(p1 + s[0] * e1)
    return np.array(out)


def flat_rectangle_mission(folder, text):
    """maps/flat_rectangle's map and DEM copied into `folder`, with `mission.yaml` holding
    `text` after their two keys; returns the mission's path."""
    import shutil
    from pathlib import Path

    shutil.copytree(Path(__file__).resolve().parents[1] / "maps" / "flat_rectangle", folder)
    path = Path(folder) / "mission.yaml"
    path.write_text("map: ogm.yaml\ndem: dem.tif\n" + text)
    return path


HEXAGON = Path(__file__).resolve().parents[1] / "maps" / "tilted_hexagon"
UTM32 = "EPSG:32632"
E0, N0 = 421000.0, 4950000.0  # near Alba, Piedmont, in UTM zone 32N


def run(*args):
    """`python -m drake_gnc ARGS` as a user runs it (captured)."""
    return subprocess.run(
        [sys.executable, "-m", "drake_gnc", *map(str, args)], capture_output=True, text=True
    )


def shifted_hexagon(dst, offset, crs=None, extra="", dem=None):
    """tilted_hexagon moved by `offset` (m): its map origin, DEM (or `dem(e, n)`, heights at
    the DEM's posts in the moved frame) and an obstacle; returns its mission.yaml."""
    dst.mkdir()
    shutil.copy(HEXAGON / "ogm.png", dst)
    ros = yaml.safe_load((HEXAGON / "ogm.yaml").read_text())
    ros["origin"] = [ros["origin"][0] + offset[0], ros["origin"][1] + offset[1], 0.0]
    (dst / "ogm.yaml").write_text(yaml.safe_dump(ros))
    with rasterio.open(HEXAGON / "dem.tif") as ds:
        z, t = ds.read(1), ds.transform
    if dem is not None:
        rows, cols = np.mgrid[0 : z.shape[0], 0 : z.shape[1]]
        e = t.c + offset[0] + (cols + 0.5) * t.a
        n = t.f + offset[1] + (rows + 0.5) * t.e
        z = dem(e, n).astype(z.dtype)
    write_dem(dst / "dem.tif", z, t.c + offset[0], t.f + offset[1], t.a, crs=crs)
    text = (HEXAGON / "mission.yaml").read_text() + extra
    text += f"obstacles: [{{x: {12.0 + offset[0]!r}, y: {3.0 + offset[1]!r}, radius: 0.3, "
    text += "height: 3.0}]\n"
    if crs:
        text += f"crs: {crs}\n"
    (dst / "mission.yaml").write_text(text)
    return dst / "mission.yaml"


_PLANNED = {}


def planned(mission):
    """plan_mission of the mission file, once per content of its folder (a test's copies of
    one mission share it; mutation testing's forked runs inherit the plans made before the
    fork, so each mutant of a later stage is tried without planning again)."""
    from drake_gnc.config import load_mission
    from drake_gnc.planning.plan import plan_mission

    folder = Path(mission).parent
    digest = hashlib.sha256()
    for f in sorted(p for p in folder.iterdir() if p.is_file()):
        digest.update(f.name.encode() + b"\0" + f.read_bytes())
    key = digest.hexdigest()
    here = load_mission(mission)
    if key not in _PLANNED:
        _PLANNED[key] = plan_mission(here)
    return dataclasses.replace(_PLANNED[key], mission=here)  # its own path in messages
