"""Maps (paper Sec. 2.1): the occupancy grid of the field and the digital elevation model.

Occupancy maps are ROS map_server maps (YAML + PNG/PGM, read with Pillow); DEMs are
single-band GeoTIFFs placed by their tie point and pixel scale (read with rasterio).
Grid convention here: `free[i, j]` is row i counted from the *bottom* (y grows with i),
column j (x grows with j); cell centres at origin + (j + 1/2, i + 1/2) * resolution.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError
from scipy import ndimage

from drake_gnc.errors import InputError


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


def dilated_by_rows(occ, half_width):
    """Binary dilation of `occ` (outside it: False) by the symmetric structure whose row dy
    (-r..r) is the run |dx| <= half_width[dy + r] (-1: an empty row): as
    scipy.ndimage.binary_dilation with that structure, in a time that grows with the rows of
    the structure, not its area (a 100 ha map inflated by a disk of a dozen cells)."""
    cap = int(max(half_width.max(), 0)) + 1  # distances past the widest run all count alike
    dtype = np.uint8 if cap < 255 else np.uint32
    return _dilated_by_rows(occ, np.asarray(half_width, np.int64), np.empty(occ.shape, dtype))


@numba.njit(cache=True, nogil=True)
def _dilated_by_rows(occ, half_width, near):
    """`dilated_by_rows`: each cell's distance (cells, capped) to the nearest set cell of its
    own row, then each cell set where a row within reach has one within that row's run."""
    h, w = occ.shape
    r = (len(half_width) - 1) // 2
    cap = max(half_width.max(), 0) + 1
    for i in range(h):
        d = cap
        for j in range(w):
            d = 0 if occ[i, j] else min(d + 1, cap)
            near[i, j] = d
        d = cap
        for j in range(w - 1, -1, -1):
            d = 0 if occ[i, j] else min(d + 1, cap)
            near[i, j] = min(near[i, j], d)
    out = np.zeros((h, w), np.bool_)
    for i in range(h):
        for dy in range(-r, r + 1):
            reach = half_width[dy + r]
            if reach < 0 or i + dy < 0 or i + dy >= h:
                continue
            for j in range(w):
                if near[i + dy, j] <= reach:
                    out[i, j] = True
    return out


