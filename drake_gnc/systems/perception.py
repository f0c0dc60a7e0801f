"""Perception (docs/perception.md): a scanning lidar over the vineyard, and the obstacles
the re-planner is given, estimated from its returns.

The paper's re-planner is handed each obstacle's true centre, radius and top
(`replanner.RangeSensor`). With `sensors.model: realistic` it gets what a lidar and a
perception stage give instead: `Lidar` casts its beams from the true pose against the world
(vine rows, the ground, the unmapped cylinders), with limited range, field of view and
resolution, noisy ranges and occlusion ([lidar]); `Perception` places the returns in the
map frame by the estimator's pose, drops those the maps explain (rows, ground), groups the
rest, and fits a cylinder to each group as it accumulates over the scans ([fit]).

The math is plain functions (the ray casting compiled by numba); the two Drake systems are
thin wrappers, their state in the Context.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from drake_gnc.interrupts import deferred_sigint
from drake_gnc.math.rotations import rotation
from drake_gnc.math.vec3 import dot
from drake_gnc.planning.replanner import Sensed
from drake_gnc.signals import (
    CYLINDER,
    DEM_GRID,
    ERROR_STATE,
    ESTIMATOR_OUTPUTS,
    ESTIMATOR_STATE,
    PLANT_STATE,
    POSITION_VELOCITY,
)
from drake_gnc.systems.sensors import SeededSystem, gaussian_noise
from drake_gnc.world.obstacles import UNSEEN_TOP_HEIGHT_M, Obstacle, cylinder_distance

njit = functools.partial(numba.njit, cache=True)

_LIDAR_STREAM = 3  # of the sensors' noise streams (sensors._STREAMS)
C, G = CYLINDER, DEM_GRID


def beam_directions(sensors):
    """Unit beam directions (n, 3) in the body frame and each beam's channel (n): channels
    evenly spread over the vertical field of view (channel 0 lowest), azimuths every
    `lidar_resolution` over the horizontal one, centred on b_2 (the pointing axis)."""
    half_v = math.radians(sensors.lidar_vertical_fov_deg) / 2.0
    elevations = np.linspace(-half_v, half_v, int(sensors.lidar_channels))
    fov = sensors.lidar_horizontal_fov_deg
    step = sensors.lidar_resolution_deg
    count = int(round(fov / step)) if fov >= 360.0 else int(math.floor(fov / step)) + 1
    azimuths = (
        np.radians(90.0 - fov / 2.0 + step * np.arange(count))
        if fov < 360
        else (np.radians(step * np.arange(count)))
    )
    e, a = np.meshgrid(elevations, azimuths, indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
    channel = np.repeat(np.arange(len(elevations)), len(azimuths))
    return dirs.reshape(-1, 3), channel


@dataclass(frozen=True)
class World:
    """What the lidar's beams can hit, as arrays numba reads (local frame, m): the distance
    from each cell to the nearest row or field-edge cell (0 inside one), the ground (a DEM
    grid, or flat: signals.DEM_GRID), the unmapped cylinders (n, signals.CYLINDER)."""

    clearance: np.ndarray
    origin: np.ndarray
    resolution: float
    heights: np.ndarray
    dem: np.ndarray  # signals.DEM_GRID
    cylinders: np.ndarray

    @classmethod
    def of(cls, field, obstacles):
        grid, terrain = field.grid, field.terrain
        clearance = field.row_distance_m()
        dem = np.zeros(G.size)
        if terrain.flat:
            heights = np.zeros((2, 2))
            dem[G.dx], dem[G.dy], dem[G.flat] = 1.0, 1.0, 1.0
        else:
            heights = np.asarray(terrain.heights, float)
            dem[G.x0], dem[G.y0], dem[G.dx], dem[G.dy] = (
                terrain.x0,
                terrain.y0,
                terrain.dx,
                terrain.dy,
            )
        cyl = np.zeros((len(obstacles), C.size))
        for k, c in enumerate(obstacles):
            cyl[k, C.x], cyl[k, C.y], cyl[k, C.radius] = c.x, c.y, c.radius
            cyl[k, C.base], cyl[k, C.top] = c.base, c.top
        return cls(
            clearance,
            np.asarray(grid.origin, float),
            float(grid.resolution),
            heights,
            dem,
            cyl,
        )


def navigation_rows(nav, field):
    """A field of signals.ESTIMATOR_STATE read off the navigation port's value `nav`
    (signals.ESTIMATOR_OUTPUTS["navigation"]: the state's fields from position_velocity on)."""
    k = ESTIMATOR_OUTPUTS["navigation"].start
    return nav[field.start - k : field.stop - k]


@njit
def ground_height(heights, dem, x, y):
    """The DEM's bilinear height at (x, y) (terrain.Terrain.height, compiled)."""
    if dem[G.flat] != 0.0:
        return 0.0
    h, w = heights.shape
    fx = min(max((x - dem[G.x0]) / dem[G.dx], 0.0), w - 1.0)
    fy = min(max((y - dem[G.y0]) / dem[G.dy], 0.0), h - 1.0)
    j = min(int(math.floor(fx)), max(w - 2, 0))
    i = min(int(math.floor(fy)), max(h - 2, 0))
    tx, ty = fx - j, fy - i
    j1, i1 = min(j + 1, w - 1), min(i + 1, h - 1)
    return (1 - ty) * ((1 - tx) * heights[i, j] + tx * heights[i, j1]) + ty * (
        (1 - tx) * heights[i1, j] + tx * heights[i1, j1]
    )


@njit
def _row_clearance(clearance, origin, resolution, x, y):
    """Distance (m) from (x, y)'s cell to the nearest row cell; -1 outside the map."""
    i = int(math.floor((y - origin[1]) / resolution))
    j = int(math.floor((x - origin[0]) / resolution))
    if i < 0 or j < 0 or i >= clearance.shape[0] or j >= clearance.shape[1]:
        return -1.0
    return clearance[i, j]


@njit
def _cylinder_hit(o, d, c, far):
    """Distance along the unit ray o + s d to the first point of the finite cylinder c
    (x, y, radius, base, top), or `far` if it misses before it."""
    best = far
    ox, oy = o[0] - c[C.x], o[1] - c[C.y]
    r = c[C.radius]
    a = d[0] * d[0] + d[1] * d[1]
    b = ox * d[0] + oy * d[1]
    cc = ox * ox + oy * oy - r * r
    if a > 1e-12:
        disc = b * b - a * cc
        if disc >= 0.0:
            s = (-b - math.sqrt(disc)) / a
            if 0.0 <= s < best and c[C.base] <= o[2] + s * d[2] <= c[C.top]:
                best = s
    if abs(d[2]) > 1e-12:  # the top and bottom discs
        for z in (c[C.top], c[C.base]):
            s = (z - o[2]) / d[2]
            if 0.0 <= s < best:
                px, py = ox + s * d[0], oy + s * d[1]
                if px * px + py * py <= r * r:
                    best = s
    return best


@njit
def cast_ray(o, d, far, clearance, origin, resolution, heights, dem, cylinders):
    """[lidar] The range (m) along the unit ray o + s d to the first thing it hits within
    `far`, or NaN: a cylinder exactly; a row by sphere tracing on the rows' distance grid
    (steps of the clearance left), the ground by marching; either found to 1 mm by bisecting
    the last step. Beyond the map there is nothing to hit."""
    end = far
    for k in range(cylinders.shape[0]):
        end = _cylinder_hit(o, d, cylinders[k], end)
    horizontal = math.sqrt(d[0] * d[0] + d[1] * d[1])
    min_step = 0.5 * resolution
    s, prev = 0.0, 0.0
    while s < end:
        x, y, z = o[0] + s * d[0], o[1] + s * d[1], o[2] + s * d[2]
        above = z - ground_height(heights, dem, x, y)
        free = _row_clearance(clearance, origin, resolution, x, y)
        if above <= 0.0 or free == 0.0:
            lo, hi = prev, s  # the ground or a row lies between: bisect to 1 mm
            while hi - lo > 1e-3:
                mid = 0.5 * (lo + hi)
                p = o + mid * d
                if (
                    p[2] <= ground_height(heights, dem, p[0], p[1])
                    or _row_clearance(clearance, origin, resolution, p[0], p[1]) == 0.0
                ):
                    hi = mid
                else:
                    lo = mid
            return hi
        if free < 0.0 and horizontal > 1e-9:
            free = 2.0 * resolution  # off the map: nothing there, walk on
        step = (free - 0.5 * resolution) / horizontal if horizontal > 1e-9 else far
        if d[2] < 0.0:  # not past the ground by more than a small step
            step = min(step, max(above, resolution) / -d[2])
        prev, s = s, s + max(step, min_step)
    return end if end < far else math.nan


@njit
def lidar_scan(state, dirs, far, noise_std, world, seed, counter):
    """One scan from the plant state (signals.PLANT_STATE): the range of every beam (m,
    NaN: no return), each with white noise of noise_std."""
    clearance, origin, resolution, heights, dem, cylinders = world
    # The attitude the plant's geometry has: its quaternion state normalised (the integrator
    # lets its norm drift by ~1e-9).
    q = state[PLANT_STATE.quaternion]
    R = rotation(q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]))
    o = state[PLANT_STATE.position].copy()
    n = dirs.shape[0]
    out = np.empty(n)
    noise = gaussian_noise(seed, counter, n)
    d = np.empty(3)
    for k in range(n):
        for i in range(3):
            d[i] = R[i, 0] * dirs[k, 0] + R[i, 1] * dirs[k, 1] + R[i, 2] * dirs[k, 2]
        r = cast_ray(o, d, far, clearance, origin, resolution, heights, dem, cylinders)
        out[k] = r + noise_std * noise[k]
    return out


