"""The offline half of the pipeline: mission -> terrain -> ISOA path -> way-points -> trajectory.

`plan_mission` runs the stages; `write_plan` writes the files of docs/contracts.md (`waypoints.csv`,
`trajectory.npz`, `plan.json`, `plan.png`) into a folder.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from drake_gnc.config import Mission
from drake_gnc.errors import InputError, NothingToCover
from drake_gnc.planning.isoa import CoveragePath, plan_coverage
from drake_gnc.planning.riccati import (
    MinSnapTrajectory,
    corridor_deviation,
    default_weights,
    knot_sample_times,
    solve_min_snap,
)
from drake_gnc.planning.sorties import TOUCHDOWN_GAP_M, Sortie, piece_time, plan_sorties
from drake_gnc.planning.trajectory import PiecewiseReference
from drake_gnc.planning.waypoints import Waypoints, make_waypoints, sortie_waypoints
from drake_gnc.signals import REFERENCE, TRAJECTORY_STATE
from drake_gnc.world.field import Field, load_field


@dataclass
class Plan:
    mission: Mission
    field: Field
    path: CoveragePath
    waypoints: Waypoints
    trajectory: MinSnapTrajectory
    weights: tuple  # S, Q, R
    x0: np.ndarray
    reference: PiecewiseReference  # the trajectory's exact pieces, position to snap
    samples_t: np.ndarray  # the way-points' times and the intervals' mid-points
    samples_X: np.ndarray  # (K, 12)
    samples_U: np.ndarray  # (K, 3)
    corridor_deviation_m: float
    planning_margin_m: float  # kept inside the inflated free space by the coverage path
    trajectory_time_s: float
    sorties: list  # sorties.Sortie, in flight order (one when the mission has no endurance)
    sortie_figures: dict | None = None  # transit and its lower bound (flown from home)

    def dense(self, max_points=20_000):
        """(t, positions (K, 3)) of the trajectory, evenly in time, for plots."""
        t = np.linspace(self.trajectory.t0, self.trajectory.t_final, max_points)
        return t, self.reference.evaluate(t, slice(0, 3))

    def obstacles(self):
        """The mission's obstacles in the local frame, standing on the DEM's ground."""
        return local_obstacles(self.mission, self.field)

    def pointing_target(self):
        """S_p (Sec. 3.4), local frame: the field polygon's centroid at ground height, or the
        mission's."""
        pt = self.mission.pointing_target
        if pt != "centroid":
            return np.array(pt, float) - self.field.frame_origin
        x, y = self.field.centroid()
        return np.array([x, y, float(self.field.terrain.height(x, y))])


def local_obstacles(mission: Mission, field):
    """The mission's obstacles (map frame) in the field's local frame, on its ground."""
    ox, oy, _ = field.frame_origin
    return [
        dataclasses.replace(ob, x=ob.x - ox, y=ob.y - oy).standing_on(field.terrain)
        for ob in mission.obstacles
    ]


def check_obstacles(mission: Mission, field):
    """Obstacles must stand in the field's free space: not off the map, not in a vine row."""
    x0, x1, y0, y1 = field.grid.extent
    for i, (ob, local) in enumerate(
        zip(mission.obstacles, local_obstacles(mission, field), strict=True)
    ):
        key = f"obstacles[{i}]"
        if not (x0 <= local.x <= x1 and y0 <= local.y <= y1):
            raise InputError(mission.path, key, f"({ob.x}, {ob.y}) is off the map")
        if not field.grid.is_free(np.array([local.x]), np.array([local.y]))[0]:
            raise InputError(
                mission.path, key, f"({ob.x}, {ob.y}) is inside a vine row or outside the field"
            )


# Margins (m) inside the inflated free space that the coverage path keeps, tried in turn: the
# smoothed trajectory cuts or overshoots corners by centimetres, and a path on the inflated
# boundary would take it out. The first margin whose trajectory stays inside is flown; where
# no margin leaves room for a path, the path on the boundary itself (0) is the last try.
PLANNING_MARGINS_M = (0.1, 0.2, 0.3, 0.0)
# A wider margin can close the corridors (at 2.5 m rows, 0.2 m does), and the ISOA then takes
# another orientation that covers far less: such a plan is not flown in the first one's place.
# Tolerated loss of the coverage fraction against the first margin's plan:
MARGIN_COVERAGE_LOSS = 0.01
_CHECK_BLOCK = 1_000_000  # trajectory samples checked at a time


