"""Battery sorties: the coverage path split at row ends into flights that each fit the
endurance, flown from home and back (docs/sorties.md).

A sortie is: take-off at home (a vertical climb), a transit through the inflated free space
to its first main segment, a run of consecutive main segments of the ISOA path with their
auxiliary joins, a transit back, and the landing. The ISOA visiting order is kept (it is
already a short boustrophedon); where the path is cut is chosen by dynamic programming to
minimise the time spent off the coverage (climbs, landings and transits). Transit lengths come
from one geodesic distance field of the free space around home, computed on a coarsened grid;
the dynamic programme starts from straight-line lower bounds and evaluates real transits only
for the ends its solutions use, until the solution it picks is made of real transits alone
(every other candidate is then costed from below, so none can be better).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from drake_gnc.errors import InputError
from drake_gnc.planning.isoa import CoveragePath, grid_graph, grid_path, segment_is_free, shortcut
from drake_gnc.world.grid import OccupancyGrid

# The hull (a sphere of vehicle.radius) stops this high over the pad: the motors are cut
# there. With no contact model the last centimetres of a landing are not simulated.
TOUCHDOWN_GAP_M = 0.05
_COARSE_CELLS = 1_000_000  # the geodesic field's grid: at most about this many cells
# Transits keep this much more room than the coverage where they can, the first that reaches
# the end point: a shortest path hugs what it passes, and the smoothed trajectory bulges by
# up to some 0.2 m beside a corner it stops at (more than a coverage margin of 0.1 m holds).
TRANSIT_ROOMS_M = (0.3, 0.15)


@dataclass
class Sortie:
    """One battery's flight: main segments `first`..`last` (ISOA order) between transits."""

    index: int  # from 1
    first: int
    last: int
    polyline: np.ndarray  # (M, 2) m, local frame: home, transit in, coverage, transit out, home
    kinds: list  # per piece of the polyline: "transit", "main" or "aux"
    transit_m: float  # transit in + out
    flight_time_s: float = 0.0  # planned, take-off to landing (set with the way-points)
    t_takeoff_s: float = 0.0
    t_landing_s: float = 0.0


def piece_time(length_m, speed_m_s, interval_s):
    """Seconds a straight piece takes between corners (waypoints.make_waypoints' timing)."""
    return max(math.ceil(length_m / (speed_m_s * interval_s) - 1e-9), 1) * interval_s


def polyline_time(vertices, speed_m_s, interval_s):
    lengths = np.linalg.norm(np.diff(np.asarray(vertices), axis=0), axis=1)
    return sum(piece_time(L, speed_m_s, interval_s) for L in lengths if L > 1e-9)


