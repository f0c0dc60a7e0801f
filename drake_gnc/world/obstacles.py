"""Unmapped obstacles: vertical cylinders standing on the ground (paper Sec. 3.5), and the
distances from points to their surfaces that the re-planner, perception and the verdict
measure the same way.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

# The height perception gives a cylinder whose top no lidar beam has seen (docs/perception.md):
# taller than any ceiling, so that no detour plans to fly over a top it does not know.
UNSEEN_TOP_HEIGHT_M = 1000.0


@dataclass(frozen=True)
class Obstacle:
    """A vertical cylinder standing on the ground, unknown to the planner (Sec. 3.5), map
    frame, m. `base` is the ground's height at its centre: 0 as read, set by `standing_on`."""

    x: float
    y: float
    radius: float
    height: float
    base: float = 0.0

    @property
    def top(self):
        return self.base + self.height

    def standing_on(self, terrain):
        """The obstacle on the DEM's ground (`terrain.Terrain`)."""
        return dataclasses.replace(self, base=float(terrain.height(self.x, self.y)))


def cylinder_distance(p, c: Obstacle, infinite=False):
    """Distance from p to the cylinder's surface and the unit direction away from its nearest
    point (`infinite`: the cylinder taken as infinitely tall, distance horizontal)."""
    dx, dy = p[0] - c.x, p[1] - c.y
    rh = math.hypot(dx, dy)
    ux, uy = (dx / rh, dy / rh) if rh > 1e-12 else (1.0, 0.0)
    radial = rh - c.radius
    above = p[2] - c.top
    if infinite or above <= 0.0:
        return radial, (ux, uy, 0.0)
    if radial <= 0.0:
        return above, (0.0, 0.0, 1.0)
    d = math.hypot(radial, above)
    return d, (ux * radial / d, uy * radial / d, above / d)


def surface_distances(points, c: Obstacle):
    """`cylinder_distance` of many points (K, 3) at once (the distances alone), m."""
    points = np.asarray(points, float)
    radial = np.hypot(points[:, 0] - c.x, points[:, 1] - c.y) - c.radius
    above = points[:, 2] - c.top
    return np.where(above <= 0.0, radial, np.where(radial <= 0.0, above, np.hypot(radial, above)))


def obstacle_clearance_m(cylinders, position):
    """Distance from each position (K, 3) to the nearest obstacle's surface (cylinders as
    config.Obstacle), m; None without obstacles."""
    if not cylinders:
        return None
    return np.min([surface_distances(position, c) for c in cylinders], axis=0)
