"""Map loading against hand-made files: ROS thresholds, negate, origin; GeoTIFF DEMs."""

import numpy as np
import pytest
from PIL import Image

from drake_gnc.errors import InputError
from drake_gnc.world.clearance import Clearance
from drake_gnc.world.dem import load_dem, write_dem
from drake_gnc.world.rosmap import load_occupancy_map


def _map(tmp_path, pixels, negate=0, origin=(0.0, 0.0, 0.0), res=0.5, ext="png", **kw):
    img = tmp_path / f"m.{ext}"
    Image.fromarray(np.asarray(pixels, np.uint8), mode="L").save(img)
    y = tmp_path / "m.yaml"
    extra = "".join(f"{k}: {v}\n" for k, v in kw.items())
    y.write_text(
        f"image: m.{ext}\nresolution: {res}\norigin: [{origin[0]}, {origin[1]}, "
        f"{origin[2]}]\nnegate: {negate}\noccupied_thresh: 0.65\nfree_thresh: 0.196\n" + extra
    )
    return y


def test_ros_thresholds_and_orientation(tmp_path):
    # Top row of the image is the map's north edge; 254 free, 0 occupied, 205 unknown.
    px = [[254, 0, 205], [254, 254, 100]]
    g = load_occupancy_map(_map(tmp_path, px))
    # Our row 0 is the bottom (south) row of the image.
    assert g.free.tolist() == [[True, True, False], [True, False, False]]
    # p = (255 - 100)/255 = 0.61: neither free (< 0.196) nor occupied: unknown, not free.


def test_negate_inverts(tmp_path):
    px = [[254, 0]]
    g = load_occupancy_map(_map(tmp_path, px, negate=1))
    assert g.free.tolist() == [[False, True]]


def test_origin_places_lower_left_cell(tmp_path):
    px = [[0, 0, 0], [0, 0, 254]]  # free cell: bottom-right
    g = load_occupancy_map(_map(tmp_path, px, origin=(10.0, -4.0, 0.0), res=0.5))
    assert g.is_free(np.array([11.25]), np.array([-3.75]))[0]
    assert not g.is_free(np.array([10.25]), np.array([-3.75]))[0]
    assert g.extent == (10.0, 11.5, -4.0, -3.0)


def test_pgm_image(tmp_path):
    g = load_occupancy_map(_map(tmp_path, [[254, 0]], ext="pgm"))
    assert g.free.tolist() == [[True, False]]


def test_inflation_keeps_radius_from_every_occupied_centre(tmp_path):
    """One occupied cell in an open map: the inflated free cells are exactly those whose
    centre is at least the radius from its centre (by hand: 0.3 m at 0.1 m cells is three
    cells along an axis, and (2, 2) cells is 0.283 m, too near, (2, 3) 0.361 m, far enough)."""
    px = np.full((41, 41), 254, np.uint8)
    px[20, 20] = 0
    g = load_occupancy_map(_map(tmp_path, px, res=0.1))
    inf = Clearance(g).inflated(0.3)
    assert inf.free[20, 23] and not inf.free[20, 22]
    assert not inf.free[22, 22] and inf.free[22, 23]
    i, j = np.nonzero(inf.free)
    x, y = g.cell_centres(i, j)
    ox, oy = g.cell_centres(20, 20)
    assert np.hypot(x - ox, y - oy).min() >= 0.3 - 1e-9


def test_dem_bilinear_plane(tmp_path):
    px = np.full((20, 30), 254, np.uint8)
    g = load_occupancy_map(_map(tmp_path, px, origin=(2.0, 3.0, 0.0), res=0.5))
    xs = 1.0 + (np.arange(18) + 0.5)
    ys = 2.0 + (np.arange(13) + 0.5)
    X, Y = np.meshgrid(xs, ys[::-1])
    write_dem(tmp_path / "d.tif", 0.1 * X - 0.05 * Y + 3.0, 1.0, 15.0, 1.0)
    t = load_dem(tmp_path / "d.tif", g)
    rng = np.random.default_rng(3)
    px_, py_ = rng.uniform(2, 17, 50), rng.uniform(3, 13, 50)
    # Bilinear interpolation reproduces a plane exactly.
    np.testing.assert_allclose(t.height(px_, py_), 0.1 * px_ - 0.05 * py_ + 3.0, atol=1e-5)


def test_dem_must_cover_map(tmp_path):
    g = load_occupancy_map(_map(tmp_path, np.full((20, 30), 254, np.uint8), res=0.5))
    write_dem(tmp_path / "d.tif", np.zeros((5, 5)), 0.0, 5.0, 1.0)
    with pytest.raises(InputError, match="extent"):
        load_dem(tmp_path / "d.tif", g)