@dataclass
class OccupancyGrid:
    free: np.ndarray  # bool (rows, cols): True where the cell is known free (paper's M_ij = 1)
    resolution: float  # m per cell
    origin: np.ndarray  # (x, y) of the lower-left corner of the lower-left cell, m
    # is_free's look-up table, built on first use: treat `free` as read-only after that.
    _padded: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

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

    def inflated(self, radius_m: float) -> OccupancyGrid:
        """Free space shrunk by `radius_m`: a cell stays free only if every point of it is at
        least `radius_m` from every occupied cell (and the map's edge)."""
        occ = np.pad(~self.free, 1, constant_values=True)
        if radius_m <= 0:
            return OccupancyGrid(self.free.copy(), self.resolution, self.origin.copy())
        r = int(np.ceil(radius_m / self.resolution)) + 1
        yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
        # Distance between the two cells' squares, not their centres.
        gap = np.hypot(np.maximum(np.abs(xx) - 1, 0), np.maximum(np.abs(yy) - 1, 0))
        disk = gap * self.resolution < radius_m - 1e-9
        # The disk's rows are runs |dx| <= half_width (gap grows with |dx|), -1 where empty.
        half_width = np.where(disk.any(axis=1), disk.sum(axis=1) // 2, -1)
        grown = dilated_by_rows(occ, half_width)
        return OccupancyGrid(~grown[1:-1, 1:-1], self.resolution, self.origin.copy())


def _ros_key(data, file, key, kind):
    if key not in data:
        raise InputError(file, key, "missing")
    v = data[key]
    if kind == "number":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(file, key, f"expected a number, got {v!r}")
        return float(v)
    return v


def load_occupancy_map(yaml_path) -> OccupancyGrid:
    """Read a ROS map_server map: `image`, `resolution`, `origin`, `negate`, `occupied_thresh`,
    `free_thresh`, optional `mode` (trinary, scale or raw). Unknown cells are not free."""
    yaml_path = Path(yaml_path)
    try:
        data = yaml.safe_load(yaml_path.read_text())
    except OSError as e:
        raise InputError(yaml_path, "(file)", f"cannot read: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        raise InputError(yaml_path, "(file)", f"not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise InputError(yaml_path, "(top level)", "expected a mapping")
    known = {"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode"}
    for k in data:
        if k not in known:
            raise InputError(yaml_path, k, "unknown key of a ROS map")
    image = _ros_key(data, yaml_path, "image", "str")
    if not isinstance(image, str):
        raise InputError(yaml_path, "image", f"expected a file name, got {image!r}")
    res = _ros_key(data, yaml_path, "resolution", "number")
    if res <= 0:
        raise InputError(yaml_path, "resolution", "must be > 0")
    origin = data.get("origin")
    if (
        not isinstance(origin, list)
        or len(origin) != 3
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in origin)
    ):
        raise InputError(yaml_path, "origin", f"expected [x, y, yaw], got {origin!r}")
    if abs(origin[2]) > 1e-12:
        raise InputError(yaml_path, "origin", "a rotated map (yaw != 0) is not supported")
    negate = data.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise InputError(yaml_path, "negate", f"expected 0 or 1, got {negate!r}")
    occ_t = _ros_key(data, yaml_path, "occupied_thresh", "number")
    free_t = _ros_key(data, yaml_path, "free_thresh", "number")
    if not 0 <= free_t <= occ_t <= 1:
        raise InputError(yaml_path, "free_thresh", "need 0 <= free_thresh <= occupied_thresh <= 1")
    mode = data.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise InputError(yaml_path, "mode", f"expected trinary, scale or raw, got {mode!r}")
    img_path = yaml_path.parent / image
    try:
        with Image.open(img_path) as im:
            im.load()
            pixels = _grey_pixels(im)
    except FileNotFoundError:
        raise InputError(yaml_path, "image", f"file not found: {img_path}") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InputError(yaml_path, "image", f"not a readable image: {e}") from None
    if mode == "raw":
        free = pixels <= free_t * 100.0  # raw: the pixel value is the occupancy percentage
    else:
        # ROS: p = (255 - x) / 255 (x / 255 when negate); free if p < free_thresh.
        p = pixels / 255.0 if negate else (255.0 - pixels) / 255.0
        free = p < free_t
    # Image row 0 is the top of the map; our row 0 is the bottom.
    return OccupancyGrid(np.ascontiguousarray(free[::-1]), res, np.array(origin[:2], float))


def _grey_pixels(im):
    """Lightness 0-255 of each pixel as ROS map_server takes it (mean of colour channels)."""
    if im.mode in ("L", "P", "1", "I", "I;16", "F"):
        arr = np.asarray(im.convert("L") if im.mode in ("P", "1") else im, dtype=float)
        if im.mode.startswith("I;16") or im.mode == "I":
            arr = arr / 257.0
        return arr
    rgb = np.asarray(im.convert("RGB"), dtype=float)
    return rgb.mean(axis=2)


class Terrain:
    """Ground height z(x, y) in the map frame: bilinear in a DEM, or flat z = 0."""

    def __init__(self, heights=None, x0=0.0, y0=0.0, dx=1.0, dy=1.0):
        # heights[i, j] at (x0 + j dx, y0 + i dy): pixel centres, i growing with y.
        self.heights = heights
        self.x0, self.y0, self.dx, self.dy = x0, y0, dx, dy

    @property
    def flat(self):
        return self.heights is None

    def height(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        if self.heights is None:
            return np.zeros(np.broadcast(x, y).shape)
        h, w = self.heights.shape
        fx = np.clip((x - self.x0) / self.dx, 0.0, w - 1.0)
        fy = np.clip((y - self.y0) / self.dy, 0.0, h - 1.0)
        j = np.minimum(np.floor(fx).astype(int), max(w - 2, 0))
        i = np.minimum(np.floor(fy).astype(int), max(h - 2, 0))
        tx, ty = fx - j, fy - i
        H = self.heights
        j1 = np.minimum(j + 1, w - 1)
        i1 = np.minimum(i + 1, h - 1)
        return (1 - ty) * ((1 - tx) * H[i, j] + tx * H[i, j1]) + ty * (
            (1 - tx) * H[i1, j] + tx * H[i1, j1]
        )

    def tilt(self, x, y, step_m=0.05):
        """sqrt(1 + |grad z|^2) at (x, y), the gradient by central differences `step_m` apart:
        a height over the ground divided by it is the distance to the ground's tangent plane."""
        gx = (self.height(x + step_m, y) - self.height(x - step_m, y)) / (2 * step_m)
        gy = (self.height(x, y + step_m) - self.height(x, y - step_m)) / (2 * step_m)
        return np.sqrt(1.0 + gx * gx + gy * gy)


def load_dem(path, grid: OccupancyGrid, georef=None, frame_origin=(0.0, 0.0, 0.0)) -> Terrain:
    """Read a single-band GeoTIFF DEM of ground heights (m) covering the whole map, with no
    NaN or no-data value, as a `Terrain` in the local frame (map frame - `frame_origin`).

    With no CRS in the file, or no georeference in the mission, it is placed in the map
    frame by its tie point and pixel scale and its heights are map z. A georeferenced
    mission's DEM with a CRS is reprojected into the map's CRS with rasterio (bilinear)
    unless it is in it already, and its heights are taken above the vertical datum
    (docs/georeference.md)."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "(file)", "DEM file not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(path) as ds:
                if ds.count != 1:
                    raise InputError(path, "bands", f"expected 1 band, found {ds.count}")
                t = ds.transform
                z = ds.read(1).astype(float)
                nodata = ds.nodata
                src_crs = ds.crs
    except RasterioIOError as e:
        raise InputError(path, "(file)", f"not a readable GeoTIFF: {e}") from None
    if abs(t.b) > 1e-12 or abs(t.d) > 1e-12:
        raise InputError(path, "transform", "rotated DEMs are not supported")
    if t.a <= 0 or t.e == 0:
        raise InputError(path, "pixel_scale", "missing or invalid model pixel scale")
    if nodata is not None and np.any(z == nodata):
        raise InputError(path, "nodata", "the DEM has no-data cells")
    if not np.all(np.isfinite(z)):
        raise InputError(path, "values", "the DEM holds NaN or infinite heights")
    ox, oy, _ = frame_origin
    if src_crs is not None and src_crs.is_geographic and georef is None:
        raise InputError(
            path,
            "crs",
            f"the DEM is in degrees ({src_crs.to_string()}): give the mission a `crs` or "
            "`origin_lla` so that it can be placed",
        )
    if src_crs is not None and georef is not None:
        from pyproj import CRS

        if not CRS.from_wkt(src_crs.to_wkt()).equals(georef.crs, ignore_axis_order=True):
            return _reprojected_dem(path, z, t, src_crs, grid, georef, frame_origin)
        z = z - georef.height_datum_m
    # Pixel (row r, col c) centre: x = c0 + (c + 1/2) a, y = f + (r + 1/2) e (e < 0: north-up).
    dx, dy = t.a, t.e
    xc0 = t.c - ox + 0.5 * dx
    yc0 = t.f - oy + 0.5 * dy
    if dy < 0:
        z = z[::-1]
        yc0 = yc0 + (z.shape[0] - 1) * dy
        dy = -dy
    xmin, xmax, ymin, ymax = grid.extent
    dem_ext = (t.c - ox, t.c - ox + z.shape[1] * t.a, yc0 - 0.5 * dy, yc0 + (z.shape[0] - 0.5) * dy)
    tol = 1e-6
    if (
        dem_ext[0] > xmin + tol
        or dem_ext[1] < xmax - tol
        or dem_ext[2] > ymin + tol
        or dem_ext[3] < ymax - tol
    ):
        raise InputError(
            path,
            "extent",
            f"DEM covers x {dem_ext[0] + ox:.2f}..{dem_ext[1] + ox:.2f}, y {dem_ext[2] + oy:.2f}.."
            f"{dem_ext[3] + oy:.2f} m but the map spans x {xmin + ox:.2f}..{xmax + ox:.2f}, "
            f"y {ymin + oy:.2f}..{ymax + oy:.2f} m",
        )
    return Terrain(z, xc0, yc0, dx, dy)


def _reprojected_dem(path, z, t, src_crs, grid, georef, frame_origin):
    """The DEM warped onto a north-up grid in the map's CRS that covers the map with a pixel
    to spare on every side, at the resolution GDAL picks for the warp."""
    from rasterio.crs import CRS as RioCRS
    from rasterio.enums import Resampling
    from rasterio.transform import array_bounds
    from rasterio.warp import calculate_default_transform, reproject

    dst_crs = RioCRS.from_wkt(georef.crs.to_wkt())
    h, w = z.shape
    fit, _, _ = calculate_default_transform(src_crs, dst_crs, w, h, *array_bounds(h, w, t))
    res = min(abs(fit.a), abs(fit.e))
    ox, oy, _ = frame_origin
    xmin, xmax, ymin, ymax = grid.extent
    nx = int(np.ceil((xmax - xmin) / res)) + 2
    ny = int(np.ceil((ymax - ymin) / res)) + 2
    left, top = xmin + ox - res, ymax + oy + res
    out = np.full((ny, nx), np.nan)
    reproject(
        z,
        out,
        src_transform=t,
        src_crs=src_crs,
        dst_transform=north_up(left, top, res, res),
        dst_crs=dst_crs,
        src_nodata=np.nan,
        dst_nodata=np.nan,
        resampling=Resampling.bilinear,
    )
    if not np.all(np.isfinite(out)):
        raise InputError(
            path,
            "extent",
            f"the DEM ({src_crs.to_string()}) does not cover the map after reprojection to "
            f"{georef.name}: no height at {np.count_nonzero(~np.isfinite(out))} of {out.size} "
            "pixels",
        )
    heights = out[::-1] - georef.height_datum_m  # row 0 south, as Terrain takes it
    return Terrain(heights, left - ox + 0.5 * res, top - oy - (ny - 0.5) * res, res, res)


def north_up(left, top, dx, dy):
    """The affine transform of a north-up raster: pixels dx wide, dy high, its top-left corner
    at (left, top) (rasterio's from_origin, built directly)."""
    from rasterio.transform import Affine

    return Affine(dx, 0.0, left, 0.0, -dy, top)


def write_dem(path, heights_north_up, x_left, y_top, pixel_size, crs=None, pixel_height=None):
    """Write a single-band float32 GeoTIFF DEM (row 0 at the north edge) with rasterio, in
    `crs` (anything rasterio takes; none by default) with pixels `pixel_size` wide and
    `pixel_height` (default: as wide) high."""
    import rasterio

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with rasterio.open(
            path,
            "w",
            driver="GTiff",
            height=heights_north_up.shape[0],
            width=heights_north_up.shape[1],
            count=1,
            dtype="float32",
            transform=north_up(x_left, y_top, pixel_size, pixel_height or pixel_size),
            crs=crs,
        ) as ds:
            ds.write(heights_north_up.astype(np.float32), 1)


@dataclass
class Field:
    """The mission's terrain in the local frame (the map frame shifted by `frame_origin`,
    m; zero unless the mission has a `crs`): occupancy grid, its copy inflated by the
    airframe's radius plus the safety radius (where the vehicle's centre may go), the ground,
    and where the map frame is on the Earth (`georef.Georeference`, or None)."""

    grid: OccupancyGrid
    inflated: OccupancyGrid
    terrain: Terrain
    inflation_m: float
    frame_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    georef: object = None
    boundary: object = None  # shapely Polygon of the field's edge, local frame, if given
    _row_distance: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def centroid(self):
        """Centroid (x, y) of the field's free cells: the paper's polygon centroid S_p."""
        free = self.grid.free
        n = free.sum()
        j = np.arange(free.shape[1]) @ free.sum(axis=0) / n  # mean column and row, exactly
        i = np.arange(free.shape[0]) @ free.sum(axis=1) / n
        x, y = self.grid.cell_centres(i, j)
        return float(x), float(y)

    def row_distance_m(self):
        """Distance (m) from each cell of the grid to the nearest row or field-edge cell (0
        inside one): what the lidar's beams trace and the magnetometer's disturbance fades
        with. Computed once per field."""
        if self._row_distance is None:
            self._row_distance = (
                ndimage.distance_transform_edt(self.grid.free) * self.grid.resolution
            )
        return self._row_distance

    def to_map(self, points):
        """Local-frame points (..., 3) or (..., 2) in the map frame."""
        p = np.asarray(points, float)
        return p + self.frame_origin[: p.shape[-1]]

    def outline(self):
        """The field's edge (shapely Polygon, local frame): the vector field's boundary, or
        the outer edge of the grid's free cells with the rows inside filled."""
        if self.boundary is not None:
            return self.boundary
        from rasterio.features import shapes
        from shapely.geometry import shape

        g = self.grid
        filled = ndimage.binary_fill_holes(g.free)[::-1].astype(np.uint8)
        x0, _, _, y1 = g.extent
        t = north_up(x0, y1, g.resolution, g.resolution)
        parts = [shape(geom) for geom, v in shapes(filled, mask=filled > 0, transform=t) if v]
        return max(parts, key=lambda p: p.area).simplify(g.resolution / 2)


def load_field(mission) -> Field:
    from drake_gnc.georef import georeference

    georef = georeference(mission)
    boundary = None
    if mission.field is not None:
        from drake_gnc.vector_field import load_vector_field

        grid, boundary = load_vector_field(mission, georef)
        key_file, key = mission.field, "(features)"
    else:
        grid = load_occupancy_map(mission.map)
        key_file, key = mission.map, "image"
    if not grid.free.any():
        raise InputError(key_file, key, "the map has no free cell: nothing to cover")
    origin = np.zeros(3)
    if mission.crs is not None:  # compute near the field, not 5e6 m from the CRS's origin
        origin[:2] = grid.origin
        grid = OccupancyGrid(grid.free, grid.resolution, grid.origin - origin[:2])
        if boundary is not None:
            from shapely.affinity import translate

            boundary = translate(boundary, -origin[0], -origin[1])
    terrain = load_dem(mission.dem, grid, georef, origin) if mission.dem else Terrain()
    inflation = mission.vehicle.radius_m + mission.safety_radius_m
    return Field(grid, grid.inflated(inflation), terrain, inflation, origin, georef, boundary)
