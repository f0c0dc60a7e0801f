"""The corridors of a field: the free strips between two rows that the coverage must fly,
measured in metres (docs/coverage.md [corridors], [width]).

A corridor is found as a grower would point at it: looking across the rows at any place
along them, a free run that ends on a row's canopy at both ends (a row: occupied cells not
joined to the map's border) and is no wider than `CORRIDOR_MAX_SWATHS` swaths; the same run
traced along the rows is one corridor, across gaps in a row of up to `GAP_M`. Its edges are
where the cells turn occupied, found every cell along it; a raster's edge is a staircase
that stands up to half a cell proud of the row's line, so each edge is averaged along the
corridor over a window long enough to hold the staircase's steps (`edge_window_m`): its
width is then the row gap the raster was drawn from, to a small fraction of a cell, at any
angle. A corridor narrower than the airframe's diameter plus twice the safety radius over a
stretch is cut there into parts, each flyable or not; a part's width is its narrowest
windowed width. Its centre line, piecewise straight (a curved row gets several pieces), is
what the coverage path flies. The strips between a row and the field's edge, the headlands
and open ground are the ISOA beam's.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numba
import numpy as np

from drake_gnc.world.grid import OccupancyGrid

njit = functools.partial(numba.njit, cache=True, nogil=True)

CORRIDOR_MAX_SWATHS = 1.5  # a free strip wider than this many swaths is open ground
CORRIDOR_MIN_SWATHS = 0.25  # and one narrower a sliver (a row's staircase against the edge)
ROW_SPREAD_DEG = 5.0  # rows this near the rows' median direction tell their direction
ROW_ELONGATION = 4.0  # a row is at least this many times as long as it is wide
GAP_M = 3.0  # a corridor goes on across a gap of its rows up to this long (missing vines)
MIN_CORRIDOR_M = 2.0  # shorter strips between rows are not corridors (a row's end, a notch)
RAW_SLACK_CELLS = 2.0  # a cross-section this many cells under its window's width narrows
_MIN_EDGE_WINDOW_M = 2.0
NO_WAY_IN = (
    "no way in: its ends lead into space too narrow for the airframe (short headlands, the "
    "field's edge)"
)
_CENTRE_FIT_M = 0.02  # a centre line's pieces keep within this of the measured centre


@dataclass
class Corridor:
    """One corridor: along-track extent, centre line, width (m, local frame)."""

    index: int  # from 1, across the rows in order
    u0: float  # along-track extent of its measured cross-sections, m (from the grid's corner)
    u1: float
    width_m: float  # its narrowest windowed free width
    mean_width_m: float
    narrowest: np.ndarray  # (2,) where it is narrowest
    centre: np.ndarray  # (M, 2) its centre line, piecewise straight, in flight direction u
    samples: np.ndarray  # (K, 2) the measured centre every cell along it
    half_widths: np.ndarray  # (K,) its windowed half width there, m
    flyable: bool = False
    reason: str | None = None
    planned_coverage: float = 0.0  # share of its centre line the planned path covers
    pieces: list = field(default_factory=list)  # [(p0, p1)] the main segments along it
    part: int = 1  # from 1 along the corridor: a narrowing cuts it into parts
    note: str | None = None  # why a flyable corridor is not planned (NO_WAY_IN)

    @property
    def length_m(self):
        return float(self.u1 - self.u0)


def _axes(theta):
    return np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])


def edge_window_m(resolution, theta):
    """The window (m) an edge is averaged over: two steps of its raster's staircase, which
    for an edge at angle phi to the nearest grid axis come res / sin(phi) apart, and at least
    _MIN_EDGE_WINDOW_M (an axis-aligned edge has no steps: the raster's own edge)."""
    phi = abs(math.remainder(theta, math.pi / 2))
    if phi < 1e-6:
        return _MIN_EDGE_WINDOW_M
    return max(_MIN_EDGE_WINDOW_M, 2.0 * resolution / math.sin(phi))


@njit
def _cell(padded, x, y, x0, y0, res):
    """The padded grid's cell at (x, y) (outside the map: the pad's value)."""
    jf = min(max((x - x0) / res + 1.0, 0.0), padded.shape[1] - 1.0)
    i_f = min(max((y - y0) / res + 1.0, 0.0), padded.shape[0] - 1.0)
    return padded[int(i_f), int(jf)]


@njit
def _cross_runs(padded, rows, x0, y0, res, d, n, u, s0, ds, count, min_width, max_width):
    """The corridors' cross-sections at each along-track position u[k]: along the normal n
    through u[k] d, samples s0 + m ds (m < count), the free runs that end on a row's cell
    (`rows`, padded as `padded`) at both ends and are `min_width` to `max_width` wide.
    Returns (k, start, end) arrays, the run's ends where the cells turn occupied (half a
    sample past its first and last free samples)."""
    ks, a, b = [], [], []
    for k in range(len(u)):
        bx, by = u[k] * d[0], u[k] * d[1]
        prev_free, prev_row, start, start_row = False, False, 0.0, False
        for m in range(count):
            s = s0 + m * ds
            x, y = bx + s * n[0], by + s * n[1]
            free = _cell(padded, x, y, x0, y0, res)
            row = _cell(rows, x, y, x0, y0, res)
            if free and not prev_free:
                start, start_row = s - 0.5 * ds, m > 0 and prev_row
            elif not free and prev_free and m > 0:
                end = s - 0.5 * ds
                # A corridor runs along the rows: its middle is free two cells either way
                # (a profile along an edge's staircase finds runs that are not).
                mid = 0.5 * (start + end)
                mx, my = bx + mid * n[0], by + mid * n[1]
                along = _cell(padded, mx + 2 * res * d[0], my + 2 * res * d[1], x0, y0, res)
                along &= _cell(padded, mx - 2 * res * d[0], my - 2 * res * d[1], x0, y0, res)
                row_both = start_row and row
                if along and row_both and min_width <= end - start <= max_width:
                    ks.append(k)
                    a.append(start)
                    b.append(end)
            prev_free, prev_row = free, row
    return np.array(ks, np.int64), np.array(a), np.array(b)


@njit
def _link(k, a, b, gap_steps):
    """Tracks of runs across successive positions (runs in order of k): a run continues the
    track whose last run overlaps it most (by half the narrower at least), across up to
    gap_steps positions without one. Returns each run's track number."""
    track = np.full(len(k), -1, np.int64)
    last = np.empty(len(k), np.int64)  # per track: its last run
    active = np.empty(len(k), np.int64)  # the tracks that may still continue
    n_tracks, n_active = 0, 0
    for r in range(len(k)):
        kept = 0
        for q in range(n_active):  # drop the tracks whose gap has grown too long
            if k[r] - k[last[active[q]]] <= gap_steps + 1:
                active[kept] = active[q]
                kept += 1
        n_active = kept
        best, best_overlap = -1, 0.0
        for q in range(n_active):
            t = active[q]
            p = last[t]
            if k[p] == k[r]:
                continue
            overlap = min(b[r], b[p]) - max(a[r], a[p])
            if overlap >= 0.5 * min(b[r] - a[r], b[p] - a[p]) and overlap > best_overlap:
                best, best_overlap = t, overlap
        if best < 0:
            best = n_tracks
            n_tracks += 1
            active[n_active] = best
            n_active += 1
        last[best] = r
        track[r] = best
    return track


def _windowed(values, u, window):
    """The mean of `values` over the samples within window / 2 of each u (u increasing)."""
    c = np.concatenate([[0.0], np.cumsum(values)])
    lo = np.searchsorted(u, u - 0.5 * window, "left")
    hi = np.searchsorted(u, u + 0.5 * window, "right")
    return (c[hi] - c[lo]) / (hi - lo)


def _fit_pieces(u, s, tol):
    """A piecewise straight centre line through the points (u, s): each piece the least
    squares line of its points, split at its worst point until every point is within tol."""
    out, stack = [], [(0, len(u))]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        A = np.column_stack([np.ones(j - i), u[i:j]])
        coef = np.linalg.lstsq(A, s[i:j], rcond=None)[0]
        off = np.abs(A @ coef - s[i:j])
        worst = int(np.argmax(off))
        if off[worst] > tol and j - i >= 4 and 0 < worst < j - i - 1:
            stack.extend([(i + worst, j), (i, i + worst + 1)])
            continue
        out.append((float(u[i]), float(u[j - 1]), coef))
    out.sort(key=lambda p: p[0])
    return out


def find_corridors(grid: OccupancyGrid, theta, swath_m, need_m):
    """The corridors of `grid` along the row direction theta (rad), in order across the rows
    and along each; a corridor that narrows below `need_m` (m) is cut there into parts, each
    flyable or not (`Corridor.flyable`, with the reason)."""
    res = grid.resolution
    d, n = _axes(theta)
    # In the grid's own frame (its lower-left corner at 0): the profiles fall on the same
    # places of its cells wherever the grid lies (a field in UTM and the same at the origin).
    w, h = grid.shape[1] * res, grid.shape[0] * res
    corners = np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]])
    us, ss = corners @ d, corners @ n
    du, ds = res, 0.5 * res
    u = np.arange(us.min() + 0.5 * du, us.max(), du)
    count = int(np.ceil((ss.max() - ss.min()) / ds)) + 1
    rows = np.pad(row_cells(grid), 1, constant_values=False)
    k, a, b = _cross_runs(grid.padded_free(), rows, 0.0, 0.0, float(res), d, n, u,
                          float(ss.min()), ds, count, CORRIDOR_MIN_SWATHS * swath_m,
                          CORRIDOR_MAX_SWATHS * swath_m)  # fmt: skip
    if not len(k):
        return []
    track = _link(k, a, b, int(round(GAP_M / du)))
    window = edge_window_m(res, theta)
    tracks = []
    for t in np.unique(track):
        mine = track == t
        uu = u[k[mine]]
        if uu[-1] - uu[0] >= MIN_CORRIDOR_M:
            tracks.append((float(np.median(0.5 * (a[mine] + b[mine]))), uu, a[mine], b[mine]))
    tracks.sort(key=lambda tr: tr[0])
    out = []
    for number, (_, uu, aa, bb) in enumerate(tracks, start=1):
        out.extend(_parts(number, uu, aa, bb, d, n, window, need_m, res))
    for c in out:  # back to the grid's frame
        for name in ("narrowest", "centre", "samples"):
            setattr(c, name, getattr(c, name) + grid.origin)
    return out


