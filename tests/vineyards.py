"""Random vineyards for the tests, drawn in metres and rasterised at any cell size.

A `Vineyard` is the field as a surveyor would draw it: a block (a rectangle, or an L of two)
whose rows run at an angle, each row a band of canopy between two corridors whose widths are
chosen one by one (some well above what the airframe needs, some well under), with gaps
(missing vines), headlands at the rows' ends and a strip between the outer rows and the
field's edge. `grid(res)` draws it in cells of `res` (a cell is occupied when the canopy or
the world outside covers its centre, as a ROS map is drawn); `write(folder, res, crs)` writes
it as a mission a user would bring, in a local frame or in UTM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.path import Path as Polygon
from PIL import Image

from drake_gnc.world.grid import OccupancyGrid

RADIUS_M = 0.435  # vehicle.radius's default
SAFETY_M = 0.3  # safety_radius's default
NEED_M = 2.0 * (RADIUS_M + SAFETY_M)  # the width a corridor must have to be flown


@dataclass
class Vineyard:
    theta_deg: float  # the rows' direction
    canopy_m: float
    widths_m: list  # the corridors' widths, across the rows in order
    length_m: float  # the rows' length
    headland_m: float  # free ground past the rows' ends
    edge_strip_m: float  # free ground between the outer rows and the field's edge
    gaps: list = field(default_factory=list)  # (row, u_from, u_to): missing vines
    l_shape: bool = False  # a second block past the rows' far end: the field an L
    origin: tuple = (0.0, 0.0)  # where the block's corner is (UTM: 5e6 m away)

    @property
    def spacing(self):
        """The rows' mean spacing: the swath of the mission."""
        return self.canopy_m + float(np.mean(self.widths_m))

    def axes(self):
        t = math.radians(self.theta_deg)
        return np.array([math.cos(t), math.sin(t)]), np.array([-math.sin(t), math.cos(t)])

    def rows(self):
        """Each row's cross-track centre (m from the block's first edge)."""
        s = [self.edge_strip_m + 0.5 * self.canopy_m]
        for w in self.widths_m:
            s.append(s[-1] + self.canopy_m + w)
        return np.array(s)

    def corridor_centres(self):
        """Each corridor's centre, across the rows (m from the block's first edge), and the
        along-track extent of its rows."""
        r = self.rows()
        return 0.5 * (r[:-1] + r[1:]), (self.headland_m, self.headland_m + self.length_m)

    def outline(self):
        """The field's edge in the block's (u, s) frame: a rectangle, or an L."""
        width = self.rows()[-1] + 0.5 * self.canopy_m + self.edge_strip_m
        length = self.length_m + 2.0 * self.headland_m
        if not self.l_shape:
            return np.array([[0, 0], [length, 0], [length, width], [0, width]], float)
        # A second block past the rows' far end, reached through that headland.
        return np.array(
            [[0, 0], [length + 8.0, 0], [length + 8.0, width + 6.0], [length, width + 6.0],
             [length, width], [0, width]], float)  # fmt: skip

    def to_xy(self, us):
        d, n = self.axes()
        us = np.asarray(us, float)
        return us[..., :1] * d + us[..., 1:2] * n + np.asarray(self.origin)

    def grid(self, res) -> OccupancyGrid:
        """The field in cells of `res`, a metre of the world outside round it."""
        corners = self.to_xy(self.outline())
        lo, hi = corners.min(axis=0) - 1.0, corners.max(axis=0) + 1.0
        lo = np.floor(lo / res) * res
        w, h = (np.ceil((hi - lo) / res)).astype(int)
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        x, y = lo[0] + (jj + 0.5) * res, lo[1] + (ii + 0.5) * res
        pts = np.column_stack([x.ravel(), y.ravel()])
        inside = Polygon(corners).contains_points(pts).reshape(h, w)
        d, n = self.axes()
        rel = pts - np.asarray(self.origin)
        u, s = (rel @ d).reshape(h, w), (rel @ n).reshape(h, w)
        canopy = np.zeros((h, w), bool)
        u0, u1 = self.headland_m, self.headland_m + self.length_m
        for k, sc in enumerate(self.rows()):
            band = (np.abs(s - sc) <= 0.5 * self.canopy_m) & (u >= u0) & (u <= u1)
            for row, ga, gb in self.gaps:
                if row == k:
                    band &= ~((u >= u0 + ga) & (u <= u0 + gb))
            canopy |= band
        return OccupancyGrid(inside & ~canopy, res, lo)

    def write(self, folder, res, crs=None):
        """mission.yaml, ogm.yaml and ogm.png of this field in `folder` (in `crs`'s
        coordinates when given); returns the mission's path."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        g = self.grid(res)
        img = np.where(g.free, 254, 0).astype(np.uint8)[::-1]
        Image.fromarray(img, mode="L").save(folder / "ogm.png")
        (folder / "ogm.yaml").write_text(
            f"image: ogm.png\nresolution: {res}\norigin: [{g.origin[0]:.4f}, "
            f"{g.origin[1]:.4f}, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
        )
        text = (
            "map: ogm.yaml\naltitude_agl: 2.0\ncruise_speed: 1.0\nwaypoint_interval: 4.0\n"
            f"swath_width: {self.spacing:.4f}\nsafety_radius: {SAFETY_M}\n"
            "pointing_target: centroid\nseed: 0\n"
        )
        if crs:
            text += f"crs: {crs}\n"
        (folder / "mission.yaml").write_text(text)
        return folder / "mission.yaml"


def random_vineyard(rng, fits=None, res_max=0.2) -> Vineyard:
    """A random vineyard: 3 to 6 corridors, each wide enough for the airframe with a cell
    at `res_max` to spare, or narrower by a cell (the raster's own uncertainty, docs/
    coverage.md [width]), `fits` per corridor when given (else at random, one at least);
    gaps only where both sides' rows bound corridors that fit (a gap widens a narrow
    corridor into a flyable one)."""
    k = int(rng.integers(3, 7)) if fits is None else len(fits)
    if fits is None:  # at least one that fits: a field none fits is refused whole
        fits = list(rng.random(k) < 0.7)
        fits[int(rng.integers(k))] = True
    widths = [
        NEED_M + res_max + rng.uniform(0.03, 0.4)
        if f
        else NEED_M - res_max - rng.uniform(0.03, 0.4)
        for f in fits
    ]
    length = float(rng.uniform(10.0, 22.0))
    gaps = []
    for row in range(1, k):
        if fits[row - 1] and fits[row] and rng.random() < 0.3:
            a = float(rng.uniform(2.0, length - 4.0))
            gaps.append((row, a, a + float(rng.uniform(0.5, 2.0))))
    return Vineyard(
        theta_deg=float(rng.uniform(0.0, 180.0)),
        canopy_m=float(rng.uniform(0.35, 0.7)),
        widths_m=widths,
        length_m=length,
        headland_m=float(rng.uniform(3.0, 5.0)),
        edge_strip_m=float(rng.uniform(1.0, 2.5)),
        gaps=gaps,
        l_shape=bool(rng.random() < 0.25),
    )
