"""When is a flight a completed mission? The rules, checked while the flight runs.

A flight is never "completed" when (docs/verdict.md):
- the airframe, a sphere of `vehicle.radius` about the centre, touches a vine row, the field's
  edge (any occupied cell, taken as infinitely tall: the map is 2D and the plan never flies
  over a row), an obstacle or the ground;
- a rotor is asked for a thrust outside [0, `vehicle.rotor_max_thrust`] (the mixer then gave
  something up: the flight did not do what its controller asked);
- after the transient the tracking or the pointing error passes its limit (`verdict`);
- the state holds NaN, or the vehicle diverges from its reference;
- the re-planner gives up (`replanner_failure`, read by `Flight.run` at each chunk);
- a sortie flies longer than the battery's endurance (`battery_failure`);
- the flight ends away from the last way-point (or, when the path's end is out of reach,
  from where that begins: `held_end`) or before the mission's end, or has flown
  less of the flyable corridors than `verdict.min_coverage` (`mission_failure`, on the whole
  log).

Every rule, its threshold and its message is here, nowhere else. `Surroundings` measures the
hull's clearance (m, negative when it cuts into something); `FlightChecks` raises FlightError
on the first sample that breaks a rule, saying where.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from drake_gnc.errors import FlightError
from drake_gnc.signals import Mode
from drake_gnc.world.obstacles import obstacle_clearance_m

TRANSIENT_S = 5.0  # the window of the accuracy figures starts after the take-over transient
DIVERGENCE_M = 2.0  # a position error past this is a divergence, whatever the mission's limit
# Rotor demands within this of [0, rotor_max_thrust] are inside it (the mixer's round-off).
ROTOR_LIMIT_TOLERANCE_N = 1e-9
FINAL_WAYPOINT_TOLERANCE_M = 0.1  # a completed flight ends this near its last way-point
END_TIME_TOLERANCE_S = 0.01  # and no earlier than this before the trajectory's end
# A path whose end is out of reach (`held_end`) ends at most this short of where that begins:
# the re-planner stops at the barrier as sensed, a few centimetres wider than the true one.
HELD_END_SHORT_M = 0.3
_HELD_DT_S = 0.02  # the global path sampled this often for `held_end`
_NEAREST = 8  # occupied cells whose squares are measured exactly, nearest centres first
_BLOCK = 100_000  # points measured at a time


class Surroundings:
    """Distances from points to what the airframe must not touch: the occupied cells' squares
    and the map's edge (horizontally), the obstacles' cylinders, and the ground."""

    def __init__(self, field, cylinders, radius_m):
        self.grid, self.terrain = field.grid, field.terrain
        self.cylinders, self.radius_m = list(cylinders), float(radius_m)
        occ = ~self.grid.free
        # The nearest occupied square to a free point is one with a free 8-neighbour.
        near_free = ndimage.binary_dilation(self.grid.free, structure=np.ones((3, 3), bool))
        i, j = np.nonzero(occ & near_free)
        self._centres = np.column_stack(self.grid.cell_centres(i, j))
        self._tree = cKDTree(self._centres) if len(i) else None

    def to_rows(self, xy):
        """Horizontal distance (m) from each point (K, 2) to the nearest occupied cell's square
        or the map's edge (0 inside an occupied cell, negative outside the map)."""
        xy = np.atleast_2d(np.asarray(xy, float))
        x0, x1, y0, y1 = self.grid.extent
        d = np.minimum.reduce([xy[:, 0] - x0, x1 - xy[:, 0], xy[:, 1] - y0, y1 - xy[:, 1]])
        if self._tree is not None:
            k = min(_NEAREST, len(self._centres))
            _, idx = self._tree.query(xy, k=k)
            c = self._centres[np.asarray(idx).reshape(len(xy), k)]
            gap = np.maximum(np.abs(c - xy[:, None, :]) - 0.5 * self.grid.resolution, 0.0)
            d = np.minimum(d, np.hypot(gap[..., 0], gap[..., 1]).min(axis=1))
        return d

    def to_obstacles(self, p):
        """Distance (m) from each point (K, 3) to the nearest obstacle's surface (negative
        inside); +inf without obstacles."""
        p = np.atleast_2d(p)
        if not self.cylinders:
            return np.full(len(p), np.inf)
        return obstacle_clearance_m(self.cylinders, p)

    def to_ground(self, p):
        """Distance (m) from each point (K, 3) to the ground's local tangent plane."""
        p = np.atleast_2d(p)
        x, y = p[:, 0], p[:, 1]
        return (p[:, 2] - self.terrain.height(x, y)) / self.terrain.tilt(x, y)

    def hull_clearance(self, p):
        """Per point (K, 3): the hull's clearance (m) from each kind of surface (KINDS)."""
        if len(p) > _BLOCK:  # an hour's log: the nearest-cell arrays would take gigabytes
            parts = [self.hull_clearance(p[a : a + _BLOCK]) for a in range(0, len(p), _BLOCK)]
            return {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}
        p = np.asarray(p, float)
        r = self.radius_m
        return {
            "rows": self.to_rows(np.atleast_2d(p)[:, :2]) - r,
            "obstacles": self.to_obstacles(p) - r,
            "ground": self.to_ground(p) - r,
        }


