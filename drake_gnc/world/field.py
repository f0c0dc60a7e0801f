"""The mission's field in the local frame: the occupancy grid (from a ROS map or vector
data), its clearance in metres and the free space inflated by the airframe's and the safety
radius (computed once, here), the ground, and where it lies on the Earth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from drake_gnc.errors import InputError
from drake_gnc.world.clearance import Clearance
from drake_gnc.world.dem import Terrain, load_dem, north_up
from drake_gnc.world.grid import OccupancyGrid
from drake_gnc.world.rosmap import load_occupancy_map


@dataclass
class Field:
    """The mission's terrain in the local frame (the map frame shifted by `frame_origin`,
    m; zero unless the mission has a `crs`): occupancy grid, its clearance (m, `Clearance`),
    the free space inflated by `inflation_m` = vehicle.radius + safety_radius (where the
    vehicle's centre may go: `clearance.inflated(inflation_m)`), the ground, and where the
    map frame is on the Earth (`georef.Georeference`, or None)."""

    grid: OccupancyGrid
    clearance: Clearance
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
    from drake_gnc.world.georef import georeference

    georef = georeference(mission)
    boundary = None
    if mission.field is not None:
        from drake_gnc.world.vector_field import load_vector_field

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
    clearance = Clearance(grid)
    inflated = clearance.inflated(inflation)
    return Field(grid, clearance, inflated, terrain, inflation, origin, georef, boundary)