def _parts(number, u, a, b, d, n, window, need_m, res):
    """Corridor `number`'s parts from its runs (along-track u, raw edges a < b across):
    the edges averaged over `window`, the width where it is flyable or not, a part per
    stretch of either. A single cross-section can lose up to 1.41 cells to the staircase
    (two edges' teeth at 45 degrees): one narrower than its window's width by more than
    RAW_SLACK_CELLS cells is a real narrowing (a post on the map, a bulging vine) that the
    window would dilute (two cells: the teeth and the profile's sampling)."""
    lo, hi = _windowed(a, u, window), _windowed(b, u, window)
    width = np.minimum(hi - lo, (b - a) + RAW_SLACK_CELLS * res)
    # Within half a window of the corridor's ends the rows end (their ends' staircase, a
    # half-window): those take the width of the nearest sample a half-window in.
    inner = np.flatnonzero((u >= u[0] + 0.5 * window) & (u <= u[-1] - 0.5 * window))
    if len(inner):
        width = width[np.clip(np.arange(len(u)), inner[0], inner[-1])]
    centre_s = 0.5 * (lo + hi)
    fly = width >= need_m
    # A dip under the need that is both short (under a window) and shallow (within a cell)
    # is the measure's own wobble at the threshold, not a narrowing: it does not cut.
    for i, j in _spans(fly):
        if not fly[i] and u[j - 1] - u[i] < window and width[i:j].min() > need_m - res:
            fly[i:j] = True
    spans = _spans(fly)
    # A ragged end (a row's last plant, the field's edge met at a slant) is no narrowing.
    while spans and not fly[spans[0][0]] and u[spans[0][1] - 1] - u[spans[0][0]] < MIN_CORRIDOR_M:
        spans.pop(0)
    while (
        spans and not fly[spans[-1][0]] and u[spans[-1][1] - 1] - u[spans[-1][0]] < MIN_CORRIDOR_M
    ):
        spans.pop()
    parts = [_corridor(number, u[i:j], centre_s[i:j], width[i:j], d, n, need_m) for i, j in spans]
    for p, c in enumerate(parts, start=1):
        c.part = p
        if c.flyable and c.length_m < MIN_CORRIDOR_M and len(parts) > 1:
            c.flyable = False
            c.reason = f"{c.length_m:.2f} m between narrowings: too short to fly"
    return parts