class HomeGeodesics:
    """Shortest paths from home through the free space `clear` (`roomy`, the inflated grid
    with the planning margin, kept `room_m` further from the canopy; `roomy` itself when
    None): Dijkstra once on a coarsened copy of that space (a coarse cell is free only when
    all its cells are, so its paths are free), then each transit shortened by line of sight
    and joined to home and to its end point through `roomy`."""

    def __init__(self, roomy: OccupancyGrid, home_xy, pad: OccupancyGrid, clear=None,
                 room_m=0.0):  # fmt: skip
        self.roomy, self.home, self.pad = roomy, np.asarray(home_xy, float), pad
        self.clear = roomy if clear is None else clear
        f = max(1, math.ceil(math.sqrt(roomy.free.size / _COARSE_CELLS)))
        h, w = (np.array(roomy.shape) // f) * f
        blocks = self.clear.free[:h, :w].reshape(h // f, f, w // f, f)
        self.coarse = OccupancyGrid(blocks.all(axis=(1, 3)), roomy.resolution * f, roomy.origin)
        rows, cols, wts = grid_graph(self.coarse.free, corner_cutting=False)
        n = self.coarse.free.size
        g = csr_matrix((wts * self.coarse.resolution, (rows, cols)), shape=(n, n))
        self._cache = {}
        # Home and the segments' ends lie in `roomy`, up to room_m from the clear space.
        self._reach = math.ceil(room_m / self.coarse.resolution) + 2
        # Home may be nearer the rows than the coverage's margin: it leaves through `pad`
        # (where the airframe's centre may be at all).
        self.start = self._attach(self.home, None, self.pad)
        if self.start is None:
            self.dist = np.full(n, np.inf)
            return
        self.dist, self.pred = dijkstra(
            g, directed=False, indices=self.start, return_predecessors=True
        )

    def _attach(self, p, dist, through=None):
        """The coarse cell near p that p sees in a straight line through `through` (default
        `roomy`), the cheapest by `dist` plus the line (None: no such cell within reach)."""
        through = self.roomy if through is None else through
        c, r = self.coarse, self._reach
        i0, j0 = c.to_cell(p[0], p[1])
        ii, jj = np.meshgrid(np.arange(i0 - r, i0 + r + 1), np.arange(j0 - r, j0 + r + 1))
        ii, jj = ii.ravel(), jj.ravel()
        ok = (ii >= 0) & (ii < c.shape[0]) & (jj >= 0) & (jj < c.shape[1])
        ii, jj = ii[ok], jj[ok]
        ok = c.free[ii, jj]
        ii, jj = ii[ok], jj[ok]
        nodes = ii * c.shape[1] + jj
        centres = np.column_stack(c.cell_centres(ii, jj))
        cost = np.hypot(*(centres - p).T) + (0.0 if dist is None else dist[nodes])
        for k in np.argsort(cost, kind="stable"):
            if not np.isfinite(cost[k]):
                break
            if segment_is_free(through, p, centres[k]):
                return int(nodes[k])
        return None

    def path_to(self, p):
        """The transit from home to p (K, 2), or None when p cannot be reached."""
        key = (round(float(p[0]), 9), round(float(p[1]), 9))
        if key in self._cache:
            return self._cache[key]
        p = np.asarray(p, float)
        if segment_is_free(self.pad, self.home, p):
            out = np.array([self.home, p])
        else:
            node = None if self.start is None else self._attach(p, self.dist)
            if node is None:
                self._cache[key] = None
                return None
            nodes = [node]
            while nodes[-1] != self.start:
                nodes.append(int(self.pred[nodes[-1]]))
            w = self.coarse.shape[1]
            idx = np.array(nodes[::-1])
            centres = np.column_stack(self.coarse.cell_centres(idx // w, idx % w))
            pts = [self.home, *shortcut(self.clear, _corners(centres)), p]
            # Coarse centres are free; a shortened piece is checked: any that is not is
            # replaced by the fine grid's shortest path between its ends.
            out = [pts[0]]
            for k, (a, b) in enumerate(zip(pts[:-1], pts[1:], strict=True)):
                grid = self.pad if k == 0 else self.roomy
                leg = [a, b] if segment_is_free(grid, a, b) else grid_path(grid, a, b)
                out.extend(leg[1:])
            out = np.array(out)
        self._cache[key] = out
        return out


class Transits:
    """Transits from home: through the first of `rooms` ([(room m, free space kept that much
    further from the canopy than `roomy`)], most room first) that reaches the end point,
    else through the whole free space; each space's geodesics built when first needed."""

    def __init__(self, roomy, home_xy, pad, rooms=()):
        self.roomy, self.home, self.pad = roomy, np.asarray(home_xy, float), pad
        self._rooms = [*rooms, (0.0, None)]
        self._spaces = []

    def lower_bound_m(self, p):
        return float(np.hypot(*(np.asarray(p) - self.home)))

    def path_to(self, p):
        for k, (room_m, clear) in enumerate(self._rooms):
            if k == len(self._spaces):
                self._spaces.append(HomeGeodesics(self.roomy, self.home, self.pad, clear, room_m))
            leg = self._spaces[k].path_to(p)
            if leg is not None:
                return leg
        return None


def _corners(points):
    """The points where a grid path turns (collinear runs dropped)."""
    if len(points) <= 2:
        return list(points)
    d = np.diff(points, axis=0)
    turn = np.abs(d[1:, 0] * d[:-1, 1] - d[1:, 1] * d[:-1, 0]) > 1e-12
    return [points[0], *points[1:-1][turn], points[-1]]


def main_runs(path: CoveragePath):
    """Each main segment's first and last piece in the path's polyline, in flight order (a
    corridor's centre line may be several pieces)."""
    runs = []
    for k, kind in enumerate(path.kinds):
        if kind != "main":
            continue
        if runs and runs[-1][1] == k - 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    return np.array(runs, int).reshape(-1, 2)


def plan_sorties(path: CoveragePath, roomy, pad, rooms, home_xy, usable_s, climb_s, speed,
                 interval, file):  # fmt: skip
    """Split `path` into sorties of at most `usable_s` seconds of flight (take-off to
    landing; `climb_s` for the climb and again for the landing), their transits through
    `roomy` (home's first leg through `pad`, the free space of the airframe's centre; where
    there is room, through the first of `rooms` that reaches: Transits). Returns (sorties,
    figures)."""
    transits = Transits(roomy, home_xy, pad, rooms)
    costs = _SortieCosts(path, transits, speed, interval, file)
    n = len(costs.mains)
    # The split is costed from the transits' lower bounds; the transits it uses are then
    # made exactly, until it uses exact ones alone.
    while True:
        cuts = (
            [(0, n - 1)]
            if not np.isfinite(usable_s)
            else _split(n, usable_s, climb_s, costs.transit_s, costs.coverage_s, file)
        )
        missing = [
            (k, j) for a, b in cuts for k, j in (("in", a), ("out", b)) if (k, j) not in costs.exact
        ]
        if not missing:
            break
        for k, j in missing:
            costs.evaluate(k, j)
    sorties = [costs.sortie(i + 1, a, b) for i, (a, b) in enumerate(cuts)]
    return sorties, costs.figures(sorties, usable_s, climb_s)


class _SortieCosts:
    """The times plan_sorties weighs: each main segment's coverage (the path's pieces from
    it), and the transit to its start ("in") or from its end ("out"): a straight-line lower
    bound until `evaluate` makes it exactly (`exact`: (kind, segment) -> (s, polyline))."""

    def __init__(self, path, geo, speed, interval, file):
        self.path, self.geo, self.speed, self.interval, self.file = path, geo, speed, interval, file
        self.mains = main_runs(path)  # (S, 2): first and last piece
        v = path.vertices
        piece_s = np.array(
            [piece_time(L, speed, interval) for L in np.linalg.norm(np.diff(v, axis=0), axis=1)]
        )
        self.cum = np.concatenate([[0.0], np.cumsum(piece_s)])
        self.starts, self.ends = v[self.mains[:, 0]], v[self.mains[:, 1] + 1]
        self.exact = {}

    def _end(self, kind, j):
        return self.starts[j] if kind == "in" else self.ends[j]

    def transit_s(self, kind, j):
        if (kind, j) in self.exact:
            return self.exact[(kind, j)][0]
        return piece_time(self.geo.lower_bound_m(self._end(kind, j)), self.speed, self.interval)

    def evaluate(self, kind, j):
        p = self._end(kind, j)
        leg = self.geo.path_to(p)
        if leg is None:
            raise InputError(
                self.file,
                "home",
                f"main segment {j + 1} at ({p[0]:.2f}, {p[1]:.2f}) m cannot be reached from home "
                "through the free space",
            )
        self.exact[(kind, j)] = (polyline_time(leg, self.speed, self.interval), leg)

    def coverage_s(self, j0, j1):
        return self.cum[self.mains[j1, 1] + 1] - self.cum[self.mains[j0, 0]]

    def sortie(self, index, a, b):
        """Sortie `index` over main segments a..b: home, transit in, coverage, transit out,
        home."""
        mains, path = self.mains, self.path
        leg_in, leg_out = self.exact[("in", a)][1], self.exact[("out", b)][1][::-1]
        cover = path.vertices[mains[a, 0] : mains[b, 1] + 2]
        poly = np.vstack([leg_in, cover[1:], leg_out[1:]])
        kinds = (
            ["transit"] * (len(leg_in) - 1)
            + path.kinds[mains[a, 0] : mains[b, 1] + 1]
            + ["transit"] * (len(leg_out) - 1)
        )
        keep = np.r_[True, np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-9]
        kinds = [k for k, ok in zip(kinds, keep[1:], strict=True) if ok]
        transit = sum(
            float(np.linalg.norm(np.diff(L, axis=0), axis=1).sum()) for L in (leg_in, leg_out)
        )
        return Sortie(index, int(a), int(b), poly[keep], kinds, transit)

    def figures(self, sorties, usable_s, climb_s):
        """The transit flown against a lower bound on any split's: at least ceil(coverage /
        room) sorties, each starting at a different segment and ending at another, reached
        in straight lines."""
        cum, mains = self.cum, self.mains
        room = usable_s - 2 * climb_s
        n_min = max(math.ceil((cum[mains[-1, 1] + 1] - cum[mains[0, 0]]) / room - 1e-9), 1)
        bound = sum(
            float(np.sort(np.hypot(*(q - self.geo.home).T))[:n_min].sum())
            for q in (self.starts, self.ends)
        )
        return {
            "transit_m": float(sum(s.transit_m for s in sorties)),
            "transit_lower_bound_m": bound,
            "min_sorties": n_min,
        }


def _split(n, usable_s, climb_s, transit_s, coverage_s, file):
    """The cuts [(first, last)] of main segments 0..n-1 into sorties of at most `usable_s`
    that spend the least time off the coverage (dynamic programming over the cut points)."""
    best = np.full(n + 1, np.inf)
    choice = np.zeros(n + 1, int)
    best[0] = 0.0
    for j1 in range(n):
        for j0 in range(j1, -1, -1):
            cover = coverage_s(j0, j1)
            if cover + 2 * climb_s > usable_s:
                break
            total = 2 * climb_s + transit_s("in", j0) + cover + transit_s("out", j1)
            if total <= usable_s and best[j0] + total - cover < best[j1 + 1]:
                best[j1 + 1], choice[j1 + 1] = best[j0] + total - cover, j0
    if not np.isfinite(best[n]):
        # The coverage up to segment p splits into sorties; no sortie from there takes p on.
        p = int(np.flatnonzero(np.isfinite(best)).max())
        need = 2 * climb_s + transit_s("in", p) + coverage_s(p, p) + transit_s("out", p)
        raise InputError(
            file,
            "endurance",
            f"no split into sorties of at most {usable_s:.0f} s (endurance less its reserve) "
            f"covers main segment {p + 1} and those after it; alone, with its take-off, "
            f"transits and landing, it needs {need:.0f} s",
        )
    cuts, j = [], n
    while j > 0:
        cuts.append((int(choice[j]), j - 1))
        j = choice[j]
    return cuts[::-1]


def way_home(path: CoveragePath, pad: OccupancyGrid, home_xy):
    """The way back from the coverage path's end to home (K, 2), m, local frame, through the
    free space the sorties' transits take (None when there is none): the paper's flight ends
    at its last corner, and an autopilot mission flies home from there to land."""
    leg = Transits(path.roomy, home_xy, pad).path_to(path.vertices[-1])
    return None if leg is None else leg[::-1]