def scan_counter(scan_index):
    """The noise counter of the lidar's scan `scan_index` (its own stream of the seed's)."""
    return scan_index * 4 + _LIDAR_STREAM


class Lidar(SeededSystem):
    """A scanning lidar on the body [lidar]: every beam of `beam_directions`, from the true
    pose, at `lidar_rate`, held between scans.

    Input `plant_state` (signals.PLANT_STATE). Output `scan` (n beams): ranges (m; NaN:
    nothing within `lidar_range`), a C++ state port. Parameter: the seed (`set_seed`)."""

    def __init__(self, sensors, world: World, period_s):
        super().__init__()
        self.set_name("lidar")
        self.dirs, self.channel = beam_directions(sensors)
        self.period_s = period_s
        self._far = sensors.lidar_range_m
        self._std = sensors.lidar_noise_std_m
        self._world = (world.clearance, world.origin, world.resolution, world.heights,
                       world.dem, world.cylinders)  # fmt: skip
        self._state = self.DeclareVectorInputPort("plant_state", PLANT_STATE.size)
        self._scan = self.DeclareDiscreteState(np.full(len(self.dirs), np.nan))
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._update)
        self.DeclareStateOutputPort("scan", self._scan)
        x = np.zeros(PLANT_STATE.size)
        x[PLANT_STATE.quaternion] = (1.0, 0.0, 0.0, 0.0)
        with deferred_sigint():
            lidar_scan(x, self.dirs[:1], 1.0, 0.0, self._world, 0, 0)

    def _update(self, context, state):
        seed = self.seed(context)
        scan_index = round(context.get_time() / self.period_s)
        state.get_mutable_vector(self._scan).SetFromVector(
            lidar_scan(
                self._state.Eval(context),
                self.dirs,
                self._far,
                self._std,
                self._world,
                seed,
                scan_counter(scan_index),
            )  # fmt: skip
        )


