"""ISOA on synthetic vineyards: row direction, every corridor covered, no inflated obstacle."""

import numpy as np
import pytest
from fields import vineyard
from scipy.spatial import cKDTree

from drake_gnc.planning.isoa import _densify, plan_coverage
from drake_gnc.planning.waypoints import make_waypoints
from drake_gnc.world.clearance import Clearance
from drake_gnc.world.dem import Terrain


def _check(grid, path, radius=0.3):
    """The path keeps `radius` from the canopy less what the cells cannot tell (half a cell,
    docs/coverage.md [clearance]): brute force over every occupied cell's centre."""
    pts = _densify(path.vertices, 0.02)
    i, j = np.nonzero(np.pad(~grid.free, 1, constant_values=True))
    cx = grid.origin[0] + (j - 0.5) * grid.resolution
    cy = grid.origin[1] + (i - 0.5) * grid.resolution
    tree = cKDTree(np.column_stack([cx, cy]))
    clearance = tree.query(pts)[0] - 0.5 * grid.resolution
    assert clearance.min() >= radius - 0.5 * grid.resolution - 1e-9, "enters an obstacle"
    assert path.min_clearance_m >= radius - 0.5 * grid.resolution - 1e-9


def _corridors_flown(path, theta_deg, offsets):
    """Every corridor (midway between rows, and outside the outer rows) has a main segment
    along its centre line, within 0.2 m."""
    t = np.radians(theta_deg)
    n = np.array([-np.sin(t), np.cos(t)])
    s_main = [float(a @ n) for a, b in path.main_segments]
    centres = [(a + b) / 2 for a, b in zip(offsets[:-1], offsets[1:], strict=True)]
    return all(min(abs(s - c) for s in s_main) < 0.2 for c in centres)


@pytest.mark.parametrize("theta", [0.0, 27.0, 63.0, -41.0, 89.0])
def test_finds_row_direction_and_covers(theta):
    c, s = np.cos(np.radians(theta)), np.sin(np.radians(theta))
    R = np.array([[c, -s], [s, c]])
    box = (np.array([[-1, -2.5], [19, -2.5], [19, 10], [-1, 10]]) @ R.T).tolist()
    offsets = [0.0, 2.5, 5.0, 7.5]
    grid = vineyard(box, theta, offsets)
    path = plan_coverage(grid, Clearance(grid), 2.5, 0.3)
    err = (path.theta_deg - theta + 90) % 180 - 90
    assert abs(err) < 1.0
    _check(grid, path)
    assert _corridors_flown(path, theta, offsets)
    assert path.coverage_fraction > 0.97


def test_row_with_gap_still_covers():
    grid = vineyard(
        [(-1, -2.5), (24, -2.5), (24, 10), (-1, 10)],
        0.0,
        [0.0, 2.5, 5.0, 7.5],
        gaps=[(1, 9.0, 12.0)],
    )
    path = plan_coverage(grid, Clearance(grid), 2.5, 0.3)
    assert abs(path.theta_deg) < 1.0
    _check(grid, path)
    assert _corridors_flown(path, 0.0, [0.0, 2.5, 5.0, 7.5])
    assert path.coverage_fraction > 0.97


def test_l_shaped_field():
    poly = [(-1, -2.5), (30, -2.5), (30, 5), (12, 5), (12, 15), (-1, 15)]
    offsets = [2.5 * k for k in range(6)]
    grid = vineyard(poly, 0.0, offsets, headland=1.5)
    path = plan_coverage(grid, Clearance(grid), 2.5, 0.3)
    assert abs(path.theta_deg) < 1.0
    _check(grid, path)
    assert path.coverage_fraction > 0.95
    # The visiting order wastes no distance: no aux join longer than the field's width.
    v = path.vertices
    aux = [
        np.linalg.norm(b - a)
        for (a, b), k in zip(zip(v[:-1], v[1:], strict=True), path.kinds, strict=True)
        if k == "aux"
    ]
    assert sum(aux) < 3 * 2.5 * len(path.main_segments)


def test_sloped_ground_sets_waypoint_heights():
    grid = vineyard([(-1, -2.5), (19, -2.5), (19, 10), (-1, 10)], 0.0, [0.0, 2.5, 5.0, 7.5])
    path = plan_coverage(grid, Clearance(grid), 2.5, 0.3)
    xs = np.arange(-3.0, 22.0, 0.5)
    ys = np.arange(-6.0, 14.0, 0.5)
    X, Y = np.meshgrid(xs, ys)
    ter = Terrain(0.1 * X + 0.05 * Y, xs[0], ys[0], 0.5, 0.5)
    w = make_waypoints(path.vertices, ter, 2.0, 1.0, 4.0)
    p = w.position
    np.testing.assert_allclose(p[:, 2], 0.1 * p[:, 0] + 0.05 * p[:, 1] + 2.0, atol=1e-9)
    steps = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
    assert steps.max() <= 4.0 + 1e-9
    assert np.all(np.linalg.norm(w.velocity[w.corner], axis=1) == 0)
    inner = ~w.corner
    # Inner speeds: the piece's step over the 4 s between way-points (at most cruise speed).
    speed = np.linalg.norm(w.velocity[inner, :2], axis=1)
    before = np.flatnonzero(inner) - 1
    np.testing.assert_allclose(speed, steps[before] / 4.0)
    assert speed.max() <= 1.0 + 1e-12
    # vz follows the slope along the segment
    vz_expected = 0.1 * w.velocity[inner, 0] + 0.05 * w.velocity[inner, 1]
    np.testing.assert_allclose(w.velocity[inner, 2], vz_expected, atol=1e-6)
    np.testing.assert_allclose(np.diff(w.t), 4.0)


