"""The offline half of the pipeline: mission -> terrain -> ISOA path -> way-points -> trajectory.

`plan_mission` runs the stages; `write_plan` writes the files of docs/contracts.md (`waypoints.csv`,
`trajectory.npz`, `plan.json`, `plan.png`) into a folder.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from drake_gnc.config import Mission
from drake_gnc.errors import InputError, NothingToCover, TooNarrow
from drake_gnc.planning.isoa import CoveragePath, plan_coverage
from drake_gnc.planning.riccati import (
    MinSnapTrajectory,
    corridor_deviation,
    default_weights,
    knot_sample_times,
    solve_min_snap,
)
from drake_gnc.planning.sorties import (
    TOUCHDOWN_GAP_M,
    TRANSIT_ROOMS_M,
    Sortie,
    piece_time,
    plan_sorties,
)
from drake_gnc.planning.trajectory import PiecewiseReference
from drake_gnc.planning.waypoints import Waypoints, make_waypoints, sortie_waypoints
from drake_gnc.signals import REFERENCE, TRAJECTORY_STATE
from drake_gnc.world.clearance import edge_tolerance_m
from drake_gnc.world.field import Field, load_field
from drake_gnc.world.grid import OccupancyGrid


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

    @property
    def barrier_m(self):
        """m the re-planner keeps the vehicle's centre from an obstacle's surface:
        vehicle.radius + safety_radius + replanner.clearance."""
        return self.field.inflation_m + self.mission.replanner.clearance_m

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
TRAJECTORY_TOLERANCE_M = 0.01  # the smoothed trajectory's straying from a straight piece
PLAN_HULL_MARGIN_M = 0.05  # a planned hull keeps this from every occupied cell's square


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


def _sorties(mission, field, path, margin, home):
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
    rooms = []
    for room_m in TRANSIT_ROOMS_M:
        room = field.clearance.inflated(field.inflation_m + margin + room_m)
        rooms.append(
            (room_m, OccupancyGrid(path.roomy.free & room.free, room.resolution, room.origin))
        )
    sorties, figures = plan_sorties(
        path, path.roomy, field.inflated, rooms, home, usable, climb_s, v, T, mission.path
    )
    wps = sortie_waypoints(
        sorties, field.terrain, z_pad, mission.altitude_agl_m, v, T, mission.battery_swap_s
    )
    return sorties, wps, figures


def _dense_check(reference, field, wps, t0, t1, rate_hz):
    """The trajectory sampled densely, in blocks (hours of flight in bounded memory): its
    first sample (t, x, y, clearance m) nearer the canopy than `plan_clearance_m` allows
    (None when there is none), and its largest horizontal distance (m) from the way-points'
    polyline, each sample against its own piece (riccati.corridor_deviation)."""
    vertices = wps.position[wps.corner, :2]
    corner_count = np.cumsum(wps.corner) - 1
    n = int(np.ceil((t1 - t0) * rate_hz)) + 1
    least = plan_clearance_m(field)
    worst = 0.0
    for a in range(0, n, _CHECK_BLOCK):
        t = np.minimum(t0 + np.arange(a, min(a + _CHECK_BLOCK, n)) / rate_hz, t1)
        p = reference.evaluate(t, slice(0, 2))
        unsure = np.flatnonzero(field.clearance.lower_bound(p) < least)  # the rest surely clear
        if len(unsure):
            c = field.clearance.at(p[unsure])
            if (c < least).any():
                q = int(np.argmax(c < least))
                k = unsure[q]
                return (t[k], p[k, 0], p[k, 1], c[q]), None
        k = np.clip(np.searchsorted(wps.t, t, side="right") - 1, 0, len(wps.t) - 2)
        piece = np.minimum(corner_count[k], len(vertices) - 2)
        worst = max(worst, corridor_deviation(p, vertices, piece)[0])
    return None, worst


def plan_clearance_m(field):
    """The least clearance (m) a planned trajectory's centre may have: vehicle.radius +
    safety_radius, less what the map's cells cannot tell (world.clearance.edge_tolerance_m)
    and the smoothed trajectory's straying from straight pieces (TRAJECTORY_TOLERANCE_M)."""
    return field.inflation_m - edge_tolerance_m(field.grid.resolution) - TRAJECTORY_TOLERANCE_M