@dataclass(frozen=True)
class Track:
    """An obstacle seen over the scans: its returns so far (map frame, local, m; at most
    _TRACK_POINTS, the newest), where the sensor was for each (x, y), whether the highest
    channel returned from it in the latest scan that saw it (then its top is unseen: from
    higher up, a scan whose highest channel passes over it sees it), and the vertical gap
    between channels at its range (m)."""

    points: np.ndarray
    viewpoints: np.ndarray
    top_unseen: bool
    top_gap_m: float


_TRACK_POINTS = 600
_LINK_M = 0.3  # returns this close belong to one group
_MIN_RETURNS = 4  # a group of fewer is noise
_GROUND_TOL_M = 0.1  # returns this near the ground are the ground


@njit
def explained_by_maps(points, tolerance, clearance, origin, resolution, heights, dem):
    """Which returns (K, 3) the maps account for: within `tolerance` (K, m: how far the
    pose's and the range's errors may move each) of a row or field-edge cell, or of the
    ground's height. Returns off the map are not ours to explain, nor to avoid."""
    out = np.empty(len(points), np.bool_)
    for k in range(len(points)):
        x, y, z = points[k, 0], points[k, 1], points[k, 2]
        if z - ground_height(heights, dem, x, y) < _GROUND_TOL_M + tolerance[k]:
            out[k] = True
            continue
        free = _row_clearance(clearance, origin, resolution, x, y)
        out[k] = free < 0.0 or free <= 1.5 * resolution + tolerance[k]
    return out


