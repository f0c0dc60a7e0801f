"""Fields from vector data (mission key `field`): a surveyed block's boundary and vine rows,
rasterised into the occupancy grid of Sec. 2.1 (docs/georeference.md [vector-field]).

The file (GeoJSON, GeoPackage, shapefile: anything GDAL reads, through pyogrio) holds:
- the boundary: one or more Polygon features, the area that may be flown;
- the rows: LineString features along the vine rows, each `canopy_width` m wide (a feature
  property, or the mission's `canopy_width`).
Its CRS may be any (RFC 7946 GeoJSON is WGS84); the geometry is projected into the map
frame with pyproj. A cell is free when its centre is inside the boundary and outside every
row's canopy (GDAL's rasteriser, through rasterio).
"""

from __future__ import annotations

import math

import numpy as np

from drake_gnc.errors import InputError
from drake_gnc.world.dem import north_up
from drake_gnc.world.grid import OccupancyGrid

CANOPY_KEY = "canopy_width"


def _read(path):
    import pyogrio.raw
    from pyogrio.errors import DataLayerError, DataSourceError

    try:
        meta, _, wkb, values = pyogrio.raw.read(path)
    except (DataSourceError, DataLayerError, OSError, ValueError) as e:
        why = " ".join(str(e).split()) or type(e).__name__
        raise InputError(path, "(file)", f"not a readable vector file: {why}") from None
    return meta, wkb, dict(zip(meta["fields"], values, strict=True))


def _to_map_frame(geoms, src_crs, georef, path):
    import shapely
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError

    try:
        src = CRS.from_user_input(src_crs)
    except CRSError:
        raise InputError(path, "crs", f"unknown CRS {src_crs!r}") from None
    if src.equals(georef.crs, ignore_axis_order=True):
        return geoms
    t = Transformer.from_crs(src, georef.crs, always_xy=True)
    return shapely.transform(geoms, lambda xy: np.column_stack(t.transform(xy[:, 0], xy[:, 1])))


def load_vector_field(mission, georef):
    """The occupancy grid (map frame, cells of `field_resolution` on whole multiples of it,
    spanning the boundary) and the boundary (shapely, map frame) of `mission.field`."""
    import shapely

    path = mission.field
    if georef is None:
        raise InputError(
            mission.path, "field", "a vector field needs `crs` or `origin_lla` to be placed"
        )
    if not path.is_file():
        raise InputError(path, "(file)", "field file not found")
    meta, wkb, props = _read(path)
    if meta.get("crs") is None:
        raise InputError(path, "crs", "the file names no CRS (a shapefile without its .prj?)")
    geoms = shapely.from_wkb(wkb)
    boundary, rows = _classify(geoms, props.get(CANOPY_KEY), mission.canopy_width_m, path)
    geoms = _to_map_frame(geoms, meta["crs"], georef, path)
    edge = shapely.union_all(geoms[boundary])
    return _rasterise(geoms, boundary, rows, edge, mission), edge


def _classify(geoms, widths, default_width_m, path):
    """The features' indices: the boundary's polygons, and the rows' lines with their canopy
    widths (m; the feature's `canopy_width`, else the mission's)."""
    from shapely.validation import explain_validity

    boundary, rows = [], []
    for k, g in enumerate(geoms):
        key = f"features[{k}]"
        if g is None or g.is_empty:
            raise InputError(path, key, "has no geometry")
        if g.geom_type in ("Polygon", "MultiPolygon"):
            if not g.is_valid:
                raise InputError(path, key, f"invalid boundary: {explain_validity(g)}")
            boundary.append(k)
        elif g.geom_type in ("LineString", "MultiLineString"):
            w = default_width_m if widths is None else widths[k]
            if w is None or (isinstance(w, float) and math.isnan(w)):
                w = default_width_m
            if isinstance(w, (bool, str)) or not (isinstance(w, (int, float)) and w > 0):
                raise InputError(path, f"{key}.{CANOPY_KEY}", f"expected a width > 0 m, got {w!r}")
            rows.append((k, float(w)))
        else:
            raise InputError(
                path, key, f"a {g.geom_type} is neither the boundary (Polygon) nor a row (Line)"
            )
    if not boundary:
        raise InputError(path, "(features)", "no boundary: the file holds no Polygon")
    return boundary, rows


def _rasterise(geoms, boundary, rows, edge, mission):
    """The occupancy grid: free inside the boundary, occupied under each row's canopy."""
    import shapely
    from rasterio.features import rasterize

    res = mission.field_resolution_m
    minx, miny, maxx, maxy = edge.bounds
    # Whole cells in the map frame; the micrometre of tolerance keeps a bound on a cell edge
    # (moved by a projection's round trip) from floating one cell out.
    eps = 1e-6
    x0 = math.floor((minx + eps) / res) * res
    y0 = math.floor((miny + eps) / res) * res
    w = max(math.ceil((maxx - eps - x0) / res), 1)
    h = max(math.ceil((maxy - eps - y0) / res), 1)
    if w * h > 4e8:
        raise InputError(
            mission.path, "field_resolution", f"{w} x {h} cells: too many; use coarser cells"
        )
    # Rasterise near the origin (cell edges at whole multiples of res, no 5e6 m offsets).
    local = shapely.transform(geoms, lambda xy: xy - (x0, y0))
    t = north_up(0.0, h * res, res, res)
    inside = rasterize([local[k] for k in boundary], out_shape=(h, w), transform=t)
    canopy = [local[k].buffer(width / 2, cap_style="flat") for k, width in rows]
    occupied = rasterize(canopy, out_shape=(h, w), transform=t) if canopy else 0
    free = (inside > 0) & ~(occupied > 0)
    return OccupancyGrid(np.ascontiguousarray(free[::-1]), res, np.array([x0, y0]))
