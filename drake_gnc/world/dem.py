"""The digital elevation model of the ground (paper Sec. 2.1): a single-band GeoTIFF read with
rasterio (reprojected into the map's CRS where it is in another), as `Terrain`, the ground's
height z(x, y) in the local frame; flat z = 0 without one.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from drake_gnc.errors import InputError
from drake_gnc.world.grid import OccupancyGrid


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
    path = Path(path)
    t, z, src_crs = _read_dem(path)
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
    dem_ext = (t.c - ox, t.c - ox + z.shape[1] * t.a, yc0 - 0.5 * dy, yc0 + (z.shape[0] - 0.5) * dy)
    _check_covers(path, dem_ext, grid.extent, (ox, oy))
    return Terrain(z, xc0, yc0, dx, dy)


def _read_dem(path):
    """The GeoTIFF's transform, heights and CRS (None without one), checked: one band, north
    up, a pixel scale, no no-data or NaN."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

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
    return t, z, src_crs


def _check_covers(path, dem_ext, map_ext, origin, tol=1e-6):
    """The DEM's extent (xmin, xmax, ymin, ymax, local frame) covers the map's."""
    xmin, xmax, ymin, ymax = map_ext
    ox, oy = origin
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