KINDS = {
    "rows": "a vine row or the field's edge",
    "obstacles": "an obstacle",
    "ground": "the ground",
}


@dataclass(frozen=True)
class FlightChecks:
    """The rules a simulation checks as it runs (all on for `fly`; a test or the recovery
    sweep switches off what it studies). NaN and divergence are always checked."""

    divergence_m: float = DIVERGENCE_M
    surroundings: Surroundings | None = None
    ground_only: bool = False  # hull against the ground alone (the recovery sweep)
    mixer: np.ndarray | None = None  # (4, 4): rotor thrust demand = mixer @ (f, tau)
    rotor_max_thrust_n: float = np.inf
    max_position_error_m: float = np.inf
    max_pointing_error_deg: float = np.inf
    transient_s: float = TRANSIENT_S

    @classmethod
    def for_flight(cls, plan, mixer, surroundings):
        v = plan.mission.verdict
        return cls(
            surroundings=surroundings,
            mixer=mixer,
            rotor_max_thrust_n=plan.mission.vehicle.rotor_max_thrust_n,
            max_position_error_m=v.max_position_error_m,
            max_pointing_error_deg=v.max_pointing_error_deg,
        )

    def check_log(self, log):
        """`check` on rows of a flight log (diagram.collect_log's keys)."""
        command = np.column_stack([log["thrust"], log["torque"]])
        self.check(
            log["t"],
            log["position"],
            log["reference_position"],
            command,
            log["b2"],
            log["pointing_command"],
        )

    def check(self, t, position, reference, command, b2, pointing):
        """Raise FlightError at the first sample of this chunk that breaks a rule (the earliest
        of all rules; at one sample, the first rule listed). Arrays are (K, n) rows of the
        log: times, position, reference position, (f, tau), b2, b2d."""
        err = np.linalg.norm(position - reference, axis=1)
        # (mask over the samples, message for sample k), in the rules' order.
        broken = [
            (~np.all(np.isfinite(position), axis=1), lambda k: "NaN in the vehicle state"),
            (err > self.divergence_m, lambda k: f"diverged: position error {err[k]:.2f} m"),
            *self._rotor_rule(command),
            *self._contact_rules(position),
            *self._accuracy_rules(t, err, b2, pointing),
        ]
        firsts = [(int(np.argmax(mask)), i) for i, (mask, _) in enumerate(broken) if mask.any()]
        if firsts:
            k, i = min(firsts)
            error = FlightError(f"{broken[i][1](k)} at t = {t[k]:.3f} s")
            error.t_s = float(t[k])
            raise error

    def _rotor_rule(self, command):
        """No rotor asked for a thrust outside [0, rotor_max_thrust]."""
        if self.mixer is None:
            return []
        demand = command @ self.mixer.T
        top = self.rotor_max_thrust_n
        tol = ROTOR_LIMIT_TOLERANCE_N
        over = (demand < -tol) | (demand > top + tol)
        return [
            (
                over.any(axis=1),
                lambda k: (
                    f"rotor limit: rotor thrusts {np.array2string(demand[k], precision=2)} N "
                    f"asked for, each must be in [0, {top:g}] N"
                ),
            )
        ]

    def _contact_rules(self, position):
        """The airframe touches nothing: a rule per kind of surface (KINDS)."""
        if self.surroundings is None:
            return []
        rules = []
        for kind, clear in self.surroundings.hull_clearance(position).items():
            if self.ground_only and kind != "ground":
                continue
            rules.append(
                (
                    clear < 0.0,
                    lambda k, what=KINDS[kind], clear=clear: (
                        f"collision: the airframe touched {what} ({-clear[k]:.3f} m into it) "
                        f"at ({position[k, 0]:.2f}, {position[k, 1]:.2f}, "
                        f"{position[k, 2]:.2f}) m"
                    ),
                )
            )
        return rules

    def _accuracy_rules(self, t, err, b2, pointing):
        """After the transient: the tracking and pointing errors within their limits."""
        late = t > self.transient_s
        cosine = np.einsum("ij,ij->i", b2, pointing) / (
            np.linalg.norm(b2, axis=1) * np.linalg.norm(pointing, axis=1)
        )
        ang = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
        return [
            (
                late & (err > self.max_position_error_m),
                lambda k: (
                    f"tracking error {err[k]:.3f} m over the limit "
                    f"{self.max_position_error_m:g} m (verdict.max_position_error)"
                ),
            ),
            (
                late & (ang > self.max_pointing_error_deg),
                lambda k: (
                    f"pointing error {ang[k]:.1f} deg over the limit "
                    f"{self.max_pointing_error_deg:g} deg (verdict.max_pointing_error)"
                ),
            ),
        ]


