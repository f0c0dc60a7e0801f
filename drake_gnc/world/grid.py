"""The occupancy grid of the field (paper Sec. 2.1), and its compiled look-ups.

Grid convention: `free[i, j]` is row i counted from the *bottom* (y grows with i), column j
(x grows with j); cell centres at origin + (j + 1/2, i + 1/2) * resolution. Where the
airframe's centre may go is the grid inflated in metres (`clearance.Clearance.inflated`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _cell_free(padded, x, y, x0, y0, resolution):
    """The padded grid's cell at (x, y), coordinates clipped into the pad (non-negative, so
    truncation is floor): the one look-up the compiled loops below share."""
    jf = min(max((x - x0) / resolution + 1.0, 0.0), padded.shape[1] - 1.0)
    i_f = min(max((y - y0) / resolution + 1.0, 0.0), padded.shape[0] - 1.0)
    return padded[int(i_f), int(jf)]


@numba.njit(cache=True, nogil=True)
def _free_at(padded, x, y, x0, y0, resolution):
    """OccupancyGrid.is_free's look-up, compiled: the planner asks for hundreds of millions on
    a large block, and numpy's temporaries (scaled, clipped and cast copies of every
    coordinate) cost more than the look-ups."""
    out = np.empty(len(x), np.bool_)
    for k in range(len(x)):
        out[k] = _cell_free(padded, x[k], y[k], x0, y0, resolution)
    return out


@numba.njit(cache=True, nogil=True)
def _free_beside(padded, base, offsets, n, x0, y0, resolution):
    """OccupancyGrid.free_beside's look-ups, the points made as they are read."""
    out = np.empty((len(base), len(offsets)), np.bool_)
    for k in range(len(base)):
        for m in range(len(offsets)):
            x, y = base[k, 0] + offsets[m] * n[0], base[k, 1] + offsets[m] * n[1]
            out[k, m] = _cell_free(padded, x, y, x0, y0, resolution)
    return out


@numba.njit(cache=True, nogil=True)
def _free_on_lines(padded, s, u, n, d, x0, y0, resolution):
    """OccupancyGrid.free_on_lines' look-ups, the points made as they are read (a beam of a
    100 ha block has millions: their coordinate arrays would cost more than the look-ups)."""
    out = np.empty((len(s), len(u)), np.bool_)
    for i in range(len(s)):
        sx, sy = s[i] * n[0], s[i] * n[1]
        for k in range(len(u)):
            out[i, k] = _cell_free(padded, sx + u[k] * d[0], sy + u[k] * d[1], x0, y0, resolution)
    return out


@dataclass
class OccupancyGrid:
    free: np.ndarray  # bool (rows, cols): True where the cell is known free (paper's M_ij = 1)
    resolution: float  # m per cell
    origin: np.ndarray  # (x, y) of the lower-left corner of the lower-left cell, m
    # is_free's look-up table and the occupied components, built on first use: treat `free`
    # as read-only after that.
    _padded: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    _components: tuple | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def shape(self):
        return self.free.shape

    @property
    def extent(self):
        """(xmin, xmax, ymin, ymax) of the map's cells' outer edges, m."""
        h, w = self.free.shape
        x0, y0 = self.origin
        return (x0, x0 + w * self.resolution, y0, y0 + h * self.resolution)

    def cell_centres(self, i, j):
        return (
            self.origin[0] + (np.asarray(j) + 0.5) * self.resolution,
            self.origin[1] + (np.asarray(i) + 0.5) * self.resolution,
        )

    def to_cell(self, x, y):
        """Indices (i, j) of the cells holding (x, y); may fall outside the grid."""
        j = np.floor((np.asarray(x) - self.origin[0]) / self.resolution).astype(np.int64)
        i = np.floor((np.asarray(y) - self.origin[1]) / self.resolution).astype(np.int64)
        return i, j

    def is_free(self, x, y):
        """True where (x, y) is inside the map and in a free cell (outside counts occupied)."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        x0, y0 = (float(v) for v in self.origin)
        out = _free_at(self.padded_free(), x.ravel(), y.ravel(), x0, y0, float(self.resolution))
        return out.reshape(x.shape)

    def free_on_lines(self, s, u, n, d):
        """is_free at the points s_i n + u_k d (lines i, samples k along them): (len(s),
        len(u)) for the unit normal n and direction d (m)."""
        x0, y0 = (float(v) for v in self.origin)
        as_float = (np.asarray(a, dtype=float) for a in (s, u, n, d))
        return _free_on_lines(self.padded_free(), *as_float, x0, y0, float(self.resolution))

    def free_beside(self, base, offsets, n):
        """is_free at the points base_k + o_m n (base (K, 2), offsets (M,), n (2,); m):
        (K, M)."""
        x0, y0 = (float(v) for v in self.origin)
        base = np.ascontiguousarray(base, dtype=float)
        offsets, n = np.asarray(offsets, dtype=float), np.asarray(n, dtype=float)
        return _free_beside(self.padded_free(), base, offsets, n, x0, y0, float(self.resolution))

    def padded_free(self):
        """`free` padded with one occupied cell on every side (built once): the look-ups'
        table, indexed with coordinates clipped into the pad (non-negative, so truncation
        is floor)."""
        if self._padded is None:
            self._padded = np.pad(self.free, 1, constant_values=False)
        return self._padded

    def occupied_components(self):
        """The occupied cells' components (4-connected, scipy's label): (labels, count, the
        labels of those touching the map's border: the field's edge and the world outside),
        labelled once."""
        if self._components is None:
            from scipy import ndimage

            labels, count = ndimage.label(~self.free)
            edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
            self._components = (labels, count, np.unique(edge))
        return self._components

    def sample_free(self, n_max: int, seed: int = 0):
        """(x, y) centres of up to about `n_max` free cells drawn uniformly without listing
        them all (big maps), and the free area, m^2. Deterministic for a seed."""
        h, w = self.free.shape
        n_free = int(np.count_nonzero(self.free))
        if n_free <= n_max:
            i, j = np.nonzero(self.free)
        else:
            rng = np.random.default_rng(seed)
            # Enough draws to find about n_max free cells, never more than the map has.
            n_draw = min(int(1.2 * n_max * h * w / n_free) + 16, h * w)
            draw = rng.choice(h * w, n_draw, replace=False)
            i, j = np.divmod(np.sort(draw), w)
            keep = self.free[i, j]
            i, j = i[keep][:n_max], j[keep][:n_max]
        x, y = self.cell_centres(i, j)
        return np.column_stack([x, y]), n_free * self.resolution**2
