"""Timed 3D way-points from the coverage path (paper Sec. 2.2 end, Sec. 2.3.1; docs/trajectory.md
[corners]).

Corners at every piece end; each piece split evenly into k = ceil(L / (v T)) intervals so that
consecutive way-points are T = `waypoint_interval` apart; z = ground + altitude AGL; velocity 0
at corners and, in between, the piece's own mean speed L / (k T) <= v along it (so speed and
spacing agree); acceleration 0 everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Waypoints:
    t: np.ndarray  # (N,) s, from 0
    position: np.ndarray  # (N, 3) m, map frame
    velocity: np.ndarray  # (N, 3) m/s
    acceleration: np.ndarray  # (N, 3) m/s^2
    corner: np.ndarray  # (N,) bool

    def __len__(self):
        return len(self.t)

    @property
    def Y(self):
        """(N, 9) outputs y_i = [b_i, v_i, a_i] of Eq. 3."""
        return np.hstack([self.position, self.velocity, self.acceleration])


def make_waypoints(vertices_xy, terrain, altitude_agl_m, cruise_speed_m_s, interval_s):
    """Way-points along the polyline `vertices_xy` (every vertex a corner)."""
    v = np.asarray(vertices_xy, float)
    step = cruise_speed_m_s * interval_s
    xy, vel, corner = [v[0]], [np.zeros(2)], [True]
    for a, b in zip(v[:-1], v[1:], strict=True):
        d = b - a
        length = float(np.hypot(*d))
        k = max(int(np.ceil(length / step - 1e-9)), 1)
        # Inner way-points at the piece's own mean speed (at most cruise_speed): equal steps
        # in distance and in time, so the speeds asked agree with the way-points' spacing.
        speed = length / (k * interval_s)
        u = d / length
        for m in range(1, k):
            xy.append(a + d * (m / k))
            vel.append(speed * u)
            corner.append(False)
        xy.append(b)
        vel.append(np.zeros(2))
        corner.append(True)
    xy = np.array(xy)
    vel2 = np.array(vel)
    z = terrain.height(xy[:, 0], xy[:, 1]) + altitude_agl_m
    # Along a sloped ground the velocity follows the ground's height change along the piece.
    vz = np.zeros(len(xy))
    for i in np.nonzero(~np.array(corner))[0]:
        h = 0.05
        dirn = vel2[i] / max(np.hypot(*vel2[i]), 1e-12)
        p1, p0 = xy[i] + h * dirn, xy[i] - h * dirn
        slope = (terrain.height(p1[0], p1[1]) - terrain.height(p0[0], p0[1])) / (2 * h)
        vz[i] = float(slope) * np.hypot(*vel2[i])
    n = len(xy)
    return Waypoints(
        t=np.arange(n) * float(interval_s),
        position=np.column_stack([xy, z]),
        velocity=np.column_stack([vel2, vz]),
        acceleration=np.zeros((n, 3)),
        corner=np.array(corner),
    )