def home_position(mission: Mission, field):
    """Home (local frame, m) from the mission's `home`, checked: on the map, in the free space
    the airframe's centre may take (inflated by vehicle.radius + safety_radius). None when the
    mission gives none."""
    if mission.home is None:
        return None
    home = np.array(mission.home, float) - field.frame_origin[:2]
    x0, x1, y0, y1 = field.grid.extent
    if not (x0 <= home[0] <= x1 and y0 <= home[1] <= y1):
        raise InputError(mission.path, "home", f"{list(mission.home)} is off the map")
    if not field.grid.is_free(home[:1], home[1:])[0]:
        raise InputError(
            mission.path, "home", f"{list(mission.home)} is inside a vine row or off the field"
        )
    if not field.inflated.is_free(home[:1], home[1:])[0]:
        raise InputError(
            mission.path,
            "home",
            f"{list(mission.home)} is nearer than vehicle.radius + safety_radius "
            f"({field.inflation_m:.3f} m) to a row or the field's edge",
        )
    for i, ob in enumerate(local_obstacles(mission, field)):
        if np.hypot(ob.x - home[0], ob.y - home[1]) < ob.radius + field.inflation_m:
            raise InputError(
                mission.path,
                "home",
                f"{list(mission.home)} is within vehicle.radius + safety_radius of obstacles[{i}]",
            )
    return home


def touchdown_height(field, xy, radius_m):
    """The centre's height (m) at rest on the pad at xy: the hull's sphere TOUCHDOWN_GAP_M
    over the ground's tangent plane."""
    x, y = float(xy[0]), float(xy[1])
    return float(
        field.terrain.height(x, y) + (radius_m + TOUCHDOWN_GAP_M) * field.terrain.tilt(x, y)
    )


def _sorties(mission, field, path, roomy, home):
    """The sorties and their way-points (a mission without endurance and home: the paper's one
    flight from the first corner, in mid-air)."""
    v, T = mission.cruise_speed_m_s, mission.waypoint_interval_s
    if not mission.sorties:
        wps = make_waypoints(path.vertices, field.terrain, mission.altitude_agl_m, v, T)
        one = Sortie(1, 0, path.n_main_segments - 1, path.vertices, list(path.kinds), 0.0)
        one.t_landing_s = one.flight_time_s = float(wps.t[-1])
        return [one], wps, None
    home = path.vertices[0] if home is None else home
    z_pad = touchdown_height(field, home, mission.vehicle.radius_m)
    climb = mission.altitude_agl_m + float(field.terrain.height(*home)) - z_pad
    if climb <= 0.0:
        raise InputError(
            mission.path,
            "altitude_agl",
            f"must be over the airframe's height at rest on the pad "
            f"({z_pad - float(field.terrain.height(*home)):.3f} m) to take off",
        )
    climb_s = piece_time(climb, v, T)
    usable = np.inf
    if mission.endurance_s is not None:
        usable = mission.endurance_s * (1.0 - mission.endurance_reserve)
    sorties, figures = plan_sorties(
        path, roomy, field.inflated, home, usable, climb_s, v, T, mission.path
    )
    wps = sortie_waypoints(
        sorties, field.terrain, z_pad, mission.altitude_agl_m, v, T, mission.battery_swap_s
    )
    return sorties, wps, figures