def check_map_precision(mission: Mission, field):
    """A safety radius the map's cells can keep: the plan lets a trajectory's centre within
    edge_tolerance_m + TRAJECTORY_TOLERANCE_M of vehicle.radius + safety_radius of the
    canopy's discs, whose cells' squares reach (sqrt(2) - 1) / 2 of a cell further; the hull
    must still keep PLAN_HULL_MARGIN_M from every square."""
    res = field.grid.resolution
    spent = edge_tolerance_m(res) + TRAJECTORY_TOLERANCE_M + (math.sqrt(2.0) - 1.0) / 2.0 * res
    if mission.safety_radius_m < spent + PLAN_HULL_MARGIN_M:
        raise InputError(
            mission.path,
            "safety_radius",
            f"{mission.safety_radius_m:g} m is too small for the map's {res:g} m cells: they "
            f"place the canopy's edge to {spent:.3f} m, and the hull keeps "
            f"{PLAN_HULL_MARGIN_M:g} m more; give at least "
            f"{spent + PLAN_HULL_MARGIN_M:.3f} m, or a finer map",
        )


def plan_mission(mission: Mission) -> Plan:
    """The plan of `mission`: field, coverage path, way-points, trajectory, each checked;
    InputError (exit 2) for a plan that would not cover the flyable corridors, or would take
    the airframe nearer the canopy than its radii allow."""
    field = load_field(mission)
    check_obstacles(mission, field)
    check_map_precision(mission, field)
    home = home_position(mission, field)
    tc = mission.trajectory
    weights = default_weights(tc.s_position, tc.s_velocity, tc.s_acceleration, tc.q, tc.r)
    attempt = _first_flyable(mission, field, home, weights)
    check_coverage(mission, field, attempt.path)
    traj = attempt.trajectory
    t = knot_sample_times(traj)
    D = traj.derivatives(t)
    return Plan(
        mission=mission,
        field=field,
        path=attempt.path,
        waypoints=attempt.waypoints,
        trajectory=traj,
        weights=weights,
        x0=attempt.x0,
        reference=attempt.reference,
        samples_t=t,
        samples_X=D[:, : TRAJECTORY_STATE.size],
        samples_U=D[:, REFERENCE.snap],
        corridor_deviation_m=attempt.deviation,
        planning_margin_m=attempt.margin,
        trajectory_time_s=attempt.solve_s,
        sorties=attempt.sorties,
        sortie_figures=attempt.figures,
    )


@dataclass
class _Attempt:
    """One margin's plan: its path, sorties, way-points and trajectory, and where (if
    anywhere) the trajectory comes too near the canopy."""

    margin: float
    path: CoveragePath
    sorties: list
    waypoints: Waypoints
    figures: dict | None
    x0: np.ndarray
    trajectory: MinSnapTrajectory
    reference: PiecewiseReference
    solve_s: float
    exit_at: tuple | None
    deviation: float | None


def _attempt(mission, field, home, weights, margin, path):
    sorties, wps, figures = _sorties(mission, field, path, margin, home)
    x0 = np.zeros(TRAJECTORY_STATE.size)
    x0[TRAJECTORY_STATE.position] = wps.position[0]
    t_start = time.perf_counter()
    traj = solve_min_snap(wps.t, wps.Y, x0, *weights)
    solve_s = time.perf_counter() - t_start
    reference = PiecewiseReference.from_trajectory(traj)
    # Dense checks at about a quarter cell between samples at 1.5 times the cruise speed.
    rate = float(np.clip(6.0 * mission.cruise_speed_m_s / field.grid.resolution, 10.0, 100.0))
    exit_at, deviation = _dense_check(reference, field, wps, traj.t0, traj.t_final, rate)
    return _Attempt(margin, path, sorties, wps, figures, x0, traj, reference, solve_s, exit_at,
                    deviation)  # fmt: skip