def test_dem_nan_rejected(tmp_path):
    g = load_occupancy_map(_map(tmp_path, np.full((4, 4), 254, np.uint8), res=0.5))
    z = np.zeros((4, 4))
    z[1, 2] = np.nan
    write_dem(tmp_path / "d.tif", z, -1.0, 3.0, 1.0)
    with pytest.raises(InputError, match="NaN"):
        load_dem(tmp_path / "d.tif", g)


def test_is_free_compiled_lookup_matches_the_cells():
    """is_free against the cell each point falls in, computed here from the grid's
    geometry: inside free cells True, in occupied cells and off the map False."""
    from drake_gnc.world.grid import OccupancyGrid

    rng = np.random.default_rng(0)
    g = OccupancyGrid(rng.random((30, 40)) > 0.3, 0.05, np.array([-1.0, 2.0]))
    x, y = rng.uniform(-3.0, 3.0, (50, 37)), rng.uniform(0.0, 5.0, (50, 37))
    j, i = np.floor((x + 1.0) / 0.05).astype(int), np.floor((y - 2.0) / 0.05).astype(int)
    inside = (i >= 0) & (i < 30) & (j >= 0) & (j < 40)
    expected = np.zeros(x.shape, bool)
    expected[inside] = g.free[i[inside], j[inside]]
    assert np.array_equal(g.is_free(x, y), expected)


def test_line_look_ups_are_is_free_at_their_points():
    """The beam's look-ups, which make each point as they read it, give what is_free gives at
    the points s_i n + u_k d and base_k + o_m n built here as arrays, bit for bit (the same
    arithmetic)."""
    from drake_gnc.world.grid import OccupancyGrid

    rng = np.random.default_rng(1)
    g = OccupancyGrid(rng.random((60, 80)) > 0.4, 0.05, np.array([0.5, -1.0]))
    for theta in rng.uniform(-np.pi, np.pi, 20):
        d, n = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
        s, u = rng.uniform(-3.0, 6.0, 7), np.arange(-4.0, 7.0, 0.021)
        x = s[:, None] * n[0] + u[None, :] * d[0]
        y = s[:, None] * n[1] + u[None, :] * d[1]
        assert np.array_equal(g.free_on_lines(s, u, n, d), g.is_free(x, y))
        base, offsets = rng.uniform(-1.0, 5.0, (30, 2)), rng.uniform(-2.0, 2.0, 9)
        beside = base[:, None, :] + offsets[None, :, None] * n
        assert np.array_equal(
            g.free_beside(base, offsets, n), g.is_free(beside[..., 0], beside[..., 1])
        )


def _occupied_centres(g):
    """Every occupied cell's centre, and the ring of cells round the map (outside counts
    occupied)."""
    i, j = np.nonzero(np.pad(~g.free, 1, constant_values=True))
    return np.column_stack(
        [g.origin[0] + (j - 0.5) * g.resolution, g.origin[1] + (i - 0.5) * g.resolution]
    )


def test_clearance_is_the_distance_to_the_nearest_occupied_centre():
    """Clearance.at against brute force (a k-d tree of every occupied centre, less half a
    cell) on random grids, cells and points, sparse rows and dense clutter alike; and the
    inflated cells are exactly those whose centre is at least the radius from every
    occupied centre."""
    from scipy.spatial import cKDTree

    from drake_gnc.world.grid import OccupancyGrid

    rng = np.random.default_rng(5)
    for k in range(60):
        shape = rng.integers(3, 70, 2)
        density = rng.uniform(0.001, 0.02) if k % 2 else rng.uniform(0.02, 0.5)
        g = OccupancyGrid(rng.random(shape) > density, float(rng.choice([0.05, 0.1, 0.25])),
                          rng.uniform(-5.0, 5.0, 2))  # fmt: skip
        c = Clearance(g)
        tree = cKDTree(_occupied_centres(g))
        x0, x1, y0, y1 = g.extent
        pts = rng.uniform([x0, y0], [x1, y1], (400, 2))
        expected = tree.query(pts)[0] - 0.5 * g.resolution
        np.testing.assert_allclose(c.at(pts), expected, rtol=0, atol=1e-9)
        radius = rng.uniform(0.01, 1.5)
        i, j = np.nonzero(np.ones(g.shape, bool))
        centres = np.column_stack(g.cell_centres(i, j))
        far = (tree.query(centres)[0] >= radius).reshape(g.shape) & g.free
        assert np.array_equal(c.inflated(radius).free, far)
