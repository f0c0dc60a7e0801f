"""Synthetic vineyards for the tests, built directly as occupancy grids (no files)."""

import numpy as np
from matplotlib.path import Path as Polygon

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