def _spans(mask):
    """The runs [(i, j)) of equal values of a boolean array, in order."""
    cut = np.flatnonzero(mask[1:] != mask[:-1]) + 1
    return list(zip(np.r_[0, cut], np.r_[cut, len(mask)], strict=True))


def _corridor(number, u, centre_s, width, d, n, need_m):
    """One part of a corridor: its samples, width and piecewise straight centre line."""
    k = int(np.argmin(width))
    samples = u[:, None] * d + centre_s[:, None] * n
    tol = max(_CENTRE_FIT_M, 0.25 * (float(width.min()) - need_m))
    points = []
    for ua, ub, (c0, c1) in _fit_pieces(u, centre_s, tol):
        points.extend([ua * d + (c0 + c1 * ua) * n, ub * d + (c0 + c1 * ub) * n])
    centre = np.array(points) if points else samples[[0, -1]]
    keep = np.r_[True, np.linalg.norm(np.diff(centre, axis=0), axis=1) > 1e-9]
    c = Corridor(
        index=number,
        u0=float(u[0]),
        u1=float(u[-1]),
        width_m=float(width[k]),
        mean_width_m=float(width.mean()),
        narrowest=samples[k],
        centre=centre[keep],
        samples=samples,
        half_widths=0.5 * width,
    )
    c.flyable = c.width_m >= need_m
    if not c.flyable:
        c.reason = f"{c.width_m:.2f} m wide, {need_m:.2f} m needed"
    return c