def surroundings(plan):
    """What the airframe must keep clear of, for `plan` (verdict.Surroundings)."""
    m = plan.mission
    return Surroundings(plan.field, plan.obstacles(), m.vehicle.radius_m)


def _barrier_discs(plan, above_m):
    """The discs (K, 3: x, y, radius m) of the obstacles whose top plus the re-planner's
    barrier (vehicle.radius + safety_radius + replanner.clearance) comes over `above_m` above
    their ground, each its radius plus the barrier."""
    barrier = plan.barrier_m
    high = [c for c in plan.obstacles() if c.height + barrier > above_m]
    discs = [(c.x, c.y, c.radius + barrier) for c in high]
    return np.array(discs, float).reshape(-1, 3)


def _ceiling_agl_m(mission):
    """The highest the re-planner may take the vehicle over an obstacle's ground (m)."""
    return mission.altitude_agl_m + mission.replanner.max_climb_m


def _in_discs(points, discs):
    """Which points (K, >= 2) lie inside any of the discs."""
    inside = np.zeros(len(points), bool)
    for x, y, r in discs:
        inside |= np.hypot(points[:, 0] - x, points[:, 1] - y) < r
    return inside


def truly_blocked(plan):
    """Where no flight can take the airframe's centre, as a test of points (K, 2) -> bool:
    within the barrier of an obstacle too tall to fly over (its top plus the re-planner's
    barrier above the ceiling, altitude_agl + replanner.max_climb over its ground, and the
    barrier reaching the flight's height), or in a part of the free space those obstacles
    cut off from where the coverage path starts (a corridor's stretch between two such posts).
    The corridors' share there is not counted against a flight (verdict.min_coverage,
    docs/replanner.md [lost]). None when nothing is blocked."""
    m = plan.mission
    discs = _barrier_discs(plan, _ceiling_agl_m(m))
    if not len(discs):
        return None
    room = plan.field.clearance.inflated(plan.field.inflation_m)
    free = room.free.copy()
    for x, y, r in discs:  # the cells of each disc's bounding box whose centre it holds
        (i0, i1), (j0, j1) = room.to_cell(np.array([x - r, x + r]), np.array([y - r, y + r]))
        i0, j0 = max(int(i0), 0), max(int(j0), 0)
        i1, j1 = min(int(i1) + 1, free.shape[0]), min(int(j1) + 1, free.shape[1])
        if i0 < i1 and j0 < j1:
            cx, cy = room.cell_centres(np.arange(i0, i1)[:, None], np.arange(j0, j1)[None, :])
            free[i0:i1, j0:j1] &= np.hypot(cx - x, cy - y) >= r
    parts, _ = ndimage.label(free, structure=np.ones((3, 3), bool))
    start = plan.path.vertices[0]
    i, j = room.to_cell(start[0], start[1])
    main = parts[i, j]

    def part(points):
        pi, pj = room.to_cell(points[:, 0], points[:, 1])
        ok = (pi >= 0) & (pi < free.shape[0]) & (pj >= 0) & (pj < free.shape[1])
        label = np.zeros(len(points), int)
        label[ok] = parts[pi[ok], pj[ok]]
        return label

    def blocked(points):
        points = np.atleast_2d(np.asarray(points, float))
        inside = _in_discs(points, discs)
        if main == 0:
            return inside
        label = part(points)
        # Outside the discs on a cell whose centre one holds: the part it belongs to is the
        # cell's a diagonal further out from the nearest disc.
        edge = (label == 0) & ~inside
        if edge.any():
            q = points[edge]
            d = np.hypot(q[:, None, 0] - discs[:, 0], q[:, None, 1] - discs[:, 1])
            k = np.argmin(d - discs[:, 2], axis=1)
            out = (q - discs[k, :2]) / np.maximum(d[np.arange(len(q)), k], 1e-9)[:, None]
            label[edge] = part(q + out * room.resolution * np.sqrt(2.0))
        # A point on a cell the room does not hold (a corridor's edge) counts by its discs.
        return inside | ((label != main) & (label != 0))

    return blocked


