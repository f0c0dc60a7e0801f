"""Where the map frame lies on the Earth (mission keys `crs`, `origin_lla`; docs/georeference.md).

- `crs: EPSG:32632`: the map frame's x, y are that projected CRS's easting and northing (m)
  and z its heights; the occupancy map's origin, the obstacles and `pointing_target` are
  given in it. The planner and the simulation work in a *local* frame, the map frame shifted
  by `local_origin` (the field's lower-left corner), so UTM's 5e6 m coordinates cost no
  precision; the files we write are in the map frame again.
- `origin_lla: [lat, lon, alt]`: the map frame is a local level frame at that WGS84 point:
  x east and y north on the azimuthal equidistant projection centred there (the projection
  PX4 uses for its local position), z the height above `alt`.
- Neither: the map frame is on no map; geographic exports are not written.

pyproj does every conversion; nothing here is a hand-written projection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from drake_gnc.errors import InputError

WGS84 = CRS.from_epsg(4326)


@dataclass(frozen=True)
class Georeference:
    """The map frame's CRS (projected, metres) and the height of its z = 0 above the CRS's
    vertical datum (`origin_lla`'s alt; 0 with `crs`)."""

    crs: CRS
    height_datum_m: float = 0.0

    @property
    def name(self):
        return self.crs.to_string()

    def _to_wgs84(self):
        return Transformer.from_crs(self.crs, WGS84, always_xy=True)

    def to_lon_lat_alt(self, points):
        """Map-frame points (N, 3), m -> (N, 3) longitude, latitude (deg), height (m)."""
        p = np.atleast_2d(np.asarray(points, float))
        lon, lat = self._to_wgs84().transform(p[:, 0], p[:, 1])
        return np.column_stack([lon, lat, p[:, 2] + self.height_datum_m])

    def from_lon_lat(self, lon, lat):
        """WGS84 longitude, latitude (deg) -> map-frame x, y (m)."""
        t = Transformer.from_crs(WGS84, self.crs, always_xy=True)
        return t.transform(np.asarray(lon, float), np.asarray(lat, float))

    def north_deg(self, x, y):
        """Direction of true north at map point (x, y): its angle from the map's +y axis,
        counter-clockwise positive, deg (minus the CRS's meridian convergence)."""
        lon, lat, _ = self.to_lon_lat_alt([[x, y, 0.0]])[0]
        xn, yn = self.from_lon_lat(lon, lat + 1e-4)
        return float(np.degrees(np.arctan2(-(xn - x), yn - y)))


def projected_crs(text, file, key):
    """The CRS named by `text` (EPSG code, WKT, PROJ string); it must be projected, in metres."""
    try:
        crs = CRS.from_user_input(text)
    except CRSError as e:
        raise InputError(file, key, f"unknown CRS {text!r}: {str(e).splitlines()[0]}") from None
    if not crs.is_projected:
        raise InputError(
            file,
            key,
            f"{crs.to_string()} is not a projected CRS (its unit is degrees): give one in "
            "metres, such as the field's UTM zone",
        )
    unit = crs.axis_info[0].unit_name if crs.axis_info else ""
    if unit not in ("metre", "meter"):
        raise InputError(file, key, f"{crs.to_string()} is in {unit}, not metres")
    return crs


def local_level_crs(lat, lon):
    """The azimuthal equidistant projection centred at (lat, lon) on WGS84."""
    return CRS.from_proj4(f"+proj=aeqd +lat_0={lat!r} +lon_0={lon!r} +datum=WGS84 +units=m")


def georeference(mission):
    """The mission's `Georeference`, or None when it has neither `crs` nor `origin_lla`.
    Raises InputError for an unknown or unusable CRS."""
    if mission.crs is not None:
        return Georeference(projected_crs(mission.crs, mission.path, "crs"))
    if mission.origin_lla is not None:
        lat, lon, alt = mission.origin_lla
        return Georeference(local_level_crs(lat, lon), float(alt))
    return None
