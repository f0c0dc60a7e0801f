"""Coverage path by the Iterative Structured Orientation Algorithm (paper Sec. 2.2).

The published algorithm and our departures from it: docs/coverage.md.

A beam of parallel main lines `swath_width` apart at orientation theta, cut by the inflated
obstacles into main segments, joined by auxiliary segments into one boustrophedon path.
Beyond the original (docs/coverage.md [published], [departures]):
- theta is refined coarse to fine from seeds: a 10-degree grid and the row direction read off
  the map's 2D spectrum (rows `swath_width` apart make a peak at spatial frequency
  1/swath_width normal to them), because on a large field the objective's basin around the
  row direction is narrower than any affordable grid (about swath / field length);
- the objective is the estimated path length *plus* a penalty on free cells the beam leaves
  uncovered, so lines on the vine rows never win;
- the beam's offset is searched: it starts at the phase of the free corridors (the first
  Fourier coefficient of the free cells' cross-track position, period `swath_width`) and is
  refined, so main lines run down the corridors' centres;
- auxiliary segments are straight where free, else the shortest 8-connected grid path,
  shortened by line-of-sight;
- the visiting order is nearest-end greedy from each extreme segment, the shortest kept.
"""

from __future__ import annotations

import functools
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from drake_gnc.errors import NothingToCover, TooNarrow
from drake_gnc.planning.corridors import (
    NO_WAY_IN,
    CorridorBands,
    corridor_coverage,
    corridor_segment,
    covered_shares,
    find_corridors,
    in_corridor,
    row_direction,
    without_corridors,
)
from drake_gnc.world.clearance import edge_tolerance_m
from drake_gnc.world.grid import OccupancyGrid

_UNCOVERED_PENALTY = 8.0  # metres of path charged per metre of swath left uncovered
_SEGMENT_CHARGE = 2.0  # swaths of path charged per main segment: its join and two stops
_SIDE_REACH = 0.16  # swaths: how far beside a main line the corridor should stay free
_NEAR_PENALTY = 1.0  # metres of path charged per metre of line that hugs an obstacle
_OBJECTIVE_CELLS = 60_000  # free cells sampled to score an orientation
_COVERAGE_CELLS = 400_000  # free cells sampled to report coverage on big maps

_WORKERS = os.cpu_count() or 1  # threads scoring beams (their look-ups release the GIL)

njit = functools.partial(numba.njit, cache=True, nogil=True)


@dataclass
class CoveragePath:
    """The planned path: corners in flight order and its figures."""

    vertices: np.ndarray  # (M, 2) corners of the polyline, m, map frame
    kinds: list  # per piece vertices[k] -> vertices[k+1]: "main" or "aux"
    theta_rad: float  # orientation of the main lines (from +x, counter-clockwise)
    offset_m: float  # cross-track position of the beam (line k at offset + k * swath)
    n_main_segments: int
    length_m: float
    turns: int
    coverage_fraction: float
    min_clearance_m: float
    planning_time_s: float
    main_segments: list = field(default_factory=list)  # [(p_start, p_end)] in flight order
    corridors: list = field(default_factory=list)  # corridors.Corridor, across the rows
    roomy: OccupancyGrid | None = None  # where its joins went: inflated, narrow corridors out
    unreachable: list = field(default_factory=list)  # [(point, length m)] segments left out

    @property
    def corridor_coverage_fraction(self):
        """The share of the flyable corridors' length the path covers (1 without any)."""
        return corridor_coverage(self.corridors)

    @property
    def theta_deg(self):
        return float(np.degrees(self.theta_rad))


def _axes(theta):
    d = np.array([np.cos(theta), np.sin(theta)])
    n = np.array([-np.sin(theta), np.cos(theta)])
    return d, n