def held_end(plan, cut_off=None):
    """Where the coverage path's final stretch out of reach begins, when its last way-point
    lies in it: within the barrier of an obstacle whose top comes within the barrier of the
    flight's height (the path flies its height there), or in a part of the free space cut off
    (`truly_blocked`). The last point of the global path before it (3,), or None when the
    last way-point is reachable. `cut_off`: `truly_blocked(plan)` when it is at hand."""
    discs = _barrier_discs(plan, plan.mission.altitude_agl_m)
    if not len(discs):
        return None
    ts = np.arange(0.0, plan.trajectory.t_final + _HELD_DT_S, _HELD_DT_S)
    p = plan.trajectory.derivatives(np.minimum(ts, plan.trajectory.t_final))[:, :3]
    held = _in_discs(p, discs)
    cut_off = truly_blocked(plan) if cut_off is None else cut_off
    if cut_off is not None:
        held |= cut_off(p[:, :2])
    if not held[-1]:
        return None
    free = np.flatnonzero(~held)
    return p[free[-1]] if len(free) else p[0]


def infeasible_by_construction(plan):
    """Why no flight can complete the mission as drawn (a campaign's draw, a user's posts), or
    None: the start within the barrier of an obstacle too tall to fly over. (What such posts
    cut off elsewhere is forgiven by the verdict's coverage and end rules: `truly_blocked`,
    `held_end`.)"""
    m = plan.mission
    above_m, barrier = _ceiling_agl_m(m), plan.barrier_m
    start = np.asarray(plan.path.vertices[0][:2], float)
    for k, c in enumerate(plan.obstacles()):  # the test of _barrier_discs, obstacle by obstacle
        r = c.radius + barrier
        if c.height + barrier > above_m and np.hypot(*(start - (c.x, c.y))) < r:
            at = plan.field.to_map(start)
            return (f"the start ({at[0]:.2f}, {at[1]:.2f}) is within obstacle {k}'s barrier "
                    f"({r:.2f} m round it), and it is too tall to fly over")  # fmt: skip
    return None


def replanner_failure(state):
    """The re-planner's giving up (its `PlannerState` blocked), as a FlightError to end the
    flight with; None while it flies on."""
    if state is not None and state.mode == Mode.BLOCKED:
        return FlightError(state.blocked_reason)
    return None


def battery_failure(sortie, flown_s, endurance_s):
    """A sortie that flew longer than the battery's endurance (s; None: no limit)."""
    if endurance_s is not None and flown_s > endurance_s:
        return (
            f"battery: sortie {sortie} flew {flown_s:.1f} s, more than the endurance "
            f"{endurance_s:g} s"
        )
    return None


