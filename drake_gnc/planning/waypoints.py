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
    sortie: np.ndarray | None = None  # (N,) int, from 1 (None: all one sortie)

    def __post_init__(self):
        if self.sortie is None:
            self.sortie = np.ones(len(self.t), int)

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
    # Along a sloped ground the velocity follows the ground's height change along the piece
    # (a central difference 5 cm each way, all inner way-points at once).
    vz = np.zeros(len(xy))
    inner = np.nonzero(~np.array(corner))[0]
    h = 0.05
    speed = np.hypot(vel2[inner, 0], vel2[inner, 1])
    dirn = vel2[inner] / np.maximum(speed, 1e-12)[:, None]
    p1, p0 = xy[inner] + h * dirn, xy[inner] - h * dirn
    slope = (terrain.height(p1[:, 0], p1[:, 1]) - terrain.height(p0[:, 0], p0[:, 1])) / (2 * h)
    vz[inner] = slope * speed
    n = len(xy)
    return Waypoints(
        t=np.arange(n) * float(interval_s),
        position=np.column_stack([xy, z]),
        velocity=np.column_stack([vel2, vz]),
        acceleration=np.zeros((n, 3)),
        corner=np.array(corner),
    )


def vertical_waypoints(xy, z0, z1, speed_m_s, interval_s):
    """A climb (or descent) at xy from z0 to z1 at most `speed_m_s`, from rest to rest: the
    way-points after the first, (positions (k, 3), velocities (k, 3), corners (k,))."""
    dz = z1 - z0
    k = max(int(np.ceil(abs(dz) / (speed_m_s * interval_s) - 1e-9)), 1)
    z = z0 + dz * np.arange(1, k + 1) / k
    vel = np.zeros((k, 3))
    vel[:-1, 2] = dz / (k * interval_s)
    corner = np.zeros(k, bool)
    corner[-1] = True
    return np.column_stack([np.tile(xy, (k, 1)), z]), vel, corner


def sortie_waypoints(sorties, terrain, touchdown_z, altitude_agl_m, cruise_speed_m_s,
                     interval_s, swap_s):  # fmt: skip
    """Every sortie's way-points in flight order, one timeline (docs/sorties.md): at rest on
    the pad at `touchdown_z`, the climb, the sortie's polyline at altitude, the descent, at
    rest on the pad; between sorties the pad's rest for the battery swap (whole intervals,
    counted with the next sortie). Sets each sortie's take-off and landing times."""
    pos, vel, corner, sortie = [], [], [], []
    for s in sorties:
        if pos:  # the battery swap: at rest on the pad
            n_rest = max(int(np.ceil(swap_s / interval_s - 1e-9)), 1)
            pos.append(np.tile(pos[-1][-1], (n_rest, 1)))
            vel.append(np.zeros((n_rest, 3)))
            corner.append(np.ones(n_rest, bool))
            sortie.append(np.full(n_rest, s.index))
        else:
            pos.append(np.array([[*s.polyline[0], touchdown_z]]))
            vel.append(np.zeros((1, 3)))
            corner.append(np.ones(1, bool))
            sortie.append(np.full(1, s.index))
        start = sum(len(p) for p in pos) - 1
        air = make_waypoints(s.polyline, terrain, altitude_agl_m, cruise_speed_m_s, interval_s)
        up = vertical_waypoints(
            s.polyline[0], touchdown_z, air.position[0, 2], cruise_speed_m_s, interval_s
        )
        down = vertical_waypoints(
            s.polyline[-1], air.position[-1, 2], touchdown_z, cruise_speed_m_s, interval_s
        )
        for p, v, c in (up, (air.position[1:], air.velocity[1:], air.corner[1:]), down):
            pos.append(p)
            vel.append(v)
            corner.append(c)
            sortie.append(np.full(len(p), s.index))
        end = sum(len(p) for p in pos) - 1
        s.t_takeoff_s, s.t_landing_s = start * interval_s, end * interval_s
        s.flight_time_s = s.t_landing_s - s.t_takeoff_s
    position = np.vstack(pos)
    n = len(position)
    return Waypoints(
        t=np.arange(n) * float(interval_s),
        position=position,
        velocity=np.vstack(vel),
        acceleration=np.zeros((n, 3)),
        corner=np.concatenate(corner),
        sortie=np.concatenate(sortie),
    )