class _Beam:
    """Main lines at one orientation: free samples along each line, cut into segments."""

    def __init__(self, planner, theta, offset, step_cells=0.5):
        self.theta, self.offset = theta, offset
        p = planner
        d, n = _axes(theta)
        s_all = p.corners @ n
        u_all = p.corners @ d
        w = p.swath
        k0 = int(np.floor((s_all.min() - offset) / w))
        k1 = int(np.ceil((s_all.max() - offset) / w))
        self.k = np.arange(k0, k1 + 1)
        self.s = offset + self.k * w
        self.h = p.grid.resolution * step_cells
        self.cell = p.grid.resolution
        self.u = np.arange(u_all.min(), u_all.max() + self.h, self.h)
        self.free = p.inflated.free_on_lines(self.s, self.u, n, d)  # (lines, samples)
        self.d, self.n, self.swath = d, n, w
        # Free samples with an inflated obstacle within _SIDE_REACH swaths: lines off the
        # corridors' centres (or crossing them at an angle) pay for it.
        self.near = int(np.count_nonzero(self.free & ~p.deep.free_on_lines(self.s, self.u, n, d)))
        self.line, self.a, self.b = self._cut(p.min_segment)  # the main segments
        # The samples the path flies: those of the main segments (a free stretch shorter than
        # a segment, where a line crosses a corridor, covers nothing), as runs [lo, hi) of
        # sample indices in (line, start) order, disjoint (each in its own free stretch).
        lo, hi = np.searchsorted(self.u, self.a), np.searchsorted(self.u, self.b, "right")
        keep = hi > lo
        self.runs = self.line[keep], lo[keep], hi[keep]

    @property
    def segments(self):
        """The main segments: (line index, start, end along the line, m)."""
        return list(zip(self.line.tolist(), self.a.tolist(), self.b.tolist(), strict=True))

    def _cut(self, min_len):
        f = np.pad(self.free, ((0, 0), (1, 1)))
        diff = np.diff(f.astype(np.int8), axis=1)
        li, st = np.nonzero(diff == 1)
        _, en = np.nonzero(diff == -1)  # row-major order pairs starts and ends
        # Ends pulled in by a cell so a smoothed trajectory's overshoot stays in free space.
        u0 = self.u[st] + self.cell
        u1 = self.u[en - 1] - self.cell
        keep = (u1 - u0) >= min_len
        return li[keep], u0[keep], u1[keep]

    def cost(self, planner):
        """Estimated path length (main lengths + a charge per segment) + uncovered penalty."""
        lengths = sum((self.b - self.a).tolist())  # in order, as the path adds them
        near = self.near * self.h
        uncovered = (1.0 - self.coverage(planner.sample_xy)) * planner.free_area / planner.swath
        return (
            lengths
            + len(self.line) * _SEGMENT_CHARGE * planner.swath
            + _NEAR_PENALTY * near
            + _UNCOVERED_PENALTY * uncovered
        )

    def coverage(self, xy):
        """Share of the points xy within swath/2 of a flown sample of their nearest line."""
        if not len(self.line):
            return 0.0
        spacing = self.s[1] - self.s[0] if len(self.s) > 1 else 1.0
        half = 0.5 * spacing if len(self.s) > 1 else 0.0
        return float(
            _covered(xy @ self.n, xy @ self.d, self.s, spacing, half, self.u, *self.runs).mean()
        )


@njit
def _covered(s, u, lines, spacing, half, samples, run_line, run_lo, run_hi):
    """Beam.coverage's test of each point (cross-track s, along-track u): is a flown sample of
    its nearest line within the chord of the circle of radius `half` round it? The runs
    (line, [lo, hi) of sample indices) are disjoint and in (line, start) order, so on a line
    the last run starting before the window's end is the only one that can reach into it (a
    window may hold no sample at all)."""
    n_lines = len(lines)
    first = np.searchsorted(run_line, np.arange(n_lines + 1))  # each line's runs
    out = np.zeros(len(s), np.bool_)
    for k in range(len(s)):
        li = int(np.rint((s[k] - lines[0]) / spacing))
        if li < 0 or li >= n_lines:
            continue
        ds = abs(s[k] - lines[li])
        reach = math.sqrt(max(half * half - ds * ds, 0.0))
        lo = _search_even(samples, u[k] - reach, False)
        hi = _search_even(samples, u[k] + reach, True)
        r = first[li + 1] - 1
        while r >= first[li] and run_lo[r] >= hi:
            r -= 1
        out[k] = hi > lo and r >= first[li] and run_hi[r] > lo
    return out