def row_cells(grid: OccupancyGrid):
    """The occupied cells not joined to the map's border: the rows (and whatever else stands
    inside the field), not the field's edge and the world outside it."""
    labels, count, edge = grid.occupied_components()
    border = np.zeros(count + 1, bool)
    border[edge] = True
    border[0] = True
    return ~border[labels]


def row_direction(grid: OccupancyGrid):
    """The rows' direction (rad) from the map: the principal axis of the rows' pooled
    scatter (a row: an occupied component not joined to the map's border, at least
    ROW_ELONGATION times as long as it is wide; of the rows whose own axis lies within
    ROW_SPREAD_DEG of their length-weighted median). None when no row stands apart (no rows,
    or rows that run into the field's edge): the ISOA then searches the orientation."""
    labels, count, border = grid.occupied_components()
    if count < 2:
        return None
    i, j = np.nonzero(labels)
    lab = labels[i, j]
    n = np.bincount(lab, minlength=count + 1).astype(float)
    x, y = j.astype(float), i.astype(float)
    sums = [np.bincount(lab, w, minlength=count + 1) for w in (x, y, x * x, y * y, x * y)]
    with np.errstate(invalid="ignore", divide="ignore"):
        mx, my = sums[0] / n, sums[1] / n
        cxx, cyy, cxy = sums[2] / n - mx * mx, sums[3] / n - my * my, sums[4] / n - mx * my
    angle = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)  # the principal axis
    spread = np.sqrt(np.maximum((cxx - cyy) ** 2 + 4.0 * cxy**2, 0.0))
    major, minor = 0.5 * (cxx + cyy + spread), 0.5 * (cxx + cyy - spread)
    row = (n > 0) & (major >= ROW_ELONGATION**2 * np.maximum(minor, 1e-12))
    row[border] = False
    row[0] = False
    if not row.any():
        return None
    idx = np.flatnonzero(row)
    length = np.sqrt(major[idx])
    order = np.argsort(angle[idx])
    median = angle[idx][order][np.searchsorted(np.cumsum(length[order]), 0.5 * length.sum())]
    off = np.remainder(angle[idx] - median + 0.5 * np.pi, np.pi) - 0.5 * np.pi  # axial
    near = idx[np.abs(off) < math.radians(ROW_SPREAD_DEG)]
    # The rows' pooled scatter (each about its own centre): the least-squares direction of
    # them all, in which a long row counts for its length (a short one's axis, a few cells
    # of staircase, is the least sure).
    sxx, syy, sxy = (float(np.sum(n[near] * c[near])) for c in (cxx, cyy, cxy))
    return float(0.5 * math.atan2(2.0 * sxy, sxx - syy))


