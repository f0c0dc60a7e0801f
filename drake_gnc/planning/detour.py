"""Detours past what the map missed: the search above the improved APF (docs/replanner.md
[search]).

When the APF cannot pass an obstacle (the barrier covers the corner it aims at, no room
beside and no flying over, no progress), the re-planner asks this module for a way: an A*
search on a grid of the free space the airframe's centre may take (the canopy's clearance,
world.clearance) less the barriers of the obstacles sensed, from where the carrot is to where
the coverage path is clear again. The route is shortened by line of sight and every piece of
it is checked exactly against the canopy's clearance and the obstacles' barriers; the APF
then takes it a goal at a time.

Plain functions on numpy arrays, with the A* compiled (numba): a re-plan on a hectare takes
tens of milliseconds, more for the longest routes (bench/run_all.py's `detour` section,
docs/replanner.md [search]).
"""

from __future__ import annotations

import functools
import heapq
import math
from dataclasses import dataclass

import numba
import numpy as np

from drake_gnc.world.clearance import edge_tolerance_m

njit = functools.partial(numba.njit, cache=True, nogil=True)

SEARCH_CELL_M = 0.1  # the search grid's cell (the map's own when coarser)
# The reference, a filtered carrot that stops at each goal until the reference is this near
# it, cuts a route's corner by about this much: a route keeps it beyond its limits.
SETTLE_M = 0.03
_WINDOW_PAD_M = 20.0  # the first search's window round its ends; then the whole field
# A straight piece between two cell centres outside a disc dips into it by a millimetre at
# most (its chord's sagitta): the discs hold SETTLE_M beyond the barrier for it.
_DISC_TOLERANCE_M = 0.005
_SAMPLE_M = 0.02  # a route's pieces are checked this often