@njit
def _search_even(samples, x, right):
    """np.searchsorted(samples, x, "right" if right else "left") for evenly spaced samples: a
    guess from the spacing, corrected against the samples themselves."""
    n = len(samples)
    h = (samples[-1] - samples[0]) / (n - 1) if n > 1 else 1.0
    i = min(max(int(math.floor((x - samples[0]) / h)), 0), n)
    while i > 0 and (samples[i - 1] > x if right else samples[i - 1] >= x):
        i -= 1
    while i < n and (samples[i] <= x if right else samples[i] < x):
        i += 1
    return i


class ISOAPlanner:
    """The orientation and offset search over the grid's free space inflated by radius_m
    (`clearance.inflated`): the beam's look-ups, its objective and its seeds."""

    def __init__(self, grid: OccupancyGrid, clearance, swath_width_m: float, radius_m: float):
        inflated = clearance.inflated(radius_m)
        self.grid, self.inflated, self.swath = grid, inflated, float(swath_width_m)
        self.min_segment = max(2 * grid.resolution, 0.2 * self.swath)
        self.deep = clearance.inflated(radius_m + _SIDE_REACH * self.swath)
        self.sample_xy, self.free_area = grid.sample_free(_OBJECTIVE_CELLS, seed=0)
        self.inflated_xy, inflated_area = inflated.sample_free(_OBJECTIVE_CELLS, seed=1)
        if inflated_area == 0:
            raise NothingToCover("nothing to cover: no free cell is left once inflated")
        x0, x1, y0, y1 = grid.extent
        self.corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
        self.vine_xy = _vine_cells(grid, self.swath)
        for g in (inflated, self.deep):  # their look-up tables built before threads share them
            g.is_free(0.0, 0.0)

    def corridor_offset(self, theta):
        """Beam offset that centres the lines in the free corridors at this orientation: half a
        swath from the phase of the first Fourier coefficient of the vine cells' cross-track
        position (the rows mark the corridors better than the free cells, of which the
        headlands hold most once the corridors are inflated thin); of the inflated-free
        cells' own phase on a map without rows."""
        _, n = _axes(theta)
        if len(self.vine_xy):
            z = -np.exp(2j * np.pi * (self.vine_xy @ n) / self.swath).sum()
        else:
            z = np.exp(2j * np.pi * (self.inflated_xy @ n) / self.swath).sum()
        return (np.angle(z) / (2 * np.pi)) * self.swath

    def beam_at(self, theta, step_cells=2.0):
        """The beam at this orientation, its offset at the corridors' phase (cheap scoring:
        samples two cells apart along the lines; the chosen beam is re-cut at half a cell)."""
        beam = _Beam(self, theta, self.corridor_offset(theta), step_cells)
        return beam.cost(self), beam

    def refine_offset(self, theta):
        """Best offset at a fixed orientation: a descent from the corridor phase."""
        with ThreadPoolExecutor(_WORKERS) as pool:
            return self._refine_offset(theta, pool)

    def _refine_offset(self, theta, pool):
        c, beam = self.beam_at(theta, 0.5)
        step = 0.1 * self.swath
        while step > 0.004 * self.swath:
            # Both sides at once (one a core), taken in the same order as one at a time.
            offsets = (beam.offset - step, beam.offset + step)
            for cand in pool.map(lambda o: _Beam(self, theta, o), offsets):
                cc = cand.cost(self)
                if cc < c - 1e-9:
                    c, beam = cc, cand
                    break
            else:
                step *= 0.5
        return beam

    def spectral_theta(self):
        """Row direction from the peak of the occupancy's 2D spectrum near |k| = 1/swath.

        The map is block-averaged to cells of about swath/5 (it keeps the row frequency well
        below Nyquist and bounds the FFT's size) and zero-padded for a finer angle. Of the map
        itself, not its inflated copy: a corridor inflated thin still has its rows."""
        g = self.grid
        f = max(1, int(self.swath / 5 / g.resolution))
        h, w = (np.array(g.shape) // f) * f
        if min(h, w) < 2 * f:
            return None
        occ = occupied_per_block(g.free, f).astype(np.float32) / np.float32(f * f)
        occ -= occ.mean()
        n_fft = int(min(4096, max(512, 2 ** np.ceil(np.log2(2 * max(occ.shape))))))
        spec = np.abs(np.fft.rfft2(occ, s=(n_fft, n_fft)))
        cell = f * g.resolution
        ky = np.fft.fftfreq(n_fft, cell)[:, None]
        kx = np.fft.rfftfreq(n_fft, cell)[None, :]
        k = np.hypot(kx, ky)
        ring = np.abs(k * self.swath - 1.0) < 0.25
        if not ring.any():
            return None
        i, j = np.unravel_index(np.argmax(np.where(ring, spec, -1.0)), spec.shape)
        normal = np.arctan2(ky[i, 0], kx[0, j])
        return float(normal % np.pi - np.pi / 2)  # the lines run normal to the peak

    def search(self):
        """Coarse-to-fine orientation search over [-90, 90) degrees, then the offset."""
        seeds = list(np.radians(np.arange(-90.0, 90.0, 10.0)))
        spectral = self.spectral_theta()
        if spectral is not None:
            seeds.append(spectral)
        with ThreadPoolExecutor(_WORKERS) as pool:
            c, theta = min(zip(pool.map(self.cost_at, seeds), seeds, strict=True))
            step = np.radians(5.0)
            while step > np.radians(0.05):
                candidates = (theta - step, theta + step)
                for t, cc in zip(candidates, pool.map(self.cost_at, candidates), strict=True):
                    if cc < c - 1e-9:
                        c, theta = cc, t
                step *= 0.5
            return self._refine_offset(theta, pool)

    def cost_at(self, theta):
        """The objective at an orientation (`beam_at`'s cost)."""
        return self.beam_at(theta)[0]


def _vine_cells(grid: OccupancyGrid, swath, n_max=_OBJECTIVE_CELLS):
    """Centres of up to about n_max occupied cells not joined to the map's border (the rows,
    not the outside of the field), found on blocks of about swath / 10 (fast on big maps)."""
    f = max(1, int(0.1 * swath / grid.resolution))
    h, w = (np.array(grid.shape) // f) * f
    if min(h, w) < 3 * f:
        return np.zeros((0, 2))
    occ = occupied_per_block(grid.free, f) > 0
    labels, count = ndimage.label(occ)
    border = np.zeros(count + 1, bool)
    border[np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])] = True
    border[0] = False
    i, j = np.nonzero(occ & ~border[labels])
    if len(i) > n_max:
        keep = np.random.default_rng(0).choice(len(i), n_max, replace=False)
        i, j = i[keep], j[keep]
    x0, y0 = grid.origin
    size = f * grid.resolution
    return np.column_stack([x0 + (j + 0.5) * size, y0 + (i + 0.5) * size])