def mission_failure(failure, closest, final_error_m, t_end_s, t_final_s, coverage=1.0,
                    min_coverage=0.0, missed="", held=False):  # fmt: skip
    """The verdict on the whole log: the first rule broken in flight (`failure`), else a
    contact the chunks' checks missed (`closest`: the airframe's least clearance (m), its
    time (s) and surface kind), an end away from the last way-point (m), or before the
    trajectory's end (s), or less of the flyable corridors flown (`coverage`, their share)
    than verdict.min_coverage (`missed`: which). `held`: the path's end is out of reach
    (`held_end`), `final_error_m` measured from where that begins, and the flight may end
    early. None: the mission is completed."""
    if failure is None and closest[0] < 0.0:  # the flight's checks should have said so
        failure = f"collision: the airframe touched {KINDS[closest[2]]} at t = {closest[1]:.3f} s"
    if held and failure is None and final_error_m >= FINAL_WAYPOINT_TOLERANCE_M + HELD_END_SHORT_M:
        failure = (
            f"ended {final_error_m:.3f} m from where the rest of the path is out of reach "
            f"(more than {FINAL_WAYPOINT_TOLERANCE_M + HELD_END_SHORT_M:g} m)"
        )
    if not held and failure is None and final_error_m >= FINAL_WAYPOINT_TOLERANCE_M:
        failure = f"ended {final_error_m:.3f} m from the last way-point"
    if not held and failure is None and t_end_s < t_final_s - END_TIME_TOLERANCE_S:
        failure = f"ended at t = {t_end_s:.2f} s, before the mission's end"
    if failure is None and coverage < min_coverage:
        failure = (
            f"coverage: the flight flew {coverage:.1%} of the flyable corridors, under "
            f"verdict.min_coverage ({min_coverage:.0%}): missed {missed}"
        )
    return failure


def evidence(mission, metrics) -> list:
    """The rules with the flight's figures, as the report shows them: (rule, limit, measured,
    held: True, False, or None when not measured). The verdict itself is `mission_failure`'s
    (metrics' `failure`); this sets each of its rules beside the flight's figure."""
    return [
        (
            rule,
            limit,
            "n/a" if value is None else fmt(value),
            None if value is None else bool(held(value)),
        )
        for rule, limit, value, fmt, held in _vehicle_rules(mission, metrics)
        + _mission_rules(mission, metrics)
    ]


def _vehicle_rules(mission, metrics):
    """(rule, limit, measured value, its format, whether it held) of contact, rotors,
    tracking and pointing."""
    v, top = mission.verdict, mission.vehicle.rotor_max_thrust_n
    return [
        (
            "no contact: the airframe's least clearance to rows, field edge, obstacles, ground",
            "> 0 m",
            metrics.get("min_airframe_clearance_m"),
            "{:.3f} m".format,
            lambda c: c > 0.0,
        ),
        (
            "every rotor's thrust demand within the rotors' range",
            f"[0, {top:g}] N",
            metrics.get("rotor_thrust_demand_range_n"),
            lambda r: f"[{r[0]:.2f}, {r[1]:.2f}] N",
            lambda r: r[0] >= -ROTOR_LIMIT_TOLERANCE_N and r[1] <= top + ROTOR_LIMIT_TOLERANCE_N,
        ),
        (
            f"tracking error after the {TRANSIENT_S:g} s transient (verdict.max_position_error)",
            f"<= {1e3 * v.max_position_error_m:g} mm",
            metrics.get("max_position_error_m"),
            lambda e: f"{1e3 * e:.2f} mm",
            lambda e: e <= v.max_position_error_m,
        ),
        (
            "pointing error after the transient (verdict.max_pointing_error)",
            f"<= {v.max_pointing_error_deg:g} deg",
            metrics.get("max_pointing_error_deg"),
            "{:.2f} deg".format,
            lambda p: p <= v.max_pointing_error_deg,
        ),
    ]


def _mission_rules(mission, metrics):
    """The same of coverage, the end of the flight and the battery."""
    # A flight that ended where the rest of its path is out of reach is judged from there
    # (held_end), not from the last way-point: its figure is not this one.
    held_end = bool(metrics.get("coverage_lost")) and metrics.get("failure") is None
    rules = [
        (
            "flyable corridors flown (verdict.min_coverage)",
            f">= {mission.verdict.min_coverage:.0%}",
            metrics.get("corridor_coverage_fraction"),
            "{:.1%}".format,
            lambda c: c >= mission.verdict.min_coverage,
        ),
        (
            "the flight ends at its last way-point"
            + (
                " (this one ended where the rest is out of reach: coverage_lost)"
                if held_end
                else ""
            ),
            f"< {FINAL_WAYPOINT_TOLERANCE_M:g} m",
            None if held_end else metrics.get("final_waypoint_error_m"),
            "{:.3f} m".format,
            lambda f: f < FINAL_WAYPOINT_TOLERANCE_M,
        ),
    ]
    if mission.endurance_s is not None and metrics.get("sorties"):
        rules.append(
            (
                "every sortie within the battery's endurance",
                f"<= {mission.endurance_s:g} s",
                max(s["flight_time_s"] for s in metrics["sorties"]),
                "{:.1f} s".format,
                lambda s: s <= mission.endurance_s,
            )
        )
    return rules