def without_corridors(grid: OccupancyGrid, corridors):
    """`grid` with the corridors' bands (their measured half width, and a cell) not free:
    where the airframe does not fit, no join of the path may go either."""
    if not corridors:
        return grid
    free = grid.free.copy()
    res = grid.resolution
    for c in corridors:
        along = np.diff(c.samples, axis=0, prepend=c.samples[:1])
        along[0] = along[1] if len(along) > 1 else (1.0, 0.0)
        normal = np.column_stack([-along[:, 1], along[:, 0]])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        reach = c.half_widths + res
        for t in np.linspace(-1.0, 1.0, int(2 * reach.max() / (0.5 * res)) + 2):
            p = c.samples + (t * reach)[:, None] * normal
            i, j = grid.to_cell(p[:, 0], p[:, 1])
            ok = (i >= 0) & (i < free.shape[0]) & (j >= 0) & (j < free.shape[1])
            free[i[ok], j[ok]] = False
    return OccupancyGrid(free, res, grid.origin.copy())


def corridor_segment(c: Corridor, clearance, roomy: OccupancyGrid, inside_m):
    """The main segment(s) along a flyable corridor: its centre line, extended at both ends
    along its end pieces as long as the clearance stays at least `inside_m` (the corridor's
    own rule), then drawn back into `roomy` (where the path's joins and turns go). Cut where
    the centre line itself comes nearer than `inside_m` to the canopy (a post on the map).
    An end with no way into `roomy` (the corridor narrows there, or meets the field's edge)
    is a dead end: the segment is flown there and back. [(M, 2) polylines]."""
    res = clearance.resolution
    line = c.centre.copy()
    line[0], open0 = _extend(line[0], line[0] - line[1], clearance, roomy, inside_m, res)
    line[-1], open1 = _extend(line[-1], line[-1] - line[-2], clearance, roomy, inside_m, res)
    pts, at = _densify_polyline(line, 0.5 * res)
    ok = clearance.at(pts) >= inside_m
    out = []
    cut = np.flatnonzero(ok[1:] != ok[:-1]) + 1
    for i, j in zip(np.r_[0, cut], np.r_[cut, len(pts)], strict=True):
        if not ok[i] or np.linalg.norm(pts[j - 1] - pts[i]) < MIN_CORRIDOR_M:
            continue
        inner = line[(at > i) & (at < j - 1)]
        seg = np.vstack([pts[i], inner, pts[j - 1]])
        ends_open = (open0 and i == 0, open1 and j == len(pts))
        if ends_open == (False, False):
            continue  # no way in: narrower than the airframe at both ends
        if not ends_open[1]:
            seg = np.vstack([seg, seg[-2::-1]])  # in and back out
        elif not ends_open[0]:
            seg = np.vstack([seg[::-1], seg[1:]])
        out.append(seg)
    c.pieces = [(p[0], p[-1]) for p in out]
    if not out and not (open0 or open1):
        c.note = NO_WAY_IN
    return out