@njit
def occupied_per_block(free, f):
    """The occupied cells of each f x f block of `free` (whole blocks only, from the lower
    left): (rows // f, cols // f) counts, in one pass over the grid."""
    out = np.zeros((free.shape[0] // f, free.shape[1] // f), np.int32)
    for i in range(out.shape[0] * f):
        for j in range(out.shape[1] * f):
            if not free[i, j]:
                out[i // f, j // f] += 1
    return out


def plan_coverage(
    grid: OccupancyGrid,
    clearance,
    swath_width_m: float,
    radius_m: float,
    margin_m: float = 0.0,
    theta_rad: float | None = None,
) -> CoveragePath:
    """Plan the coverage path (ISOA, Sec. 2.2, docs/coverage.md [corridors]) over `grid`,
    the airframe's centre keeping `radius_m` (vehicle.radius + safety_radius) from the canopy
    (`clearance`, world.clearance.Clearance) and `margin_m` more in the open, where the path
    turns. Each flyable corridor is flown down its measured centre line; the beam of the
    ISOA covers the open ground; `theta_rad` fixes the orientation (else the rows' direction
    from the map, or the ISOA's search on a map without rows)."""
    t_start = time.perf_counter()
    planner = ISOAPlanner(grid, clearance, swath_width_m, radius_m + margin_m)
    if theta_rad is None:
        theta_rad = row_direction(grid)
    beam = planner.search() if theta_rad is None else planner.refine_offset(theta_rad)
    corridors = _corridors_that_fit(grid, beam, swath_width_m, 2.0 * radius_m)
    roomy = without_corridors(planner.inflated, [c for c in corridors if not c.flyable])
    segs = _main_segments(grid, clearance, roomy, beam, corridors, radius_m)
    segs, parts, unreachable = _reachable(segs, roomy)
    bands = CorridorBands(corridors)
    for at, _ in unreachable:  # a corridor's segment cut off from the rest
        inside = bands.inside(at)[0]
        if inside >= 0:
            corridors[inside].note = NO_WAY_IN
    if not segs:
        raise NothingToCover("nothing to cover: no main segment can be reached")
    order = _visiting_order(segs, parts)
    vertices, kinds, mains = _join(order, roomy)
    length = float(np.linalg.norm(np.diff(vertices, axis=0), axis=1).sum())
    samples = _densify(vertices, grid.resolution)
    coarse = _densify(vertices, 0.25)  # a quarter metre: a corridor's half width is a metre
    for c, share in zip(corridors, covered_shares(corridors, coarse), strict=True):
        c.planned_coverage = share
    return CoveragePath(
        vertices=vertices,
        kinds=kinds,
        theta_rad=float(beam.theta),
        offset_m=float(beam.offset),
        n_main_segments=len(segs),
        length_m=length,
        turns=len(vertices) - 2,
        coverage_fraction=coverage_fraction(grid, vertices, swath_width_m),
        min_clearance_m=float(clearance.at(samples).min()),
        planning_time_s=time.perf_counter() - t_start,
        main_segments=mains,
        corridors=corridors,
        roomy=roomy,
        unreachable=unreachable,
    )


def _corridors_that_fit(grid, beam, swath_width_m, need_m):
    """The corridors across the beam's rows; TooNarrow when there are some and none fits."""
    corridors = find_corridors(grid, beam.theta, swath_width_m, need_m)
    if corridors and not any(c.flyable for c in corridors):
        widths = sorted({round(c.width_m, 2) for c in corridors})
        raise TooNarrow(
            f"no corridor is wide enough to fly: they are "
            f"{', '.join(f'{w:.2f}' for w in widths)} m wide, and the airframe needs {need_m:.2f} m"
        )
    return corridors


def _main_segments(grid, clearance, roomy, beam, corridors, radius_m):
    """Each flyable corridor's centre-line segments, and the beam's segments in the open;
    sorted across the rows, then along them, so the visiting order starts from an extreme."""
    tolerance = edge_tolerance_m(grid.resolution)
    segs = [
        seg
        for c in corridors
        if c.flyable
        for seg in corridor_segment(c, clearance, roomy, radius_m - tolerance)
    ]
    bands = CorridorBands(corridors)
    for i, a, b in beam.segments:
        p0, p1 = beam.s[i] * beam.n + a * beam.d, beam.s[i] * beam.n + b * beam.d
        if not in_corridor(p0, p1, bands):  # a corridor's own segment flies it
            segs.append(np.array(_centred(p0, p1, beam, roomy)))
    if not segs:
        raise NothingToCover("nothing to cover: no main segment fits")
    segs.sort(
        key=lambda seg: (round(float(np.mean(seg @ beam.n)), 6), float(np.mean(seg @ beam.d)))
    )
    return segs


def _reachable(segs, roomy: OccupancyGrid):
    """The segments the path can join, and each one's ends' parts of `roomy` (its cells
    joined to their eight neighbours): the parts are joined by the segments that span two
    (a corridor between two headlands), and the group of parts that holds the most
    main-segment length is kept; the others, cut off by space too narrow for the airframe,
    are left out. Returns (kept, their parts, [(point, length m)] of those left out)."""
    labels, _ = ndimage.label(roomy.free, structure=np.ones((3, 3), bool))
    h, w = roomy.shape

    def part(p):
        i, j = roomy.to_cell(p[0], p[1])
        return int(labels[min(max(i, 0), h - 1), min(max(j, 0), w - 1)])

    parts = [(part(seg[0]), part(seg[-1])) for seg in segs]
    group = {}

    def root(p):
        while group.get(p, p) != p:
            p = group[p]
        return p

    for a, b in parts:
        if a and b:  # 0: an end on a cell the space does not hold, joined to nothing
            group[root(a)] = root(b)
    size = {}
    for seg, (a, b) in zip(segs, parts, strict=True):
        if a and b:
            length = float(np.linalg.norm(np.diff(seg, axis=0), axis=1).sum())
            size[root(a)] = size.get(root(a), 0.0) + length
    best = max(size, key=size.get) if size else None
    ok = [bool(a and b) and root(a) == best for a, b in parts]
    kept = [(seg, ab) for seg, ab, k in zip(segs, parts, ok, strict=True) if k]
    left = [
        (seg[0], float(np.linalg.norm(np.diff(seg, axis=0), axis=1).sum()))
        for seg, k in zip(segs, ok, strict=True)
        if not k
    ]
    return [k for k, _ in kept], [ab for _, ab in kept], left


def _centred(p0, p1, beam, inflated: OccupancyGrid):
    """The main segment p0-p1 moved across its line to the middle of its free band (the beam's
    offset is one for all lines, and a corridor's own centre may lie off it): the band is the
    narrowest free extent on each side along the segment. Where the shift would leave free
    space (the band changes along the segment), the segment stays."""
    n, h = beam.n, inflated.resolution
    m = max(int(np.linalg.norm(p1 - p0) / h), 1)
    along = p0 + np.linspace(0.0, 1.0, m + 1)[:, None] * (p1 - p0)
    steps = np.arange(1, int(0.5 * beam.swath / h) + 1) * h
    side = []
    for sign in (1.0, -1.0):
        free = inflated.free_beside(along, sign * steps, n)
        first_blocked = np.where(free.all(axis=1), len(steps), np.argmin(free, axis=1))
        side.append(float(np.concatenate([[0.0], steps])[first_blocked].min()))
    shift = 0.5 * (side[0] - side[1])
    q0, q1 = p0 + shift * n, p1 + shift * n
    moved = along + shift * n
    return (q0, q1) if inflated.is_free(moved[:, 0], moved[:, 1]).all() else (p0, p1)


def _visiting_order(segs, parts):
    """The segments (polylines) oriented and ordered: nearest-end greedy from each extreme
    segment's ends, the shortest kept. A join goes through the free space between two ends
    in the same part of it (`parts`: each segment's ends' parts); where no segment left has
    an end in the part the path is in, it goes back through a corridor already flown (a
    corridor may be the only way between two headlands). Returns [(polyline, kind)], kind
    "main" or "aux" (a corridor flown again to cross)."""
    ends = np.array([[seg[0], seg[-1]] for seg in segs])  # (S, 2, 2)
    n = len(segs)
    best = None
    for first in {0, n - 1}:
        for e in (0, 1):
            order = _greedy(ends, parts, first, e)
            if order is None:
                continue
            length = _order_length(ends, order)
            if best is None or length < best[0] - 1e-9:
                best = (length, order)
    if best is None:
        raise NothingToCover(
            "the corridors cannot all be joined: a part of the field has no way in"
        )
    return [(segs[i] if e == 0 else segs[i][::-1], kind) for i, e, kind in best[1]]


def _greedy(ends, parts, first, first_entry):
    """One nearest-end greedy order from segment `first` entered at its end `first_entry`:
    [(segment, entry end, kind)], or None when some segment cannot be reached."""
    n = len(ends)
    visited = np.zeros(n, bool)
    order = [(first, first_entry, "main")]
    visited[first] = True
    here = parts[first][1 - first_entry]
    pos = ends[first, 1 - first_entry]
    elsewhere = np.array([[a, b] for a, b in parts])
    while not visited.all():
        d = np.linalg.norm(ends - pos, axis=2)  # (S, 2)
        d[visited] = np.inf
        d[elsewhere != here] = np.inf
        if np.isfinite(d).any():
            i, e = np.unravel_index(np.argmin(d), d.shape)
            order.append((int(i), int(e), "main"))
            visited[i] = True
            here, pos = parts[i][1 - e], ends[i, 1 - e]
            continue
        crossing = _crossing(parts, visited, here)
        if crossing is None:
            return None
        for i, e in crossing:
            order.append((i, e, "aux"))
            here, pos = parts[i][1 - e], ends[i, 1 - e]
    return order


def _crossing(parts, visited, here):
    """The flown segments to fly again, from the part `here`, to the nearest part (by the
    number of crossings) with a segment left to fly: [(segment, entry end)], or None."""
    want = {p for i, ab in enumerate(parts) if not visited[i] for p in ab}
    frontier, seen = [(here, [])], {here}
    while frontier:
        nxt = []
        for part, route in frontier:
            if part in want and route:
                return route
            for i, (a, b) in enumerate(parts):
                if not visited[i] or a == b:
                    continue
                for e, (p, q) in enumerate(((a, b), (b, a))):
                    if p == part and q not in seen:
                        seen.add(q)
                        nxt.append((q, [*route, (i, e)]))
        frontier = nxt
    return None


def _order_length(ends, order):
    total = 0.0
    for (i, e, _), (j, f, _) in zip(order[:-1], order[1:], strict=True):
        total += np.linalg.norm(ends[j, f] - ends[i, 1 - e])
    return total


def _densify(vertices, step):
    pts = [vertices[:1]]
    for a, b in zip(vertices[:-1], vertices[1:], strict=True):
        k = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        pts.append(a + (b - a) * (np.arange(1, k + 1)[:, None] / k))
    return np.concatenate(pts)


def segment_is_free(grid: OccupancyGrid, a, b):
    pts = _densify(np.array([a, b]), grid.resolution * 0.5)
    return bool(grid.is_free(pts[:, 0], pts[:, 1]).all())


def _join(order, inflated):
    """Chain the oriented main segments (polylines) with auxiliary segments into one
    polyline; returns its vertices, each piece's kind, and each main segment's ends. A
    segment of kind "aux" (a corridor flown again to cross) is an auxiliary segment."""
    first, _ = order[0]
    vertices = list(first)
    kinds = ["main"] * (len(first) - 1)
    mains = [(first[0], first[-1])]
    for seg, kind in order[1:]:
        aux = grid_path(inflated, vertices[-1], seg[0])
        vertices.extend(aux[1:])
        kinds.extend(["aux"] * (len(aux) - 1))
        vertices.extend(seg[1:])
        kinds.extend([kind] * (len(seg) - 1))
        if kind == "main":
            mains.append((seg[0], seg[-1]))
    v = np.array(vertices)
    keep = np.ones(len(v), bool)
    keep[1:] = np.linalg.norm(np.diff(v, axis=0), axis=1) > 1e-9
    return v[keep], [k for k, ok in zip(kinds, keep[1:], strict=True) if ok], mains


def grid_path(grid: OccupancyGrid, a, b, margin_m=5.0):
    """Shortest collision-free path from a to b: straight when free, else Dijkstra on the
    8-connected free cells of a window (grown until a path exists), then shortcut."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if segment_is_free(grid, a, b):
        return [a, b]
    h, w = grid.shape
    margin = margin_m
    while True:
        (ia, ja), (ib, jb) = grid.to_cell(a[0], a[1]), grid.to_cell(b[0], b[1])
        m = int(np.ceil(margin / grid.resolution))
        i0, i1 = max(min(ia, ib) - m, 0), min(max(ia, ib) + m + 1, h)
        j0, j1 = max(min(ja, jb) - m, 0), min(max(ja, jb) + m + 1, w)
        path = _dijkstra_window(grid, (i0, i1, j0, j1), (ia, ja), (ib, jb))
        if path is not None:
            break
        if i0 == 0 and j0 == 0 and i1 == h and j1 == w:
            raise NothingToCover(
                "the corridors cannot all be joined: no collision-free way from "
                f"({a[0]:.2f}, {a[1]:.2f}) to ({b[0]:.2f}, {b[1]:.2f}) m"
            )
        margin *= 3
    x, y = grid.cell_centres(path[:, 0], path[:, 1])
    pts = [a, *np.column_stack([x, y])[1:-1], b]
    return shortcut(grid, pts)


def _dijkstra_window(grid, window, start, goal):
    i0, i1, j0, j1 = window
    free = grid.free[i0:i1, j0:j1]
    H, W = free.shape
    si, sj = start[0] - i0, start[1] - j0
    gi, gj = goal[0] - i0, goal[1] - j0
    free = free.copy()
    free[si, sj] = free[gi, gj] = True  # the ends sit on the inflated boundary
    r, c, wt = grid_graph(free)
    g = csr_matrix(
        (np.concatenate([wt, wt]), (np.concatenate([r, c]), np.concatenate([c, r]))),
        shape=(H * W, H * W),
    )
    idx = np.arange(H * W).reshape(H, W)
    dist, pred = dijkstra(g, indices=idx[si, sj], return_predecessors=True)
    if not np.isfinite(dist[idx[gi, gj]]):
        return None
    node, path = idx[gi, gj], []
    while node >= 0:
        path.append(node)
        node = pred[node]
    path = np.array(path[::-1])
    return np.column_stack([path // W + i0, path % W + j0])


def grid_graph(free, corner_cutting=True):
    """The 8-connected graph of the free cells (row-major node numbers): (rows, cols, lengths
    in cells), each edge once. Without `corner_cutting` a diagonal step needs both cells beside
    it free, so the straight line between the two centres stays in free cells."""
    H, W = free.shape
    idx = np.arange(H * W).reshape(H, W)
    rows, cols, wts = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r1, c0, c1 = H - di, max(0, -dj), W - max(0, dj)
        src = (slice(0, r1), slice(c0, c1))
        dst = (slice(di, r1 + di), slice(c0 + dj, c1 + dj))
        ok = free[src] & free[dst]
        if di and dj and not corner_cutting:
            ok &= (
                free[(slice(di, r1 + di), slice(c0, c1))]
                & free[(slice(0, r1), slice(c0 + dj, c1 + dj))]
            )
        rows.append(idx[src][ok])
        cols.append(idx[dst][ok])
        wts.append(np.full(ok.sum(), np.hypot(di, dj)))
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)


def shortcut(grid, pts):
    """Line-of-sight shortening of a grid path (keeps it collision-free)."""
    out, i = [pts[0]], 0
    while i < len(pts) - 1:
        j = len(pts) - 1
        while j > i + 1 and not segment_is_free(grid, pts[i], pts[j]):
            j -= 1
        out.append(pts[j])
        i = j
    return out


def coverage_fraction(grid: OccupancyGrid, path_xy, swath_width_m) -> float:
    """Share of the map's free cells within swath/2 of the polyline (sampled on big maps)."""
    xy, _ = grid.sample_free(_COVERAGE_CELLS, seed=2)
    pts = _densify(np.asarray(path_xy)[:, :2], grid.resolution)
    reach = 0.5 * swath_width_m + 0.5 * grid.resolution
    return float(np.mean(_within(pts, xy, reach)))


@njit
def _within(pts, xy, reach):
    """For each point of xy: is a point of pts within `reach` (m)? pts sorted into square bins
    at least `reach` wide (at most 2048 a side), so only the bins round a point's can hold
    one."""
    x0, y0 = pts[:, 0].min(), pts[:, 1].min()
    size = max(reach, (pts[:, 0].max() - x0) / 2048.0, (pts[:, 1].max() - y0) / 2048.0)
    nx = int((pts[:, 0].max() - x0) / size) + 1
    ny = int((pts[:, 1].max() - y0) / size) + 1
    bins = np.empty(len(pts), np.int64)
    for k in range(len(pts)):
        bins[k] = int((pts[k, 1] - y0) / size) * nx + int((pts[k, 0] - x0) / size)
    order = np.argsort(bins, kind="mergesort")
    first = np.searchsorted(bins[order], np.arange(nx * ny + 1))
    out = np.zeros(len(xy), np.bool_)
    for q in range(len(xy)):
        bx = int(math.floor((xy[q, 0] - x0) / size))
        by = int(math.floor((xy[q, 1] - y0) / size))
        for j in range(max(by - 1, 0), min(by + 2, ny)):
            for i in range(max(bx - 1, 0), min(bx + 2, nx)):
                for m in range(first[j * nx + i], first[j * nx + i + 1]):
                    dx, dy = xy[q, 0] - pts[order[m], 0], xy[q, 1] - pts[order[m], 1]
                    if math.sqrt(dx * dx + dy * dy) <= reach:
                        out[q] = True
                        break
                if out[q]:
                    break
            if out[q]:
                break
    return out