@dataclass(frozen=True)
class DetourMap:
    """The search grid: at each cell centre, whether the airframe's centre may be there
    (its clearance from the canopy at least `least_m`), and the fine clearance to check a
    route's pieces exactly."""

    free: np.ndarray  # (rows, cols) bool, row 0 at the map's lower edge
    origin: np.ndarray  # (2,) m: the grid's lower left corner (the map's)
    cell_m: float
    clearance: object  # world.clearance.Clearance of the map
    least_m: float  # m: the least clearance from the canopy of any point of a route

    @classmethod
    def build(cls, field, least_m):
        """The search grid of `field` (world.field.Field) whose cells' centres keep at least
        `least_m` from the canopy (and the map's edge)."""
        g, clearance = field.grid, field.clearance
        cell = max(SEARCH_CELL_M, g.resolution)
        x0, x1, y0, y1 = g.extent
        cols, rows = int((x1 - x0) // cell), int((y1 - y0) // cell)
        xs = x0 + (np.arange(cols) + 0.5) * cell
        ys = y0 + (np.arange(rows) + 0.5) * cell
        # The map cell holding each centre bounds its clearance (a distance moves by at most
        # the way between the two centres); the exact one only where the bounds straddle.
        fj = np.minimum(((xs - x0) // g.resolution).astype(int), g.shape[1] - 1)
        fi = np.minimum(((ys - y0) // g.resolution).astype(int), g.shape[0] - 1)
        cx, cy = g.cell_centres(fi, fj)
        free = np.zeros((rows, cols), bool)
        for i in range(rows):  # a row at a time: a 10 ha field has 10^7 cells
            own = clearance.centre_m[fi[i], fj].astype(float) - 0.5 * g.resolution
            off = np.hypot(xs - cx, ys[i] - cy[i])
            free[i] = own - off >= least_m
            unsure = np.flatnonzero(~free[i] & (own + off >= least_m))
            if len(unsure):
                pts = np.column_stack([xs[unsure], np.full(len(unsure), ys[i])])
                free[i, unsure] = clearance.at(pts) >= least_m
        return cls(free, np.array([x0, y0]), cell, clearance, float(least_m))


def route_least_m(field, barrier_extra_m=0.0):
    """The least clearance from the canopy (m) a route keeps: vehicle.radius + safety_radius
    less what the map's cells cannot tell (the planned trajectory's rule, plan.
    plan_clearance_m) plus SETTLE_M, so that the reference, within SETTLE_M of the route,
    keeps what the planned one does."""
    return field.inflation_m - edge_tolerance_m(field.grid.resolution) + SETTLE_M + barrier_extra_m


def blocking_discs(obstacles, barrier_m, altitude_agl_m):
    """The discs a route must keep out of: every obstacle whose top comes within the
    barrier of the flight's height over its ground (`altitude_agl_m`; a lower one is passed
    over as the path flies), grown by its barrier and SETTLE_M. Returns ((M, 3): x, y,
    radius m; (M,): each disc's obstacle index)."""
    owners = [k for k, c in enumerate(obstacles) if c.height + barrier_m > altitude_agl_m]
    discs = [
        (obstacles[k].x, obstacles[k].y, obstacles[k].radius + barrier_m + SETTLE_M) for k in owners
    ]
    return np.array(discs, float).reshape(-1, 3), np.array(owners, int)


def disc_clearance(points, discs):
    """Each point's (K, 2) least distance (m) outside the discs (negative inside); +inf
    without discs."""
    points = np.asarray(points, float).reshape(-1, 2)
    if not len(discs):
        return np.full(len(points), np.inf)
    d = np.hypot(points[:, None, 0] - discs[None, :, 0], points[:, None, 1] - discs[None, :, 1])
    return (d - discs[None, :, 2]).min(axis=1)


def along(a, b, step=_SAMPLE_M):
    """Points (K, 2) from a to b, its ends included, at most `step` apart."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(int(math.ceil(np.hypot(*(b - a)) / step)), 1)
    return a + (b - a) * (np.arange(n + 1)[:, None] / n)


def piece_is_clear(dmap: DetourMap, discs, a, b):
    """Whether the straight piece a-b keeps the route's clearance from the canopy, less half
    of SETTLE_M, and stays out of the discs, sampled every _SAMPLE_M (a distance dips by at
    most half that between two samples: the route keeps least_m less 2.5 cm, which holds
    SETTLE_M of room over the planned trajectory's clearance)."""
    pts = along(a, b)
    if (dmap.clearance.at(pts) < dmap.least_m - 0.5 * SETTLE_M).any():
        return False
    return bool((disc_clearance(pts, discs) >= -_DISC_TOLERANCE_M).all())


COARSE = 5  # search cells to a side of the coarse grid that guides the A* (0.5 m)


@njit
def _coarse_hops(free, gi, gj, k):
    """Hops (8-connected, any step 1) from the goal's coarse cell to each coarse cell of
    k x k search cells, a coarse cell passable when any of its cells is free; -1 where none
    reaches. Optimistic: a way of free cells always has a coarse way beside it."""
    H, W = free.shape
    hc, wc = (H + k - 1) // k, (W + k - 1) // k
    ok = np.zeros((hc, wc), np.bool_)
    for i in range(H):
        for j in range(W):
            if free[i, j]:
                ok[i // k, j // k] = True
    hops = np.full((hc, wc), -1, np.int64)
    queue = np.empty(hc * wc, np.int64)
    queue[0] = (gi // k) * wc + gj // k
    hops[gi // k, gj // k] = 0
    head, tail = 0, 1
    while head < tail:
        u = queue[head]
        head += 1
        ui, uj = u // wc, u % wc
        for vi in range(max(ui - 1, 0), min(ui + 2, hc)):
            for vj in range(max(uj - 1, 0), min(uj + 2, wc)):
                if ok[vi, vj] and hops[vi, vj] < 0:
                    hops[vi, vj] = hops[ui, uj] + 1
                    queue[tail] = vi * wc + vj
                    tail += 1
    return hops


@njit
def _astar(free, si, sj, gi, gj, k=COARSE):
    """Shortest 8-connected path of free cells from (si, sj) to (gi, gj) (a diagonal step
    needs both cells beside it free), by A*: (K, 2) cells, empty when there is none.

    Its heuristic is the larger of the octile distance and k (h - 1), h the coarse hops to
    the goal (_coarse_hops): k steps of a path move its coarse cell by one hop at most, so a
    path from a cell h hops away is at least k (h - 1) long. Both are lower bounds, so the
    path is the shortest; the coarse one sees the way round a row or back along a corridor
    that the straight line misses, and keeps the search off the rest of the field. The
    bound is not consistent, so a cell is expanded again when a shorter way to it is found."""
    H, W = free.shape
    n = H * W
    hops = _coarse_hops(free, gi, gj, k)
    g = np.full(n, np.inf)
    best_f = np.full(n, np.inf)
    parent = np.full(n, -1, np.int64)
    start, goal = si * W + sj, gi * W + gj
    if hops[si // k, sj // k] < 0:
        return np.zeros((0, 2), np.int64)
    g[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        f, u = heapq.heappop(heap)
        if f > best_f[u]:
            continue  # a stale entry: a shorter way to u was pushed since
        if u == goal:
            break
        ui, uj = u // W, u % W
        for di in range(-1, 2):
            for dj in range(-1, 2):
                if di == 0 and dj == 0:
                    continue
                vi, vj = ui + di, uj + dj
                if vi < 0 or vi >= H or vj < 0 or vj >= W or not free[vi, vj]:
                    continue
                if di != 0 and dj != 0 and not (free[ui + di, uj] and free[ui, uj + dj]):
                    continue
                h_coarse = hops[vi // k, vj // k]
                if h_coarse < 0:
                    continue  # no way of free cells from there reaches the goal
                v = vi * W + vj
                step = 1.4142135623730951 if di != 0 and dj != 0 else 1.0
                new = g[u] + step
                if new < g[v]:
                    g[v] = new
                    parent[v] = u
                    dx, dy = abs(vi - gi), abs(vj - gj)
                    h = max(max(dx, dy) + 0.41421356237309515 * min(dx, dy), k * (h_coarse - 1.0))
                    best_f[v] = new + h
                    heapq.heappush(heap, (new + h, v))
    if not np.isfinite(g[goal]):
        return np.zeros((0, 2), np.int64)
    return _cells_back(parent, start, goal, W)


@njit
def _cells_back(parent, start, goal, W):
    """The cells (K, 2) from start to goal, following `parent` back from the goal."""
    count, u = 1, goal
    while u != start:
        u = parent[u]
        count += 1
    out = np.zeros((count, 2), np.int64)
    u = goal
    for q in range(count - 1, -1, -1):
        out[q, 0], out[q, 1] = u // W, u % W
        if q:
            u = parent[u]
    return out


def _cell_of(dmap, free, p, window, discs):
    """A free cell of `free` (the window's) whose centre p reaches by a clear piece, the
    nearest of those within half a metre; None when there is none."""
    i0, j0 = window
    c = dmap.cell_m
    r = int(math.ceil(0.5 / c))
    ci = int((p[1] - dmap.origin[1]) // c) - i0
    cj = int((p[0] - dmap.origin[0]) // c) - j0
    cand = []
    for i in range(ci - r, ci + r + 1):
        for j in range(cj - r, cj + r + 1):
            if 0 <= i < free.shape[0] and 0 <= j < free.shape[1] and free[i, j]:
                q = dmap.origin + (np.array([j + j0, i + i0]) + 0.5) * c
                cand.append((float(np.hypot(*(q - p))), i, j, q))
    for _, i, j, q in sorted(cand, key=lambda e: e[0]):
        if piece_is_clear(dmap, discs, p, q):
            return i, j
    return None


def find_route(dmap: DetourMap, start, goal, discs):
    """The shortest route (K, 2 m, start to goal) through the search grid that keeps out of
    `discs` (blocking_discs), shortened by line of sight, each piece clear (piece_is_clear);
    None when there is none. Searched in a window round the two ends first, then on the
    whole field."""
    start, goal = np.asarray(start, float)[:2], np.asarray(goal, float)[:2]
    if piece_is_clear(dmap, discs, start, goal):
        return np.array([start, goal])
    H, W = dmap.free.shape
    c = dmap.cell_m
    pad = int(math.ceil(_WINDOW_PAD_M / c))
    lo = np.floor((np.minimum(start, goal) - dmap.origin) / c).astype(int) - pad
    hi = np.floor((np.maximum(start, goal) - dmap.origin) / c).astype(int) + pad + 1
    windows = [(max(lo[1], 0), min(hi[1], H), max(lo[0], 0), min(hi[0], W)), (0, H, 0, W)]
    for i0, i1, j0, j1 in dict.fromkeys(windows):
        route = _route_in(dmap, start, goal, discs, (i0, i1, j0, j1))
        if route is not None:
            return route
    return None


def _route_in(dmap, start, goal, discs, window):
    i0, i1, j0, j1 = window
    c = dmap.cell_m
    free = _without_discs(dmap, discs, window)
    s = _cell_of(dmap, free, start, (i0, j0), discs)
    g = _cell_of(dmap, free, goal, (i0, j0), discs)
    if s is None or g is None:
        return None
    cells = _astar(free, s[0], s[1], g[0], g[1])
    if not len(cells):
        return None
    centres = dmap.origin + (cells[:, ::-1] + np.array([j0, i0]) + 0.5) * c
    return shorten(dmap, discs, [start, *centres, goal])


def shorten(dmap, discs, pts):
    """Line-of-sight shortening of a route: from each kept point, the farthest later point
    that a clear piece reaches, found by doubling the step and then halving it (the grid's
    neighbours always reach each other, to the sampling's tolerance)."""

    def clear(i, j):
        return piece_is_clear(dmap, discs, pts[i], pts[j])

    out, i, n = [pts[0]], 0, len(pts)
    while i < n - 1:
        lo, step = i + 1, 1
        while lo + step <= n - 1 and clear(i, lo + step):
            lo, step = lo + step, 2 * step
        hi = min(lo + step, n - 1)
        if hi > lo and lo + step > n - 1 and clear(i, hi):
            lo = hi
        while hi - lo > 1:  # lo reaches, hi does not
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if clear(i, mid) else (lo, mid)
        out.append(pts[lo])
        i = lo
    return np.array(out)


def _without_discs(dmap: DetourMap, discs, window=None):
    """The search grid's free cells (of `window` (i0, i1, j0, j1), default all) less those
    whose centre a disc holds."""
    H, W = dmap.free.shape
    i0, i1, j0, j1 = (0, H, 0, W) if window is None else window
    c = dmap.cell_m
    free = dmap.free[i0:i1, j0:j1].copy()
    ys = dmap.origin[1] + (np.arange(i0, i1) + 0.5) * c
    xs = dmap.origin[0] + (np.arange(j0, j1) + 0.5) * c
    for x, y, r in discs:  # within each disc's bounding box
        a, b = np.searchsorted(ys, y - r), np.searchsorted(ys, y + r)
        e, f = np.searchsorted(xs, x - r), np.searchsorted(xs, x + r)
        if a < b and e < f:
            free[a:b, e:f] &= np.hypot(xs[None, e:f] - x, ys[a:b, None] - y) > r
    return free


def reachable(dmap: DetourMap, discs, start, points):
    """Which points (K, 2) lie in the part of the search grid less the discs that `start`
    is in (8-connected, as the search moves): a route can only join the path there."""
    from scipy import ndimage

    free = _without_discs(dmap, discs)
    labels, _ = ndimage.label(free, structure=np.ones((3, 3), bool))
    H, W = free.shape

    def label_of(p):
        i = np.floor((p[:, 1] - dmap.origin[1]) / dmap.cell_m).astype(int)
        j = np.floor((p[:, 0] - dmap.origin[0]) / dmap.cell_m).astype(int)
        ok = (i >= 0) & (i < H) & (j >= 0) & (j < W)
        out = np.zeros(len(p), int)
        out[ok] = labels[i[ok], j[ok]]
        return out

    start = np.asarray(start, float)[:2]
    r = int(math.ceil(0.5 / dmap.cell_m))  # the start's cell may be just off the grid's free
    near = start + dmap.cell_m * np.array(
        [(a, b) for a in range(-r, r + 1) for b in range(-r, r + 1)]
    )
    around = label_of(near)
    around = around[around > 0]
    if not len(around):
        return np.zeros(len(points), bool)
    home = np.bincount(around).argmax()
    return label_of(np.asarray(points, float).reshape(-1, 2)) == home