def test_large_field_row_direction_between_coarse_angles():
    """On a 100 m field the objective's basin around the row direction (about swath/length,
    under 1 deg) falls between the 10 deg seeds: the spectral seed must still find it."""
    theta = 33.0
    c, s = np.cos(np.radians(theta)), np.sin(np.radians(theta))
    R = np.array([[c, -s], [s, c]])
    box = (np.array([[-2, -2.5], [98, -2.5], [98, 77.5], [-2, 77.5]]) @ R.T).tolist()
    offsets = [2.5 * k for k in range(31)]
    grid = vineyard(box, theta, offsets)
    path = plan_coverage(grid, Clearance(grid), 2.5, 0.3)
    err = (path.theta_deg - theta + 90) % 180 - 90
    assert abs(err) < 0.2
    assert _corridors_flown(path, theta, offsets)
    assert path.coverage_fraction > 0.97


def test_beam_coverage_is_the_distance_to_the_flown_samples():
    """The objective's coverage test (runs of flown samples searched per line) against brute
    force: a point is covered when a flown sample of its nearest main line lies within half a
    swath of it, the flown samples listed one by one from the segments."""
    from drake_gnc.planning.isoa import ISOAPlanner, _Beam

    grid = vineyard([[0, 0], [30, 0], [24, 18], [3, 14]], 20.0, [2.5 * k for k in range(8)])
    planner = ISOAPlanner(grid, Clearance(grid), 2.5, 0.3)
    rng = np.random.default_rng(3)
    xy = rng.uniform([-2.0, -2.0], [32.0, 20.0], (3000, 2))
    for theta, offset, step in zip(
        rng.uniform(-1.6, 1.6, 12), rng.uniform(-1.25, 1.25, 12), (0.5, 2.0) * 6, strict=True
    ):
        beam = _Beam(planner, theta, offset, step)
        s, u = xy @ beam.n, xy @ beam.d
        line = np.rint((s - beam.s[0]) / 2.5).astype(int)
        expected = np.zeros(len(xy), bool)
        for i, a, b in beam.segments:
            flown = beam.u[(beam.u >= a) & (beam.u <= b)]
            mine = line == i
            gap = np.hypot(u[mine, None] - flown[None, :], (s[mine] - beam.s[i])[:, None])
            expected[mine] |= (gap <= 1.25).any(axis=1)
        assert beam.coverage(xy) == pytest.approx(expected.mean(), abs=1e-12)


def test_coverage_fraction_is_the_distance_to_the_path():
    """The reported coverage (free cells binned round the densified path) against brute
    force: the share of the free cells whose centre lies within swath/2 (plus half a cell) of
    a point of the path, every cell against every point."""
    from drake_gnc.planning.isoa import coverage_fraction
    from drake_gnc.world.grid import OccupancyGrid

    rng = np.random.default_rng(6)
    for swath in (0.4, 2.5, 7.0):
        grid = OccupancyGrid(rng.random((60, 90)) > 0.3, 0.1, np.array([-2.0, 1.0]))
        corners = rng.uniform([-2.0, 1.0], [7.0, 7.0], (6, 2))
        i, j = np.nonzero(grid.free)
        cells = np.column_stack(grid.cell_centres(i, j))
        pts = _densify(corners, 0.1)
        gap = np.hypot(*(cells[:, None, :] - pts[None, :, :]).transpose(2, 0, 1)).min(axis=1)
        expected = np.mean(gap <= 0.5 * swath + 0.05)
        assert coverage_fraction(grid, corners, swath) == pytest.approx(expected, abs=1e-12)


def test_occupied_per_block_counts_each_blocks_cells():
    """The block counts the spectral seed and the row finder read, against numpy's reshape of
    the whole blocks (the cells past the last whole block left out)."""
    from drake_gnc.planning.isoa import occupied_per_block

    rng = np.random.default_rng(7)
    for _ in range(20):
        free = rng.random(rng.integers(1, 60, 2)) > 0.4
        f = int(rng.integers(1, 7))
        h, w = (np.array(free.shape) // f) * f
        expected = (~free[:h, :w]).reshape(h // f, f, w // f, f).sum(axis=(1, 3))
        assert np.array_equal(occupied_per_block(free, f), expected)