def _first_flyable(mission, field, home, weights) -> _Attempt:
    """The plan at the first margin (PLANNING_MARGINS_M) whose trajectory keeps its clearance
    and whose path covers the flyable corridors to verdict.min_coverage (a margin too wide
    for a short headland leaves the corridors no way in); a wider margin taken only if it
    covers as well as the first (MARGIN_COVERAGE_LOSS). When none covers enough: the refusal
    of one that would, had its trajectory kept its clearance (its turns are too tight for
    the headland), else the one that covers most (check_coverage then refuses it, saying
    what it misses)."""
    first, attempt, best, tight = None, None, None, None
    for margin in PLANNING_MARGINS_M:
        try:
            path = plan_coverage(
                field.grid, field.clearance, mission.swath_width_m, field.inflation_m, margin
            )
        except TooNarrow as e:
            raise InputError(mission.path, "safety_radius", f"{e} {_width_keys(mission)}") from None
        except NothingToCover as e:
            raise InputError(
                mission.map or mission.field,
                "image" if mission.map else "(features)",
                f"{e}, in the free space inflated by vehicle.radius + safety_radius "
                f"({field.inflation_m:.3f} m): widen the corridors and headlands, or lower the "
                "radii",
            ) from None
        if first is None:
            first = path
        elif margin > 0.0 and (
            path.coverage_fraction < first.coverage_fraction - MARGIN_COVERAGE_LOSS
            or path.corridor_coverage_fraction < first.corridor_coverage_fraction - 1e-9
        ):
            continue
        attempt = _attempt(mission, field, home, weights, margin, path)
        covers = path.corridor_coverage_fraction >= mission.verdict.min_coverage
        if attempt.exit_at is not None:
            # A path that covers but whose turns leave no room says why (a short headland).
            tight = attempt if covers and tight is None else tight
            continue
        if covers:
            return attempt
        if best is None or path.corridor_coverage_fraction > best.path.corridor_coverage_fraction:
            best = attempt
    if best is not None and tight is None:
        return best
    raise InputError(mission.path, "trajectory", _too_near(field, tight or attempt))


def _too_near(field, attempt):
    """The refusal of a trajectory that comes too near the canopy: where, and why (the turn
    past a corridor's end when the headland is short)."""
    t, x, y, c = attempt.exit_at
    need = plan_clearance_m(field)
    where = ""
    for corridor in attempt.path.corridors:
        if not corridor.flyable:
            continue
        ends = corridor.samples[[0, -1]]
        near = np.hypot(*(ends - (x, y)).T)
        if near.min() < 2.0 * field.inflation_m + 1.0:
            where = (
                f" on the turn past corridor {corridor.index}'s end at "
                f"({ends[near.argmin()][0]:.2f}, {ends[near.argmin()][1]:.2f}) m: the headland "
                "there is too short for the turn"
            )
            break
    return (
        f"the planned trajectory comes within {c:.3f} m of the canopy at ({x:.2f}, {y:.2f}) m, "
        f"t = {t:.2f} s{where}; vehicle.radius + safety_radius ({field.inflation_m:.3f} m) "
        f"allows {need:.3f} m on these cells: widen the headlands or lower the radii"
    )


def check_coverage(mission: Mission, field, path):
    """The plan covers its flyable corridors to verdict.min_coverage, or is refused (exit 2)
    saying how much and which it misses (when no corridor fits at all, plan_coverage has said
    so: TooNarrow)."""
    corridors = path.corridors
    covered = path.corridor_coverage_fraction
    if covered < mission.verdict.min_coverage:
        missed = [c for c in corridors if c.flyable and c.planned_coverage < 0.999]
        raise InputError(
            mission.path,
            "verdict.min_coverage",
            f"the plan covers {covered:.1%} of the flyable corridors, under "
            f"{mission.verdict.min_coverage:.0%}: missed {corridor_list(missed)}"
            + ("; widen the headlands, or lower the radii" if any(c.note for c in missed) else ""),
        )


def _width_keys(mission):
    """The keys that set the width a corridor needs, with their values."""
    return (
        f"(2 x (vehicle.radius {mission.vehicle.radius_m:g} + safety_radius "
        f"{mission.safety_radius_m:g}) m)"
    )


def corridor_list(corridors, limit=6):
    """`corridor 3 (40% at (x, y))`, ... for a message, at most `limit` of them."""
    out = [
        f"corridor {c.index}{'' if c.part == 1 else f'.{c.part}'} ({c.planned_coverage:.0%} "
        f"covered, at ({c.narrowest[0]:.2f}, {c.narrowest[1]:.2f}) m"
        + (f": {c.note}" if c.note else "")
        + ")"
        for c in corridors[:limit]
    ]
    if len(corridors) > limit:
        out.append(f"and {len(corridors) - limit} more")
    return ", ".join(out)