def groups(points):
    """Index arrays of the groups of returns within _LINK_M of each other (single linkage)."""
    if len(points) == 0:
        return []
    pairs = cKDTree(points[:, :2]).query_pairs(_LINK_M, output_type="ndarray")
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    return [np.flatnonzero(label == k) for k in range(count)]


def fit_circle(xy):
    """[fit] Centre and radius of the circle through points (K, 2), and the radius's and
    centre's standard error (m, the largest of the fit's covariance, from its residuals): the
    geometric least squares fit (sum of (|p - c| - r)^2, scipy's Levenberg-Marquardt),
    started from the algebraic (Kasa) fit x^2 + y^2 + D x + E y + F = 0, which alone shrinks
    a short noisy arc. None when the points don't determine a circle (collinear, too few)."""
    kasa = _kasa(xy)
    if kasa is None or len(xy) < 4:
        return None
    centre, radius = kasa
    mean = xy.mean(axis=0)

    def residuals(p):
        return np.hypot(xy[:, 0] - mean[0] - p[0], xy[:, 1] - mean[1] - p[1]) - p[2]

    fit = least_squares(residuals, [*(centre - mean), radius], method="lm")
    if not fit.success or fit.x[2] <= 0.0:
        return None
    J = fit.jac
    variance = float(fit.fun @ fit.fun) / max(len(xy) - 3, 1)
    try:
        cov = variance * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
    return mean + fit.x[:2], float(fit.x[2]), math.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0))


def _kasa(xy):
    """The algebraic circle fit of `fit_circle`, or None."""
    if len(xy) < 3:
        return None
    mean = xy.mean(axis=0)
    local = xy - mean  # about their mean: the normal equations stay well conditioned
    A = np.column_stack([local, np.ones(len(xy))])
    b = -(local**2).sum(axis=1)
    (D, E, F), _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
    r2 = (D * D + E * E) / 4.0 - F
    if rank < 3 or not np.isfinite(r2) or r2 <= 0.0:
        return None
    return mean + np.array([-D / 2.0, -E / 2.0]), math.sqrt(r2)


def track_obstacle(track: Track, world: World, noise_std, max_radius_m):
    """The cylinder a track's returns stand for [fit]: the circle fit to them, its radius
    widened by three times the fit's standard error; where the fit is ill-posed (a short
    arc seen from one side: no circle, or one narrower than the returns, or wider, widened,
    than `max_radius_m`) a circle of the returns' spread behind them, seen from where they
    were seen, widened by twice the noise; its top the highest return plus the channels' gap
    there, or unknown (tall) if the top channel hits it."""
    xy = track.points[:, :2]
    fit = fit_circle(xy)
    mean = xy.mean(axis=0)
    spread = float(np.linalg.norm(xy - mean, axis=1).max())
    # A fit whose widened radius is over the largest obstacle modelled is as ill-posed as
    # one that is itself: a few returns off a short arc fit a 1 m circle give or take 3 m,
    # and a 10 m cylinder would close the field round a 0.2 m post.
    if fit is None or not (spread * 0.5 <= fit[1] and fit[1] + 3.0 * fit[2] <= max_radius_m):
        radius = max(spread, 0.05)
        away = mean - track.viewpoints.mean(axis=0)
        centre = mean + radius * away / max(float(np.linalg.norm(away)), 1e-9)
        radius += 2.0 * noise_std
    else:
        centre, radius, error = fit
        radius += 3.0 * error
    base = float(ground_height(world.heights, world.dem, centre[0], centre[1]))
    if track.top_unseen:
        height = UNSEEN_TOP_HEIGHT_M
    else:
        height = max(float(track.points[:, 2].max() + track.top_gap_m) - base, 0.05)
    return Obstacle(float(centre[0]), float(centre[1]), radius, height, base)


def update_tracks(tracks, points, channels, top_channel, gap_per_m, origin_xy, gate_m):
    """The tracks after one scan's unexplained returns (map frame) from channels `channels`:
    each group joins the track whose returns come within `gate_m` of it, or starts one."""
    tracks = list(tracks)
    for idx in groups(points):
        if len(idx) < _MIN_RETURNS:
            continue
        pts, ch = points[idx], channels[idx]
        dist = float(np.linalg.norm(pts[:, :2].mean(axis=0) - origin_xy))
        joined = None
        for k, t in enumerate(tracks):
            near, _ = cKDTree(t.points[:, :2]).query(pts[:, :2], distance_upper_bound=gate_m)
            if near.min() < gate_m:
                joined = k
                break
        seen_top = bool((ch == top_channel).any())
        views = np.tile(origin_xy, (len(pts), 1))
        if joined is None:
            tracks.append(
                Track(pts[-_TRACK_POINTS:], views[-_TRACK_POINTS:], seen_top, gap_per_m * dist)
            )
        else:
            t = tracks[joined]
            tracks[joined] = Track(
                np.vstack([t.points, pts])[-_TRACK_POINTS:],
                np.vstack([t.viewpoints, views])[-_TRACK_POINTS:],
                seen_top,  # the latest scan's: its top seen once a scan passes over it
                min(t.top_gap_m, gap_per_m * dist),
            )
    return tuple(tracks)


