"""How far a point is from the canopy, in metres (docs/coverage.md [clearance]).

The map marks a cell occupied when the canopy (or anything else the vehicle must not touch)
covers its centre; so each occupied cell's centre is a point of canopy, and the canopy's
true edge lies within half a cell of the outermost ones. We take the canopy as the union of
the occupied cells' inscribed discs (diameter one cell): the clearance of a point is its
distance to the nearest occupied cell's centre less half a cell. Outside the map counts
occupied (a ring of occupied cells round it).

One Euclidean distance transform of the free cells gives it (scipy's, in metres), with the
nearest occupied cell of every cell, once per field: `inflated(r)` is then every free space
the airframe's centre may take (cells whose centre is at least r from every occupied cell's
centre: their clearance is at least r less half a cell, what the raster can tell), and `at`
the clearance of any point, exactly, for the plan's checks.
"""

from __future__ import annotations

import functools

import numba
import numpy as np
from scipy import ndimage

from drake_gnc.world.grid import OccupancyGrid

njit = functools.partial(numba.njit, cache=True, nogil=True)
RING = 2  # rings of cells round a point whose nearest occupied cells are candidates


def edge_tolerance_m(resolution):
    """How far a canopy's edge drawn in cells of `resolution` may stand proud of its line in
    this model (half a cell: a straight edge's staircase of discs): the plan's checks give a
    point that much of its clearance [clearance]."""
    return 0.5 * resolution


class Clearance:
    """The free space's distances to the occupied cells of `grid`, computed once."""

    def __init__(self, grid: OccupancyGrid):
        self.grid = grid
        padded = np.pad(grid.free, 1, constant_values=False)
        dist, index = ndimage.distance_transform_edt(padded, return_indices=True)
        # Centre-to-centre distance (m) to the nearest occupied cell, and that cell's flat
        # index in the padded grid (float32 and int32: a 10 ha field at 5 cm has 4e7 cells).
        self.centre_m = (dist[1:-1, 1:-1] * grid.resolution).astype(np.float32)
        w = padded.shape[1]
        self.nearest = (index[0] * w + index[1]).astype(np.int32)
        self._width = w

    @property
    def resolution(self):
        return self.grid.resolution

    def inflated(self, radius_m) -> OccupancyGrid:
        """The cells whose centre is at least radius_m from every occupied cell's centre
        (and from the ring round the map): where the airframe's centre may go when it keeps
        radius_m from the canopy, to half a cell."""
        free = self.centre_m >= np.float32(radius_m) if radius_m > 0 else self.grid.free.copy()
        return OccupancyGrid(free & self.grid.free, self.grid.resolution, self.grid.origin.copy())

    def at(self, xy):
        """The clearance (m) of each point (K, 2): its distance to the nearest occupied cell's
        centre less half a cell (negative inside the canopy's discs), found among the nearest
        occupied cells of the 6 x 6 cell centres round the point (the 2 x 2 round it can
        miss the nearest by up to 0.4 cells, a ring more by 0.02; two rings were exact on
        7.5 million random points, and tests check it against brute force)."""
        xy = np.ascontiguousarray(np.asarray(xy, float).reshape(-1, 2))
        g = self.grid
        x0, y0 = (float(v) for v in g.origin)
        return _clearance_at(self.nearest, self._width, xy, x0, y0, float(g.resolution), RING)

    def lower_bound(self, xy):
        """A lower bound (m) of each point's (K, 2) clearance, from its cell's alone: the
        distance moves by at most the way from the cell's centre (-inf off the map). Cheap,
        for ruling out most points before `at`."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        g = self.grid
        res = float(g.resolution)
        j = np.floor((xy[:, 0] - g.origin[0]) / res).astype(np.int64)
        i = np.floor((xy[:, 1] - g.origin[1]) / res).astype(np.int64)
        on = (i >= 0) & (i < g.shape[0]) & (j >= 0) & (j < g.shape[1])
        i, j = np.where(on, i, 0), np.where(on, j, 0)
        off = np.hypot(xy[:, 0] - (g.origin[0] + (j + 0.5) * res),
                       xy[:, 1] - (g.origin[1] + (i + 0.5) * res))  # fmt: skip
        bound = self.centre_m[i, j] - 0.5 * res - off
        return np.where(on, bound, -np.inf)

    def min_along(self, xy):
        """The least clearance (m) over points (K, 2), and the index of the point."""
        c = self.at(xy)
        k = int(np.argmin(c))
        return float(c[k]), k


@njit
def _clearance_at(nearest, width, xy, x0, y0, res, R):
    """Clearance.at: for each point, the nearest occupied cells of the padded cells whose
    centres lie within R rings of the four round it; the nearest of those to the point."""
    h = nearest.shape[0]
    out = np.empty(len(xy))
    for k in range(len(xy)):
        # Padded cell (i, j) has its centre at x0 + (j - 1/2) res, y0 + (i - 1/2) res.
        fj = (xy[k, 0] - x0) / res + 0.5
        fi = (xy[k, 1] - y0) / res + 0.5
        j0 = int(np.floor(fj))
        i0 = int(np.floor(fi))
        best = np.inf
        for di in range(-R, R + 2):
            for dj in range(-R, R + 2):
                ii, jj = min(max(i0 + di, 0), h - 1), min(max(j0 + dj, 0), width - 1)
                site = nearest[ii, jj]
                si, sj = site // width, site % width
                dx = xy[k, 0] - (x0 + (sj - 0.5) * res)
                dy = xy[k, 1] - (y0 + (si - 0.5) * res)
                best = min(best, dx * dx + dy * dy)
        out[k] = np.sqrt(best) - 0.5 * res
    return out