def _dense_check(reference, field, wps, t0, t1, rate_hz):
    """The trajectory sampled densely, in blocks (hours of flight in bounded memory): its
    first sample (t, x, y) outside the inflated free space (None when there is none), and its
    largest horizontal distance (m) from the way-points' polyline, each sample against its
    own piece (riccati.corridor_deviation)."""
    vertices = wps.position[wps.corner, :2]
    corner_count = np.cumsum(wps.corner) - 1
    n = int(np.ceil((t1 - t0) * rate_hz)) + 1
    worst = 0.0
    for a in range(0, n, _CHECK_BLOCK):
        t = np.minimum(t0 + np.arange(a, min(a + _CHECK_BLOCK, n)) / rate_hz, t1)
        p = reference.evaluate(t, slice(0, 2))
        outside = ~field.inflated.is_free(p[:, 0], p[:, 1])
        if outside.any():
            k = int(np.argmax(outside))
            return (t[k], p[k, 0], p[k, 1]), None
        k = np.clip(np.searchsorted(wps.t, t, side="right") - 1, 0, len(wps.t) - 2)
        piece = np.minimum(corner_count[k], len(vertices) - 2)
        worst = max(worst, corridor_deviation(p, vertices, piece)[0])
    return None, worst


def plan_mission(mission: Mission) -> Plan:
    field = load_field(mission)
    check_obstacles(mission, field)
    home = home_position(mission, field)
    tc = mission.trajectory
    S, Q, R = default_weights(tc.s_position, tc.s_velocity, tc.s_acceleration, tc.q, tc.r)
    # Dense checks at about a quarter cell between samples at 1.5 times the cruise speed.
    rate = float(np.clip(6.0 * mission.cruise_speed_m_s / field.grid.resolution, 10.0, 100.0))
    margins = list(PLANNING_MARGINS_M)
    first_coverage, narrowed = None, None
    while margins:
        margin = margins.pop(0)
        try:
            roomy = field.grid.inflated(field.inflation_m + margin)
            path = plan_coverage(field.grid, roomy, mission.swath_width_m)
        except NothingToCover as e:
            if not margins:
                raise InputError(
                    mission.map,
                    "image",
                    f"{e}, in the free space inflated by vehicle.radius + safety_radius "
                    f"({field.inflation_m:.3f} m): widen the corridors and headlands, or lower "
                    "the radii",
                ) from None
            margins = [0.0]  # a wider margin fits no better
            continue
        if first_coverage is None:
            first_coverage = path.coverage_fraction
        elif margin > 0.0 and path.coverage_fraction < first_coverage - MARGIN_COVERAGE_LOSS:
            narrowed = narrowed or (margin, path.coverage_fraction)
            continue
        sorties, wps, figures = _sorties(mission, field, path, roomy, home)
        x0 = np.zeros(TRAJECTORY_STATE.size)
        x0[TRAJECTORY_STATE.position] = wps.position[0]
        t_start = time.perf_counter()
        traj = solve_min_snap(wps.t, wps.Y, x0, S, Q, R)
        t_solve = time.perf_counter() - t_start
        reference = PiecewiseReference.from_trajectory(traj)
        exit_at, deviation = _dense_check(reference, field, wps, traj.t0, traj.t_final, rate)
        if exit_at is None:
            break
    else:  # a plan that would take the airframe into a row is not flown
        t, x, y = exit_at
        why = ""
        if narrowed:
            why = (
                f" (a {narrowed[0]:g} m margin inside it closes corridors: its path would cover "
                f"{narrowed[1]:.0%} of the field, against {first_coverage:.0%})"
            )
        raise InputError(
            mission.path,
            "trajectory",
            f"the planned trajectory leaves the free space inflated by vehicle.radius + "
            f"safety_radius ({field.inflation_m:.3f} m) at ({x:.2f}, {y:.2f}) m, "
            f"t = {t:.2f} s{why}: widen the corridors or lower the radii",
        )
    t = knot_sample_times(traj)
    D = traj.derivatives(t)
    return Plan(
        mission=mission,
        field=field,
        path=path,
        waypoints=wps,
        trajectory=traj,
        weights=(S, Q, R),
        x0=x0,
        reference=reference,
        samples_t=t,
        samples_X=D[:, : TRAJECTORY_STATE.size],
        samples_U=D[:, REFERENCE.snap],
        corridor_deviation_m=deviation,
        planning_margin_m=margin,
        trajectory_time_s=t_solve,
        sorties=sorties,
        sortie_figures=figures,
    )