def _extend(end, direction, clearance, roomy, inside_m, res, max_m=50.0):
    """The corridor's end moved out along `direction` while the clearance stays at least
    inside_m, then back to the last point (less a cell) in `roomy`: (end, True); where no
    point of it is, the end drawn a cell back in: (end, False), a dead end."""
    d = direction / np.linalg.norm(direction)
    pts = end + np.arange(0.0, max_m, 0.5 * res)[:, None] * d
    ok = clearance.at(pts) >= inside_m
    last = int(np.argmin(ok)) - 1 if not ok.all() else len(pts) - 1
    inside = np.flatnonzero(roomy.is_free(pts[: last + 1, 0], pts[: last + 1, 1]))
    if len(inside):
        return pts[inside[max(len(inside) - 3, 0)]], True
    return end - 2.0 * res * d, False


def _densify_polyline(line, step):
    """Points every `step` or less along a polyline, and the index among them of each of its
    vertices."""
    pts, at = [line[:1]], [0]
    for a, b in zip(line[:-1], line[1:], strict=True):
        m = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        pts.append(a + (b - a) * (np.arange(1, m + 1)[:, None] / m))
        at.append(at[-1] + m)
    return np.concatenate(pts), np.array(at)


class CorridorBands:
    """The corridors' bands (within each one's half width of its measured centre), looked
    up for many points at once."""

    def __init__(self, corridors):
        from scipy.spatial import cKDTree

        self.count = len(corridors)
        if corridors:
            self.samples = np.vstack([c.samples for c in corridors])
            self.half = np.concatenate([c.half_widths for c in corridors])
            self.owner = np.concatenate(
                [np.full(len(c.samples), k) for k, c in enumerate(corridors)]
            )
            self.tree = cKDTree(self.samples)

    def inside(self, points):
        """Per point (K, 2): the index of the corridor whose band holds it, or -1."""
        points = np.atleast_2d(points)
        if not self.count:
            return np.full(len(points), -1)
        dist, k = self.tree.query(points)
        return np.where(dist < self.half[k], self.owner[k], -1)


def in_corridor(p0, p1, bands: CorridorBands):
    """Whether the straight segment p0-p1 runs inside a corridor's band anywhere (a beam line
    down a corridor, which the corridor's own segment flies instead)."""
    m = max(int(np.linalg.norm(p1 - p0) / 0.25), 2)
    pts = p0 + np.linspace(0.0, 1.0, m)[:, None] * (p1 - p0)
    return bool(np.any(bands.inside(pts) >= 0))


def covered_shares(corridors, path_points):
    """Per corridor: the share of its measured centre points within its half width of the
    path's points (a path sampled densely: every quarter metre, a few times finer than any
    corridor's half width)."""
    if not corridors or not len(path_points):
        return [0.0] * len(corridors)
    from scipy.spatial import cKDTree

    tree = cKDTree(np.asarray(path_points)[:, :2])
    out = []
    for c in corridors:
        dist, _ = tree.query(c.samples)
        out.append(float(np.mean(dist <= np.maximum(c.half_widths, 1e-3))))
    return out


def corridor_coverage(corridors, shares=None, blocked=None):
    """The share of the flyable corridors' length covered, each corridor counted by its
    `shares` entry (default: its planned coverage) over its length less its `blocked` share
    (what no flight can reach: sim.verdict.truly_blocked; default none); 1.0 when none is
    flyable."""
    shares = [c.planned_coverage for c in corridors] if shares is None else shares
    blocked = [0.0] * len(corridors) if blocked is None else blocked
    fly = [(c.length_m * (1.0 - b), f)
           for c, f, b in zip(corridors, shares, blocked, strict=True) if c.flyable]  # fmt: skip
    total = sum(w for w, _ in fly)
    if total <= 0.0:
        return 1.0
    return float(sum(w * f for w, f in fly) / total)