class Perception(LeafSystem):
    """Obstacles from the lidar's returns [fit], for the re-planner.

    Inputs: `scan` (the lidar's ranges, m); `navigation` (signals.ESTIMATOR_OUTPUTS's
    `navigation`: the estimated pose). Output `sensed`
    (abstract replanner.Sensed: the estimated cylinders, and the distance from the estimated
    position to each one's surface, m), a state output port, updated one control tick
    after each scan (when the estimator's pose is of the scan's instant). State: the tracks
    (abstract), per simulation."""

    def __init__(self, lidar: Lidar, world: World, sensors, tick_s):
        super().__init__()
        self.set_name("perception")
        self.dirs, self.channel = lidar.dirs, lidar.channel
        self.world, self._std = world, sensors.lidar_noise_std_m
        self._top_channel = int(self.channel.max())
        half_v = math.radians(sensors.lidar_vertical_fov_deg) / 2.0
        self._gap_per_m = 2.0 * math.tan(half_v / max(sensors.lidar_channels - 1, 1))
        self._max_radius = sensors.lidar_max_obstacle_radius_m
        self._scan = self.DeclareVectorInputPort("scan", len(self.dirs))
        size = ESTIMATOR_OUTPUTS["navigation"].stop - ESTIMATOR_OUTPUTS["navigation"].start
        self._nav = self.DeclareVectorInputPort("navigation", size)
        self._tracks = self.DeclareAbstractState(AbstractValue.Make(()))
        self._sensed = self.DeclareAbstractState(AbstractValue.Make(Sensed((), ())))
        self.DeclarePeriodicUnrestrictedUpdateEvent(lidar.period_s, tick_s, self._update)
        self.DeclareStateOutputPort("sensed", self._sensed)

    def _update(self, context, state):
        ranges = self._scan.Eval(context)
        nav = self._nav.Eval(context)
        p = navigation_rows(nav, ESTIMATOR_STATE.position_velocity)[POSITION_VELOCITY.position]
        q = navigation_rows(nav, ESTIMATOR_STATE.quaternion)
        sigma = navigation_rows(nav, ESTIMATOR_STATE.sigma)
        hit = np.isfinite(ranges)
        R = rotation(q / math.sqrt(dot(q, q)))
        points = p + (self.dirs[hit] * ranges[hit, None]) @ R.T
        channels = self.channel[hit]
        # Three standard deviations of where a return may lie: the range's noise, the
        # estimated position's and the attitude's, the last growing with the range.
        spread = sigma[ERROR_STATE.position].max(), sigma[ERROR_STATE.attitude].max()
        tolerance = 3.0 * (self._std + spread[0] + ranges[hit] * spread[1])
        w = self.world
        keep = ~explained_by_maps(points, tolerance, w.clearance, w.origin, w.resolution,
                                  w.heights, w.dem)  # fmt: skip
        tracks = update_tracks(
            context.get_abstract_state(self._tracks).get_value(),
            points[keep],
            channels[keep],
            self._top_channel,
            self._gap_per_m,
            p[:2],
            _LINK_M,
        )
        # A track this scan added nothing to keeps its cylinder.
        old_tracks = context.get_abstract_state(self._tracks).get_value()
        old = context.get_abstract_state(self._sensed).get_value().obstacles
        obstacles = tuple(
            old[k]
            if k < len(old_tracks) and t is old_tracks[k]
            else track_obstacle(t, self.world, self._std, self._max_radius)
            for k, t in enumerate(tracks)
        )
        distances = tuple(cylinder_distance(p.tolist(), c)[0] for c in obstacles)
        state.get_mutable_abstract_state(self._tracks).set_value(tracks)
        state.get_mutable_abstract_state(self._sensed).set_value(Sensed(obstacles, distances))
