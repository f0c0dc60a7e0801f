"""Online re-planning around unmapped obstacles: the improved APF (paper Sec. 2.3.3, Eqs.
14-19) as a Drake system between the reference source and the controller. Our reasons where
the paper is silent or misprinted are in docs/replanner.md (cited as [name]).

How the particle of the paper becomes a reference the quadrotor can fly:
- a *carrot* point moves through the improved potential field toward the target (the next
  corner of the global path), at most at `max_speed` (Eqs. 14-19: attraction k_att (P_g - P),
  repulsion F_rep1 away from the obstacle's nearest point and F_rep2 toward the target);
- the reference is the carrot passed through a linear filter (s + w)^-5 realised as the chain
  position..snap driven by crackle. Its impulse response is positive with unit area, so the
  reference's speed never exceeds the carrot's, and |a| <= 0.39 w max_speed: w is chosen from
  `max_accel`, which makes both limits hold by construction; position to snap are continuous;
- the collinear local minimum is escaped by tilting the repulsion toward an escape axis
  chosen when the obstacle is sensed [escape]: up when the obstacle is low enough to fly
  over, else sideways toward the side of the corridor with room; the corridor's sides (the
  inflated vine rows) repel too, so the detour stays between the rows. An obstacle neither
  low enough nor with room beside it blocks the corridor: the reference stops and the flight
  ends with a report;
- at the target the chain merges onto the global trajectory, shifted in time by the detour's
  delay: its error from it decays by the filter's own dynamics, and once they agree to 1e-9
  in every derivative the reference hands back to it: no jump.

The parts: the field (`cylinder_distance`, `apf_velocity`), the chain filter (`ChainFilter`),
the episode's plan (`plan_episode`), and the mode machine: a pure `step(setup, state, sensed,
t) -> state` on an immutable `PlannerState`, with `reference_at` giving the reference a state
plays. What it senses (`Sensed`: the obstacles it knows of and the distances to them) comes
from the paper's ideal `RangeSensor` or from perception.Perception's lidar estimates. The
Drake systems are thin wrappers: `Replanner` keeps its `PlannerState` (with its world
model, the obstacles sensed so far) in the Context.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from drake_gnc.planning.detour import (
    SETTLE_M,
    DetourMap,
    along,
    blocking_discs,
    disc_clearance,
    find_route,
    piece_is_clear,
    reachable,
    route_least_m,
)
from drake_gnc.planning.isoa import segment_is_free
from drake_gnc.planning.trajectory import PiecewiseReference, polynomial_values
from drake_gnc.signals import REFERENCE, REPLANNER_STATUS, Mode
from drake_gnc.world.obstacles import (
    UNSEEN_TOP_HEIGHT_M,
    Obstacle,
    cylinder_distance,
    surface_distances,
)


class Way(enum.Enum):
    """How an episode passes its obstacle."""

    OVER = "over"
    BESIDE = "beside"
    ROUTE = "route"  # a searched detour's goals, one at a time [search]


_TANGENT = 2.0  # weight of the tangent in a "beside" episode's repulsion
_MAX_EPISODE_S = 60.0
_ROOM_MARGIN_M = 0.1  # m from the inflated free space's edge where the carrot slides along it
_AT_CEILING_M = 1e-6  # m under the ceiling where the carrot counts as at it
_MERGE_TOL = 0.01  # m and m/s from rest at the corner before merging
_AHEAD_DT_S = 0.05  # s between the samples of the global path the re-planner looks along
# an avoidance still going after this is reported, not waited for
_ACCEL_BOUND = 4**4 * math.exp(-4.0) / 12.0  # int |h'| = 2 max h for (s + w)^-5, over w


@dataclass(frozen=True)
class Episode:
    """What the re-planner decided when an obstacle was sensed: to avoid it (AVOIDING, over or
    beside it) or that it blocks the corridor (BLOCKED, with the reason)."""

    mode: Mode  # AVOIDING or BLOCKED
    way: Way | None  # None when blocked
    escape: tuple  # unit escape axis (map frame)
    walls: tuple  # ((point, inward normal), ...) of the corridor's sides, horizontal
    barrier: float  # m kept from obstacle surfaces: vehicle.radius + safety_radius + clearance
    wall_reach: float = 0.5  # m: the corridor's sides repel within this of them
    reason: str = ""
    sense: float = 1.0  # +1: round the obstacle counter-clockwise seen from above
    ceiling: float = math.inf  # m (local frame, as the carrot's z): no higher over an obstacle


def _improved_repulsion(rho, grad, p, target, d_o, k_rep, n):
    """Eqs. 18-19 ([k-rep], [directions]): F_rep1 along grad (away from the obstacle), F_rep2 toward
    the target; zero beyond d_o. rho must be > 0.

    The distance correction rho_g^n uses rho_g capped at d_o: near the target it vanishes as
    the paper's does (the target stays the global minimum), but the target here is the next
    corner, up to a corridor's length away, and an uncapped (20 m)^2 would make the
    repulsion a hundred times the attraction and stall the carrot against the corridor."""
    if rho >= d_o:
        return (0.0, 0.0, 0.0)
    g = (target[0] - p[0], target[1] - p[1], target[2] - p[2])
    rg = math.sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2)
    rc = min(rg, d_o)
    a = 1.0 / rho - 1.0 / d_o
    f1 = k_rep * a * rc**n / (rho * rho)
    f2 = 0.5 * n * k_rep * a * a * rc ** (n - 1) / rg if rg > 1e-12 else 0.0
    return (f1 * grad[0] + f2 * g[0], f1 * grad[1] + f2 * g[1], f1 * grad[2] + f2 * g[2])


def _wall_repulsion(rho, normal, d_w, k_rep):
    """The corridor's sides: a conventional repulsion, k_rep (1/rho - 1/d_w) / rho^2."""
    if rho >= d_w:
        return (0.0, 0.0, 0.0)
    f = k_rep * (1.0 / rho - 1.0 / d_w) / (rho * rho)
    return (f * normal[0], f * normal[1], 0.0)


def apf_velocity(p, target, obstacles, episode: Episode, cfg):
    """The carrot's velocity: the improved APF force (Eqs. 14-19), its repulsion tilted toward
    the escape axis [escape], the corridor's sides repelling, capped at max_speed.

    Distances are measured to a barrier `episode.barrier` outside each obstacle's surface
    (the airframe's radius, the safety radius and the re-planner's clearance), so the field
    keeps the carrot at least that far from it."""
    k_att, k_rep, n, d_o = cfg.k_att, cfg.k_rep, cfg.n, cfg.d_o_m
    F = [k_att * (target[i] - p[i]) for i in range(3)]  # Eq. 15
    beside = episode.way is Way.BESIDE
    e = episode.escape
    for c in obstacles:
        rho, grad = cylinder_distance(p, c, infinite=beside)
        rho = max(rho - episode.barrier, 1e-3)
        if rho >= d_o:
            continue
        if beside:
            # Circulate: tilt the repulsion toward the tangent on the escape side, so an
            # obstacle dead ahead steers the carrot round it instead of holding it back.
            # The sense is fixed per episode: where the repulsion points along the escape
            # axis, the tangent points forward.
            sense = episode.sense
            t = (-sense * grad[1], sense * grad[0])
            tilted = (grad[0] + _TANGENT * t[0], grad[1] + _TANGENT * t[1], 0.0)
        elif p[2] >= c.top + episode.barrier:
            # Over the barrier's top no level motion can enter it: the repulsion only lifts
            # (under the ceiling), and nothing holds the carrot back from passing over.
            tilted = (0.0, 0.0, 1.0)
        else:
            tilted = (grad[0] + e[0], grad[1] + e[1], grad[2] + e[2])
        k = 1.0 / math.sqrt(tilted[0] ** 2 + tilted[1] ** 2 + tilted[2] ** 2)
        f = _improved_repulsion(
            rho, (tilted[0] * k, tilted[1] * k, tilted[2] * k), p, target, d_o, k_rep, n
        )
        F = [F[i] + f[i] for i in range(3)]
    for point, normal in episode.walls:
        rho = (p[0] - point[0]) * normal[0] + (p[1] - point[1]) * normal[1]
        rho = max(rho, 1e-3)
        f = _wall_repulsion(rho, normal, episode.wall_reach, k_rep)
        F = [F[i] + f[i] for i in range(3)]
    if F[2] > 0.0 and p[2] >= episode.ceiling - _AT_CEILING_M:
        F[2] = 0.0  # at the ceiling the lift goes, before the speed cap takes its share
    speed = math.sqrt(F[0] ** 2 + F[1] ** 2 + F[2] ** 2)
    if speed > cfg.max_speed_m_s:
        F = [f * cfg.max_speed_m_s / speed for f in F]
    return F


class ChainFilter:
    """The reference as the carrot filtered by w^5 / (s + w)^5, one segment of `length` s at a
    time: per axis the chain z = (p, v, a, j, s) driven by a carrot moving at constant
    velocity over the segment, exactly, as the polynomial in local time the reference source
    plays (its Taylor series, summed to round-off).

    A chain state `x` is 15 numbers, (p, v, a, j, s) of the three axes interleaved by
    derivative, as the reference's layout."""

    def __init__(self, max_speed, max_accel, length):
        self.w = w = max_accel / (_ACCEL_BOUND * max_speed)
        self.length = length
        k = [w**5, 5 * w**4, 10 * w**3, 10 * w**2, 5 * w]  # (s + w)^5
        # Autonomous per axis: (p, v, a, j, s, carrot, carrot's velocity).
        M = np.zeros((7, 7))
        M[:4, 1:5] = np.eye(4)
        M[4, :5] = [-ki for ki in k]
        M[4, 5] = k[0]
        M[5, 6] = 1.0
        exact = expm(M * length)[:5]
        for n in range(8, 41):
            # Position's Taylor coefficients a_m = (M^m z)_0 / m!, and the rows of its first
            # four derivatives: R[d, m] maps z to the coefficient of tau^m in derivative d.
            pos = np.array([np.linalg.matrix_power(M, m)[0] / math.factorial(m) for m in range(n)])
            R = np.zeros((5, n, 7))
            for d in range(5):
                for m in range(n - d):
                    R[d, m] = pos[m + d] * (math.factorial(m + d) / math.factorial(m))
            end = np.einsum("dmk,m->dk", R, length ** np.arange(n))
            if np.abs(end - exact).max() <= 1e-13 * max(1.0, np.abs(exact).max()):
                break
        else:
            raise ValueError(f"chain filter: w = {w:.3g} rad/s too fast for {length} s segments")
        self._R, self._end, self._n = R.reshape(5 * n, 7), end, n

    def carrot_for(self, x):
        """Where the carrot starts for the chain at state x: p + (5/w) v, the place of a
        carrot that had moved at the reference's velocity, which the filter lags by 5/w. (A
        carrot matching x's acceleration too would need a past speed above the limit.)"""
        k = 5.0 / self.w
        return [x[ax] + k * x[3 + ax] for ax in range(3)]

    def segment(self, x, carrot=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0)):
        """The chain over one segment from state x, the carrot moving from `carrot` at
        `velocity` (both zero: the free response, how an error decays). Returns the 15
        rows' coefficients in local time (15, n) and the state at the segment's end (15)."""
        Z = np.array([*x, *carrot, *velocity]).reshape(7, 3)
        coeffs = (self._R @ Z).reshape(5, self._n, 3).transpose(0, 2, 1).reshape(15, self._n)
        return coeffs, (self._end @ Z).reshape(15)


def corridor_walls(field, point, direction, span=3.0, step=0.05):
    """The corridor's sides around `point` across `direction` (horizontal unit): the inflated
    free space's extent along the normal each way. Returns (w_minus, w_plus, normal)."""
    n = (-direction[1], direction[0])
    s = np.arange(step, span + step, step)
    out = []
    for sign in (-1.0, 1.0):
        x = point[0] + sign * n[0] * s
        y = point[1] + sign * n[1] * s
        free = field.inflated.is_free(x, y)
        k = int(np.argmin(free)) if not free.all() else len(s)
        out.append(s[k - 1] if k > 0 else 0.0)
    return out[0], out[1], n


def plan_episode(field, obstacle: Obstacle, ref_p, direction, ceiling, cfg, barrier) -> Episode:
    """Choose how to pass the sensed obstacle: over it (when its top plus the barrier is
    under the ceiling), beside it (when the corridor, inflated already by the airframe's and
    the safety radius, leaves `barrier` beside it), or report it blocking."""
    c = (obstacle.x, obstacle.y)
    # The corridor's centre line through the reference, at the obstacle's along-track place.
    along = (c[0] - ref_p[0]) * direction[0] + (c[1] - ref_p[1]) * direction[1]
    foot = (ref_p[0] + along * direction[0], ref_p[1] + along * direction[1])
    w_minus, w_plus, n = corridor_walls(field, foot, direction)
    walls = (
        ((foot[0] - w_minus * n[0], foot[1] - w_minus * n[1]), (n[0], n[1])),
        ((foot[0] + w_plus * n[0], foot[1] + w_plus * n[1]), (-n[0], -n[1])),
    )
    # The sides repel only near themselves: in a corridor inflated thin, walls reaching past
    # its middle would push from both sides at once, and their stiff balance would take the
    # carrot's speed budget.
    reach = min(cfg.wall_influence_m, 0.5 * min(w_minus, w_plus))
    if reach <= 0.0:
        reach = cfg.wall_influence_m
    if obstacle.top + barrier <= ceiling:
        return Episode(
            Mode.AVOIDING, Way.OVER, (0.0, 0.0, 1.0), walls, barrier, reach, ceiling=ceiling
        )
    s_c = (c[0] - foot[0]) * n[0] + (c[1] - foot[1]) * n[1]  # obstacle's lateral offset
    room_plus = w_plus - (s_c + obstacle.radius)
    room_minus = (s_c - obstacle.radius) + w_minus
    room, sign = max((room_plus, 1.0), (room_minus, -1.0))
    # The inflated walls already keep the airframe clear of the rows; from the obstacle the
    # centre must keep the barrier, with 5 cm to move in.
    if room >= barrier + 0.05:
        e = (sign * n[0], sign * n[1])
        sense = 1.0 if (-e[1] * direction[0] + e[0] * direction[1]) >= 0 else -1.0  # (z x e).d
        return Episode(
            Mode.AVOIDING, Way.BESIDE, (e[0], e[1], 0.0), walls, barrier, reach, sense=sense
        )
    if obstacle.height >= UNSEEN_TOP_HEIGHT_M:
        over = "its top unseen (the lidar's highest beam still hits it): not flown over"
    else:
        over = (
            f"too tall to fly over (top {obstacle.top:.2f} m + barrier {barrier:.2f} m"
            f" > ceiling {ceiling:.2f} m)"
        )
    return Episode(
        Mode.BLOCKED,
        None,
        (0.0, 0.0, 0.0),
        walls,
        barrier,
        reach,
        f"{over}, and no room beside it ({max(room, 0.0):.2f} m left in the corridor,"
        f" {barrier + 0.05:.2f} m needed)",
    )


@dataclass(frozen=True)
class Room:
    """The inflated free space (where the vehicle's centre may go) as a signed distance
    field: > 0 inside, m to its edge; < 0 outside [room]."""

    signed_m: np.ndarray  # (rows, cols) at the grid's cell centres
    normal: np.ndarray  # (rows, cols, 2) unit gradient of signed_m: inward
    origin: np.ndarray
    resolution: float

    @classmethod
    def build(cls, inflated):
        from scipy import ndimage

        res = inflated.resolution
        free = np.pad(inflated.free, 1, constant_values=False)  # the map's edge is a wall
        signed = ndimage.distance_transform_edt(free) - ndimage.distance_transform_edt(~free)
        signed = signed[1:-1, 1:-1] * res
        gy, gx = np.gradient(signed)
        norm = np.hypot(gx, gy)
        norm[norm == 0.0] = 1.0
        return cls(signed, np.stack([gx / norm, gy / norm], axis=-1), inflated.origin.copy(), res)

    def at(self, p):
        """(signed distance m, inward unit normal) at the cell holding point p."""
        h, w = self.signed_m.shape
        j = min(max(int((p[0] - self.origin[0]) // self.resolution), 0), w - 1)
        i = min(max(int((p[1] - self.origin[1]) // self.resolution), 0), h - 1)
        return float(self.signed_m[i, j]), self.normal[i, j]

    def confine(self, p, v, margin):
        """The carrot's velocity v at p with what would take it out of the room removed once
        it is within `margin` of the edge, and a way back in from outside: the field's
        walls are local to the corridor, and past a corridor's end (a headland, the field's
        edge) nothing else holds the carrot in."""
        d, n = self.at(p)
        if d >= margin:
            return v
        out = v[0] * n[0] + v[1] * n[1]
        vx, vy = v[0], v[1]
        if out < 0.0:
            vx, vy = vx - out * n[0], vy - out * n[1]
        if d < 0.0:
            speed = math.hypot(v[0], v[1])
            vx, vy = vx + speed * n[0], vy + speed * n[1]
        return (vx, vy, v[2])


def under_ceiling(p, v, episode: Episode, dt):
    """The carrot's velocity v at p, its climb cut so that dt later it is no higher than the
    episode's ceiling (altitude_agl + replanner.max_climb over the obstacle's ground): the
    escape axis of a flight over an obstacle points up, and the repulsion would otherwise
    lift the carrot past the mission's altitude limit while the obstacle is near."""
    room = (episode.ceiling - p[2]) / dt
    return v if v[2] <= room else (v[0], v[1], max(room, 0.0))


def run_particle(start, target, obstacles, episode, cfg, dt=0.002, t_max=60.0):
    """The paper's particle test: the carrot alone moved by the field from start to target.
    Returns the (K, 3) path."""
    p = list(map(float, start))
    path = [tuple(p)]
    for _ in range(int(t_max / dt)):
        v = under_ceiling(p, apf_velocity(p, target, obstacles, episode, cfg), episode, dt)
        p = [p[i] + dt * v[i] for i in range(3)]
        path.append(tuple(p))
        if math.dist(p, target) < 1e-3:
            break
    return np.array(path)


@dataclass(frozen=True)
class Sensed:
    """What the re-planner is given at an update: the obstacles it knows of (Obstacle, local
    frame, standing on the ground; a list that only grows, in a fixed order) and the distance
    from the vehicle to each one's surface (m). The paper's model hands it the true ones
    (`RangeSensor`); the realistic one, perception.Perception's estimates."""

    obstacles: tuple
    ranges: tuple


@dataclass(frozen=True)
class ReplannerSetup:
    """What the re-planner knows before the flight (fixed for a diagram, shared by its
    simulations): the field, the global reference and its corners, the flight's height, its
    configuration and its period. The obstacles it learns in flight (`Sensed`)."""

    field: object  # terrain.Field: the corridors (inflated) and the rows' sight lines
    cfg: object  # config.ReplannerConfig
    global_reference: PiecewiseReference
    corner_times: np.ndarray  # s: the global trajectory's corners, where episodes aim
    altitude_agl_m: float  # a detour over an obstacle flies at most max_climb above this
    barrier: float  # m kept from obstacle surfaces: vehicle.radius + safety_radius + clearance
    chain: ChainFilter  # over one period
    period_s: float  # s between updates
    ahead: tuple  # the global path sampled every _AHEAD_DT_S: (times, positions, arc length)
    room: Room  # the inflated free space the carrot is kept in
    detour: DetourMap | None = None  # the search's grid (replanner.detour: search)

    @classmethod
    def build(cls, field, trajectory, corner_times, altitude_agl_m, barrier, cfg, period_s):
        """From the field, the global trajectory (riccati.MinSnapTrajectory) and its corners'
        times, the flight's height above the ground (m) and the barrier (m)."""
        ts = np.arange(0.0, trajectory.t_final + _AHEAD_DT_S, _AHEAD_DT_S)
        p = trajectory.derivatives(ts)[:, :3]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        return cls(
            field,
            cfg,
            PiecewiseReference.from_trajectory(trajectory),
            np.asarray(corner_times, float),
            float(altitude_agl_m),
            float(barrier),
            ChainFilter(cfg.max_speed_m_s, cfg.max_accel_m_s2, period_s),
            float(period_s),
            (ts, p, s),
            Room.build(field.inflated),
            DetourMap.build(field, route_least_m(field)) if cfg.detour == "search" else None,
        )


_ZERO_CHAIN = (0.0,) * REFERENCE.size


@dataclass(frozen=True)
class PlannerState:
    """The re-planner's state between two updates (immutable: `step` returns a new one).

    While AVOIDING, BLOCKED or MERGING it plays one segment from `segment_start` to the next
    update: `coeffs` (15, n) in local time, the chain itself or (MERGING) its error from the
    delayed global trajectory; `chain_end` and `carrot_end` are where the next segment
    starts."""

    mode: Mode = Mode.IDLE
    obstacles: tuple = ()  # Obstacle: the ones sensed so far (`Sensed`), as last sensed
    armed: tuple = ()  # per obstacle: may it still start or join an episode
    shift_s: float = 0.0  # the detours' delay of the global trajectory
    obstacle: int = -1  # of the last episode
    episodes: int = 0
    episode_start_s: float = 0.0
    episode: Episode | None = None
    in_corridor: tuple = ()  # the obstacles the episode's field repels from
    target: tuple = (0.0, 0.0, 0.0)  # the corner the episode aims at (m)
    target_time_s: float = 0.0  # its time on the global trajectory
    segment_start_s: float = 0.0
    coeffs: np.ndarray | None = None
    chain_end: tuple = _ZERO_CHAIN
    carrot_end: tuple = (0.0, 0.0, 0.0)
    blocked_reason: str = ""
    # The search's (replanner.detour: search) [search]:
    goals: tuple = ()  # the goals after `target`, each (x, y, z) m; the last one a corner
    settle: bool = False  # the target is left only once the reference has come to it
    best: tuple = (math.inf, 0.0)  # the carrot's least distance to the target (m) and when
    stalls: int = 0  # the running episode's searches for want of progress
    threats: int = 0  # and for obstacles sensed since on its route
    over_tried: bool = False  # the running episode has planned a route over the obstacle
    route_obstacles: tuple = ()  # the obstacles the goals were planned round
    look_until_s: float = -1.0  # holding at the ceiling to see an obstacle's top till then
    ends: bool = False  # the goals end the flight: nothing of the path after them is reachable
    resume: bool = False  # the goals end before the next blocked stretch: search again there
    from_t_s: float = 0.0  # global time from which the path ahead is searched for a rejoin
    carrot_t_s: float = -1.0  # the global time of the carrot's place on the path (-1: off it)
    lost_from: int = 0  # the running episode's first entry of `lost`
    lost: tuple = ()  # LostStretch: the coverage path's stretches left out
    notes: tuple = ()  # DetourNote: what each episode did

    def __deepcopy__(self, memo):
        return self  # immutable: a cloned Context may share it

    def status(self):
        """The status port's values (signals.REPLANNER_STATUS)."""
        out = np.zeros(REPLANNER_STATUS.size)
        out[REPLANNER_STATUS.mode] = self.mode
        out[REPLANNER_STATUS.obstacle] = self.obstacle
        out[REPLANNER_STATUS.time_shift_s] = self.shift_s
        out[REPLANNER_STATUS.episodes] = self.episodes
        out[REPLANNER_STATUS.episode_start_s] = self.episode_start_s
        return out


def initial_state(setup: ReplannerSetup) -> PlannerState:
    return PlannerState()


def reference_at(setup: ReplannerSetup, s: PlannerState, t):
    """The reference (signals.REFERENCE) that state s plays at time t."""
    if s.mode == Mode.IDLE:
        return setup.global_reference.values(t)
    if s.mode == Mode.RESUMED:
        return setup.global_reference.values(t - s.shift_s)
    value = polynomial_values(s.coeffs, t - s.segment_start_s)
    if s.mode == Mode.MERGING:
        value = value + setup.global_reference.values(t - s.shift_s)
    return value


def step(setup: ReplannerSetup, s: PlannerState, sensed: Sensed, t) -> PlannerState:
    """One update at time t, with what is sensed then (`Sensed`): take in the obstacles as
    now sensed (a new one armed), start or join an episode for an obstacle in the way, then
    plan the segment the state plays until the next update."""
    if sensed.obstacles != s.obstacles:
        grown = len(sensed.obstacles) - len(s.armed)
        s = dataclasses.replace(
            s, obstacles=tuple(sensed.obstacles), armed=s.armed + (True,) * grown
        )
    s = _watch(setup, s, list(sensed.ranges), t)
    if setup.detour is not None and s.mode == Mode.AVOIDING:
        s = _monitor(setup, s, t)
    if s.mode in (Mode.AVOIDING, Mode.BLOCKED, Mode.MERGING, Mode.ENDED):
        s = _next_segment(setup, s, t)
    return s


def _watch(setup, s, ranges, t):
    """Start (or join) an episode for an obstacle sensed in sight.

    While avoiding, every obstacle sensed in sight joins the episode's field. At any other
    time (watching, merging, resumed) an obstacle sensed in sight starts an episode when it
    stands within the barrier of the path ahead: the global trajectory (delayed by the
    detours) over the next 2 d_det of its length. So no obstacle that is in range and in the
    way is ever ignored: not after a merge, not on the leg after a corner, not the one an
    episode has just passed (only the running episode's own obstacles are disarmed)."""
    n, d_det = len(s.obstacles), setup.cfg.d_det_m
    armed = list(s.armed) if s.mode == Mode.AVOIDING else [True] * n
    hits = [i for i in range(n) if armed[i] and ranges[i] <= d_det]
    if hits and s.mode not in (Mode.AVOIDING, Mode.BLOCKED, Mode.ENDED):
        ahead = _path_ahead(setup, t - s.shift_s, 2.0 * d_det)
        hits = [i for i in hits if _threatens(setup, s.obstacles[i], ahead)]
    if hits:  # one behind a vine row, in the next corridor, is no threat
        now = reference_at(setup, s, t)
        hits = [i for i in hits if _in_sight(setup, now[0:2], s.obstacles[i])]
    if s.mode == Mode.AVOIDING:  # a second obstacle joins the running episode
        joined = [*s.in_corridor, *(i for i in hits if i not in s.in_corridor)]
        for i in hits:
            armed[i] = False
        return dataclasses.replace(s, armed=tuple(armed), in_corridor=tuple(joined))
    if tuple(armed) != s.armed:
        s = dataclasses.replace(s, armed=tuple(armed))
    if hits and s.mode not in (Mode.BLOCKED, Mode.ENDED):
        i = min(hits, key=lambda k: ranges[k])
        return _start(setup, s, i, now, t)
    return s


def _start(setup, s, i, chain, t):
    """A new episode for obstacle i sensed at t, the chain starting at `chain` (the reference
    playing then)."""
    armed = list(s.armed)
    armed[i] = False
    corners = setup.corner_times
    k = min(int(np.searchsorted(corners, t - s.shift_s + 1e-6)), len(corners) - 1)
    # Where the global trajectory is at that corner (at rest [corners]).
    target = tuple(setup.global_reference.values(corners[k])[0:3].tolist())
    p = chain[0:3].tolist()
    obstacles = s.obstacles
    c = obstacles[i]
    in_corridor = tuple(
        j for j in range(len(armed)) if j == i or _in_sight(setup, p[0:2], obstacles[j])
    )
    episode = _episode(setup, c, p, target, [(j, obstacles[j]) for j in in_corridor])
    search = setup.detour is not None and episode.mode == Mode.BLOCKED
    if episode.mode == Mode.BLOCKED and not search:
        reason = (
            f"obstacle {i} at ({c.x:.2f}, {c.y:.2f}) m blocks the corridor: "
            f"{episode.reason}; sensed at t = {t:.2f} s with the vehicle at "
            f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m"
        )
        carrot = tuple(p)  # stop: the chain brakes onto here
    else:
        reason, carrot = "", _carrot_outside(setup, chain, [obstacles[j] for j in in_corridor])
    new = dataclasses.replace(
        s,
        mode=Mode.AVOIDING if search else episode.mode,
        armed=tuple(armed),
        obstacle=i,
        episodes=s.episodes + 1,
        episode_start_s=t,
        episode=episode,
        in_corridor=in_corridor,
        target=target,
        target_time_s=float(corners[k]),
        chain_end=tuple(chain.tolist()),
        carrot_end=carrot,
        blocked_reason=reason,
    )
    if setup.detour is None:
        return new
    carrot, carrot_t = _carrot_on_path(setup, chain, t - s.shift_s, s.obstacles)
    new = dataclasses.replace(
        new, goals=(), settle=False, best=(math.inf, t), stalls=0, threats=0, over_tried=False,
        look_until_s=-1.0,
        from_t_s=t - s.shift_s, route_obstacles=(), carrot_end=carrot, carrot_t_s=carrot_t,
        lost_from=len(s.lost),
    )  # fmt: skip
    if search:
        return _take_over(setup, new, t, episode.reason)
    return new


def _episode(setup, c, p, target, in_corridor):
    """The paper's episode (Sec. 2.3.3) round obstacle `c` from p toward the target corner;
    blocked at once when the corner lies within the barrier of an obstacle in sight
    (`in_corridor`: (index, obstacle) pairs)."""
    # The corridor runs toward the target corner (the velocity turns at corners).
    h = math.hypot(target[0] - p[0], target[1] - p[1])
    d = ((target[0] - p[0]) / h, (target[1] - p[1]) / h) if h > 1e-6 else (1.0, 0.0)
    ceiling = c.base + setup.altitude_agl_m + setup.cfg.max_climb_m
    episode = plan_episode(setup.field, c, p, d, ceiling, setup.cfg, setup.barrier)
    holding = [j for j, ob in in_corridor if cylinder_distance(target, ob)[0] < setup.barrier]
    if episode.mode != Mode.BLOCKED and holding:
        # The corner the detour must reach lies within an obstacle's barrier: the carrot
        # would stall short of it [room]. Say so now, not after the episode's 60 s.
        episode = dataclasses.replace(
            episode,
            mode=Mode.BLOCKED,
            way=None,
            reason=f"the corner at ({target[0]:.2f}, {target[1]:.2f}) m it must reach lies "
            f"within {setup.barrier:.2f} m of obstacle {holding[0]}",
        )
    return episode


def _carrot_outside(setup, chain, obstacles):
    """Where the carrot starts: `ChainFilter.carrot_for` (ahead of the reference by the
    filter's lag), pulled back toward the reference as far as keeps it outside the barrier
    of the episode's obstacles. Sensed late, the lag's place can lie within the barrier or
    beyond the obstacle, and the chain would follow the carrot into it; pulled back, the
    chain brakes while the field moves the carrot round."""
    p, ahead = np.asarray(chain[0:3]), np.asarray(setup.chain.carrot_for(chain))
    for k in np.linspace(1.0, 0.0, 21):
        q = p + k * (ahead - p)
        if all(cylinder_distance(q, c)[0] >= setup.barrier for c in obstacles):
            return tuple(q.tolist())
    return tuple(p.tolist())


def _next_segment(setup, s, t):
    """The segment from t to the next update, from where the last one ended."""
    mode, shift, reason, z, carrot = _mode_now(setup, s, t)
    if mode == Mode.MERGING and np.abs(z).max() < 1e-9:
        # Merged, with no jump: from here on the delayed global trajectory.
        return dataclasses.replace(
            s, mode=Mode.RESUMED, shift_s=shift, coeffs=None, chain_end=_ZERO_CHAIN
        )
    if mode == Mode.MERGING:
        # Onto the delayed global trajectory: the chain's error from it decays by the
        # filter's own dynamics.
        coeffs, end = setup.chain.segment(z)
    else:
        v = _carrot_velocity(setup, s, mode, carrot)
        coeffs, end = setup.chain.segment(z, carrot, v)
        carrot = tuple(carrot[i] + setup.period_s * v[i] for i in range(3))
    coeffs.setflags(write=False)
    return dataclasses.replace(
        s,
        mode=mode,
        shift_s=shift,
        segment_start_s=t,
        coeffs=coeffs,
        chain_end=tuple(end.tolist()),
        carrot_end=carrot,
        blocked_reason=reason,
    )


def _mode_now(setup, s, t):
    """(mode, time shift, blocked reason, chain state z, carrot) at t: merging once the chain
    rests at the corner, blocked when an episode without a detour search runs too long."""
    g = setup.global_reference
    mode, shift, reason = s.mode, s.shift_s, s.blocked_reason
    z, carrot, target = np.array(s.chain_end), s.carrot_end, s.target
    if (
        mode == Mode.AVOIDING
        and not s.goals
        and not s.resume
        and s.look_until_s < 0.0
        and math.dist(carrot, target) < 1e-3
        and math.dist(z[0:3], target) < _MERGE_TOL
        and np.linalg.norm(z[3:6]) < _MERGE_TOL
    ):
        # The chain has come (nearly) to rest at the corner, where the global trajectory
        # stops too: merge from there, so the error to take out is small. From here the chain
        # is kept as its error from the delayed global trajectory. At the end of a route
        # that `ends`, the flight ends here instead.
        if s.ends:
            mode = Mode.ENDED
        else:
            mode, shift = Mode.MERGING, t - s.target_time_s
            z = z - g.values(s.target_time_s)
    if (
        mode in (Mode.AVOIDING, Mode.MERGING)
        and setup.detour is None
        and t - s.episode_start_s > _MAX_EPISODE_S
    ):
        if mode == Mode.MERGING:  # back to the chain itself
            z = z + g.values(t - shift)
        mode, carrot = Mode.BLOCKED, tuple(z[0:3].tolist())  # a minimum the escape didn't break
        reason = (
            f"the re-planner did not reach the corner at ({target[0]:.2f}, {target[1]:.2f}) m"
            f" within {_MAX_EPISODE_S:.0f} s of sensing obstacle {s.obstacle}: stuck near"
            f" ({z[0]:.2f}, {z[1]:.2f}) m"
        )
    return mode, shift, reason, z, carrot


def _carrot_velocity(setup, s, mode, carrot):
    """The carrot's velocity: along the route, the APF's (Eqs. 14-19) confined to the room,
    or at rest."""
    if mode == Mode.AVOIDING and s.episode.way is Way.ROUTE:
        return _route_velocity(carrot, s.target, setup)
    if mode == Mode.AVOIDING:
        known = [s.obstacles[k] for k in s.in_corridor]
        v = apf_velocity(carrot, s.target, known, s.episode, setup.cfg)
        v = under_ceiling(carrot, v, s.episode, setup.period_s)
        return setup.room.confine(carrot, v, _ROOM_MARGIN_M)
    return (0.0, 0.0, 0.0)


def _path_ahead(setup, t_global, length):
    """Samples (K, 3) of the global path from global time t_global over `length` m."""
    ts, p, s = setup.ahead
    k0 = min(int(np.searchsorted(ts, t_global)), len(ts) - 1)
    k1 = int(np.searchsorted(s, s[k0] + length, "right"))
    return p[k0 : max(k1, k0 + 1)]


def _threatens(setup, c: Obstacle, path):
    """Whether the path (K, 3) passes within the barrier of obstacle c."""
    return float(surface_distances(path, c).min()) < setup.barrier


def _in_sight(setup, xy, c: Obstacle):
    """Whether the straight line from xy to c's surface crosses no row."""
    d = math.hypot(c.x - xy[0], c.y - xy[1])
    if d <= c.radius:
        return True
    k = 1.0 - c.radius / d  # up to the obstacle's surface
    end = (xy[0] + k * (c.x - xy[0]), xy[1] + k * (c.y - xy[1]))
    return segment_is_free(setup.field.grid, xy, end)


# The search above the APF (replanner.detour: search) [search].

_MAX_REPLANS = 6  # an episode's searches for want of progress before the flight ends
_MAX_THREATS = 30  # and for obstacles sensed since on the route (perception's estimates move)
_THREAT_M = 0.02  # a route's piece this far inside a disc is threatened (it holds SETTLE_M)
_PROGRESS_M = 0.05  # the carrot is progressing while it comes this much nearer its target
_REJOIN_MARGIN_M = 0.05  # the path rejoined this far outside the discs
_SETTLE_SPEED_M_S = 0.05  # the reference is at rest at a goal below this
_SPLIT_M = 0.5  # m of path at least between a rejoin and the next blocked stretch to fly it
_REJOIN_TRIES = 3  # corners moved past, one at a time, when no route reaches the rejoin


@dataclass(frozen=True)
class LostStretch:
    """A stretch of the coverage path left out: from `start` to `end` (x, y m, the local
    frame), `length_m` along the path, because of obstacle `obstacle` (the re-planner's
    index; `at`: its x, y, radius, height as sensed, m) and `reason`."""

    start: tuple
    end: tuple
    length_m: float
    obstacle: int
    at: tuple
    reason: str


@dataclass(frozen=True)
class DetourNote:
    """What an episode's search did at `t_s` about obstacle `obstacle`: `action` (look,
    over, route, blocked) and a sentence of detail."""

    t_s: float
    obstacle: int
    action: str
    detail: str


def _carrot_on_path(setup, chain, t_global, obstacles):
    """Where the carrot starts under the search: on the coverage path ahead of the
    reference by the filter's lag (as `ChainFilter.carrot_for`, along the path), but not past
    the next corner nor into a barrier. Returns ((x, y, z), its global time)."""
    ts, P, S = setup.ahead
    k0 = min(int(np.searchsorted(ts, t_global)), len(ts) - 1)
    k = int(np.searchsorted(setup.corner_times, t_global + 1e-6))
    kc = len(ts) - 1 if k >= len(setup.corner_times) else int(
        np.searchsorted(ts, setup.corner_times[k]))  # fmt: skip
    kc = min(max(kc, k0), len(ts) - 1)
    discs, _ = blocking_discs(obstacles, setup.barrier, setup.altitude_agl_m)
    inside = np.flatnonzero(disc_clearance(P[k0 : kc + 1, :2], discs) < _REJOIN_MARGIN_M)
    limit = kc if not len(inside) else max(k0 + int(inside[0]) - 1, k0)
    lag = 5.0 / setup.chain.w * math.sqrt(chain[3] ** 2 + chain[4] ** 2 + chain[5] ** 2)
    kk = min(max(int(np.searchsorted(S, S[k0] + lag)), k0), limit)
    return tuple(P[kk].tolist()), float(ts[kk])


def _path_stops(setup, s, a):
    """The coverage path's corners between the carrot's place on it and sample a (the
    blocked stretch's start), and the sample before a: the route follows the path there."""
    ts, P, _ = setup.ahead
    if a < 1:
        return []
    stops = []
    if s.carrot_t_s >= 0.0:
        stops = [
            _corner(setup, q)[:2]
            for q in range(len(setup.corner_times))
            if s.carrot_t_s < setup.corner_times[q] < ts[a - 1]
        ]
    return [*(np.asarray(q) for q in stops), P[a - 1, :2]]


def _rest_here(s):
    """The first goal of a route planned off the path (a re-plan): the carrot's own place,
    where the reference comes to rest before the route turns. On the path, ahead of the
    reference, the carrot goes on at once (the reference lies between the two)."""
    return [] if s.carrot_t_s >= 0.0 else [(*s.carrot_end, -1.0)]


def _route_episode(setup):
    """The episode of a searched route's legs: no walls, no repulsion tilted (the route
    keeps the barriers), the carrot straight at each goal."""
    return Episode(Mode.AVOIDING, Way.ROUTE, (0.0, 0.0, 0.0), (), setup.barrier)


def _route_velocity(carrot, target, setup):
    """The carrot's velocity on a route's leg: at max_speed straight at the target, landing
    on it at the update it reaches it."""
    d = [target[k] - carrot[k] for k in range(3)]
    length = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    step = setup.cfg.max_speed_m_s * setup.period_s
    if length <= step:
        return tuple(dk / setup.period_s for dk in d)
    return tuple(dk * setup.cfg.max_speed_m_s / length for dk in d)


def _take_over(setup, s, t, why):
    """The APF cannot pass obstacle `s.obstacle` (`why`): look at its top if it is unseen,
    fly over it to where the coverage path is clear if its top and the ceiling allow, else
    search a route round or back."""
    i = s.obstacle
    c = s.obstacles[i]
    p = s.carrot_end
    ceiling = c.base + setup.altitude_agl_m + setup.cfg.max_climb_m
    unseen = c.height >= UNSEEN_TOP_HEIGHT_M
    if unseen and s.look_until_s == -1.0 and setup.cfg.look_s > 0.0 and ceiling - p[2] > 0.2:
        climb_s = (ceiling - p[2]) / setup.cfg.max_speed_m_s
        return _note(
            dataclasses.replace(
                s,
                episode=_route_episode(setup),
                target=(p[0], p[1], ceiling),
                goals=(),
                settle=True,
                look_until_s=t + climb_s + setup.cfg.look_s,
                best=(math.inf, t),
            ),
            t, "look", f"climbing to {ceiling:.2f} m to see its top ({why})",
        )  # fmt: skip
    # Over it once an episode: also when the paper's APF stalled climbing over it (its
    # repulsion holds the carrot back at the ceiling), the planned route over is tried first.
    if not unseen and c.top + setup.barrier <= ceiling and not s.over_tried and s.threats == 0:
        return _over(setup, s, t, why)
    return _search(setup, s, t, why)


def _over(setup, s, t, why):
    """Over the obstacle along the coverage path itself: up before its barrier, along the
    path at the height that clears its top by the barrier, down where the path is clear of
    every barrier again, then to the corner after. When a barrier it cannot fly over covers
    that stretch too, or the height is over the ceiling: the search."""
    discs, owners = blocking_discs(s.obstacles, setup.barrier, setup.altitude_agl_m)
    joined = _rejoin(setup, discs, s.from_t_s)
    if joined is None or joined[1] is None or joined[0] < 1:
        return _search(setup, s, t, why)
    a, b, k = joined
    ts, P, S = setup.ahead
    crossed = [
        s.obstacles[j]
        for (x, y, r), j in zip(discs, owners, strict=True)
        if (np.hypot(P[a - 1 : b + 1, 0] - x, P[a - 1 : b + 1, 1] - y) < r).any()
    ]
    z = max(c.top for c in crossed) + setup.barrier + SETTLE_M + _REJOIN_MARGIN_M
    ceiling = min(c.base for c in crossed) + setup.altitude_agl_m + setup.cfg.max_climb_m
    if z > ceiling or any(c.height >= UNSEEN_TOP_HEIGHT_M for c in crossed):
        return _search(setup, s, t, why)
    inside = [q for q in range(len(setup.corner_times)) if ts[a] < setup.corner_times[q] < ts[b]]
    up = [P[a - 1, :2], *(_corner(setup, q)[:2] for q in inside), P[b, :2]]
    if s.carrot_t_s >= 0.0:  # on the path: along it to before the barrier, then up
        stops = _path_stops(setup, s, a)[:-1]
        goals = [*(_goal(setup, q) for q in stops), (*P[a - 1].tolist(), -1.0)]
    else:
        # Off the path (the APF stalled near the obstacle, outside its barrier): straight up
        # where it is, which keeps it outside, then on at the height that clears the top.
        c = s.carrot_end
        goals = [(*c, -1.0), (c[0], c[1], max(z, c[2]), -1.0)]
        up = up[1:] if math.dist(c[:2], P[a - 1, :2]) > math.dist(c[:2], P[b, :2]) else up
    goals += [(float(x), float(y), max(z, float(P[a - 1, 2])), -1.0) for x, y in up]
    goals.append((*P[b].tolist(), float(ts[b])))
    s = _flying(setup, s, t, goals, k, over_tried=True)
    detail = f"over it at {z:.2f} m along the path to ({P[b][0]:.2f}, {P[b][1]:.2f}) m ({why})"
    return _note(s, t, "over", detail)


def _flying(setup, s, t, goals, k=None, **changes):
    """The state that flies `goals` (each x, y, z m and its global time, -1 off the path) a
    goal at a time on a route's legs, then, k given, to corner k of the path, where it
    merges; `changes`: more of the state's fields."""
    if k is not None:
        corner = _corner(setup, k)
        if math.dist(goals[-1][:3], corner[:3]) > 1e-6:
            goals = [*goals, corner]
        changes.setdefault("target_time_s", float(setup.corner_times[k]))
    changes.setdefault("ends", False)
    changes.setdefault("resume", False)
    return dataclasses.replace(
        s,
        mode=Mode.AVOIDING,
        episode=_route_episode(setup),
        target=tuple(goals[0][:3]),
        goals=tuple(goals[1:]),
        settle=True,
        best=(math.inf, t),
        route_obstacles=s.obstacles,
        blocked_reason="",
        **changes,
    )


def _corner(setup, k):
    """Corner k of the global path as a goal (x, y, z, its global time)."""
    t_k = float(setup.corner_times[k])
    return (*setup.global_reference.values(t_k)[0:3].tolist(), t_k)


def _rejoin(setup, discs, from_t_s, after_t_s=None, reach=None, split=False):
    """Where the coverage path, followed from global time `from_t_s`, is clear of `discs`
    again: (a, b, k) sample indices of setup.ahead (a: the first inside a disc, b: the first
    clear again, at least _REJOIN_MARGIN_M outside, with none inside from there to the
    corner after it) and that corner's index; None when nothing ahead is inside one; b None
    when the path stays blocked to its end. `after_t_s`: b taken no sooner (a corner moved
    past when no route reaches the first rejoin); `reach`: b only where it is true (a mask
    of the samples from `from_t_s`: the route's part of the free space); `split`: b may have
    another blocked stretch before that corner, _SPLIT_M or more after it (the path flown
    up to that one, then searched again: `_next_inside`)."""
    ts, P, _ = setup.ahead
    corners = setup.corner_times
    k0 = min(int(np.searchsorted(ts, from_t_s)), len(ts) - 1)
    d = disc_clearance(P[k0:, :2], discs)
    inside = np.flatnonzero(d < 0.0)
    if not len(inside):
        return None
    a = int(inside[0]) + k0
    b = a if after_t_s is None else max(a, int(np.searchsorted(ts, after_t_s)))
    ok = d >= _REJOIN_MARGIN_M
    if reach is not None:
        ok &= reach
    while True:
        clear = np.flatnonzero(ok[b - k0 :])
        if not len(clear):
            return a, None, None
        b += int(clear[0])
        k = int(np.searchsorted(corners, ts[b] - 1e-9))
        if k >= len(corners):
            return a, None, None
        kb = min(int(np.searchsorted(ts, corners[k])), len(ts) - 1)
        later = np.flatnonzero(d[b - k0 : kb - k0 + 1] < 0.0)
        if not len(later):
            return a, b, k
        if split and setup.ahead[2][b + int(later[0])] - setup.ahead[2][b] >= _SPLIT_M:
            return a, b, k
        b += int(later[-1]) + 1


def _next_inside(setup, discs, b, k):
    """The first sample after b, up to corner k, inside a disc; None when there is none."""
    ts, P, _ = setup.ahead
    kb = min(int(np.searchsorted(ts, setup.corner_times[k])), len(ts) - 1)
    inside = np.flatnonzero(disc_clearance(P[b : kb + 1, :2], discs) < 0.0)
    return b + int(inside[0]) if len(inside) else None


def _goal(setup, xy, t_global=-1.0):
    """A route's point as a goal at the flight's height over the ground there."""
    z = float(setup.field.terrain.height(xy[0], xy[1])) + setup.altitude_agl_m
    return (float(xy[0]), float(xy[1]), z, t_global)


def _search(setup, s, t, why):
    """A route from the carrot to where the coverage path is clear again (`_rejoin`), by
    the search (planning.detour): first along the path up to the blocked stretch, then round
    or back; a corner at a time further when none reaches. Its goals replace the APF's
    target, the stretch it leaves out is recorded; with none, the flight ends (BLOCKED)."""
    i = s.obstacle
    c = s.obstacles[i]
    p = np.asarray(s.carrot_end, float)
    discs, owners = blocking_discs(s.obstacles, setup.barrier, setup.altitude_agl_m)
    s, p = _out_of_discs(setup, s, p, discs)
    s, p = _into_room(setup, s, p, discs)
    ts, P, S = setup.ahead
    k0 = min(int(np.searchsorted(ts, s.from_t_s)), len(ts) - 1)
    reach = reachable(setup.detour, discs, p[:2], P[k0:, :2])
    after = None
    for _ in range(_REJOIN_TRIES):
        joined = _rejoin(setup, discs, s.from_t_s, after, reach, split=True)
        if joined is None:  # stuck with nothing on the path blocked: the target as it is
            k = int(np.searchsorted(setup.corner_times, s.target_time_s - 1e-9))
            joined = (None, None, min(k, len(setup.corner_times) - 1))
            end, stops = np.asarray(s.target[:2]), []
        else:
            a, b, k = joined
            if b is None:
                raised = _raised(setup, s, t, why, p, discs, owners)
                if raised is not None:
                    return raised
                return _end_short(setup, s, t, why, p, a, discs, owners)
            if after is None:  # over a low post, a stretch a route round would leave out
                raised = _raised(setup, s, t, why, p, discs, owners, before=b)
                if raised is not None:
                    return raised
            end = P[b, :2]
            stops = _path_stops(setup, s, a)
        route = _route_via(setup, p[:2], stops, end, discs)
        if route is not None:
            return _follow(setup, s, t, why, route, joined, discs, owners)
        if joined[0] is None or joined[2] is None:
            break
        after = float(setup.corner_times[joined[2]]) + _AHEAD_DT_S
    raised = _raised(setup, s, t, why, p, discs, owners)
    if raised is not None:
        return raised
    reason = (
        f"obstacle {i} at ({c.x:.2f}, {c.y:.2f}) m blocks the way ({why}), and no route "
        f"round it or back reaches the rest of the coverage path, which it cuts off; the "
        f"vehicle at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m at t = {t:.2f} s"
    )
    s = dataclasses.replace(
        s, mode=Mode.BLOCKED, carrot_end=tuple(p.tolist()), blocked_reason=reason
    )
    return _note(s, t, "blocked", reason)


def _over_height(setup, obstacles):
    """The height (m) that clears the tops of `obstacles` by the barrier (and the settling's
    and the rejoin's room), or None when it is over the ceiling or a top is unseen."""
    if any(c.height >= UNSEEN_TOP_HEIGHT_M for c in obstacles):
        return None
    z = max(c.top for c in obstacles) + setup.barrier + SETTLE_M + _REJOIN_MARGIN_M
    ceiling = min(c.base for c in obstacles) + setup.altitude_agl_m + setup.cfg.max_climb_m
    return z if z <= ceiling else None


def _raised(setup, s, t, why, p, discs, owners, before=None):
    """A route at height past the obstacles it can fly over, when none at the flight's
    height reaches the rest of the coverage path (two posts that close the field between
    them, one of them low): searched round only the ones it cannot fly over, flown at the
    height that clears the tops of those it crosses (up at the carrot, down at the rejoin,
    both outside every barrier). `before`: only if it joins the path before that sample
    (sooner than a route at the flight's height does). None when there is no such route
    [search]."""
    low = [q for q, k in enumerate(owners) if _over_height(setup, [s.obstacles[k]]) is not None]
    if not low:
        return None
    high = np.setdiff1d(np.arange(len(owners)), low)
    ts, P, _ = setup.ahead
    k0 = min(int(np.searchsorted(ts, s.from_t_s)), len(ts) - 1)
    reach = reachable(setup.detour, discs[high], p[:2], P[k0:, :2])
    joined = _rejoin(setup, discs, s.from_t_s, None, reach, split=True)
    if joined is None or joined[1] is None or (before is not None and joined[1] >= before):
        return None
    a, b, k = joined
    stops = _path_stops(setup, s, a)[:-1]
    route = _route_via(setup, p[:2], stops, P[b, :2], discs[high])
    if route is None:
        return None
    pts = np.concatenate([along(u, v) for u, v in zip(route[:-1], route[1:], strict=True)])
    crossed = [owners[q] for q in low if (disc_clearance(pts, discs[[q]]) < 0.0).any()]
    z = _over_height(setup, [s.obstacles[j] for j in crossed]) if crossed else p[2]
    if z is None:
        return None
    s = _follow(setup, s, t, why, route, joined, discs, owners)
    up = float(max(z, p[2]))
    goals = [(*s.target, -1.0), *s.goals]
    down = max(q for q, g in enumerate(goals) if math.dist(g[:2], P[b, :2]) < 1e-9)
    goals = [
        (*s.carrot_end[:2], up, -1.0),
        *((g[0], g[1], max(g[2], up), -1.0) for g in goals[:down]),
        (*P[b, :2].tolist(), up, -1.0),
        *goals[down:],
    ]
    s = dataclasses.replace(s, target=tuple(goals[0][:3]), goals=tuple(goals[1:]))
    over = ", ".join(str(j) for j in crossed)
    return _note(s, t, "over", f"the route at {up:.2f} m over obstacle(s) {over} ({why})")


def _end_short(setup, s, t, why, p, a, discs, owners):
    """Nothing of the coverage path from sample a on is reachable: fly along it to the sample
    before a (or stay at the carrot when no route reaches that), record the rest as left out,
    and end the flight there (Mode.ENDED once the reference is at rest) [end]."""
    ts, P, S = setup.ahead
    first = max(a - 1, 0)
    stops = _path_stops(setup, s, a)
    route = _route_via(setup, p[:2], stops[:-1], stops[-1], discs) if stops else None
    goals = _rest_here(s)
    if route is None:
        goals = [(*p.tolist(), -1.0)]
    else:
        if math.dist(route[0], s.carrot_end[:2]) > 1e-6:  # backed out of a disc first
            goals.append(_goal(setup, route[0]))
        goals += [_goal(setup, q) for q in route[1:-1]]
        goals.append((*P[first].tolist(), float(ts[first])))
    near = int(np.argmin(np.hypot(discs[:, 0] - P[a, 0], discs[:, 1] - P[a, 1]) - discs[:, 2]))
    c = s.obstacles[int(owners[near])]
    reason = f"{why}; no route round it or back reaches the rest of the coverage path"
    lost = s.lost[: s.lost_from] + (
        LostStretch(
            tuple(P[first, :2].tolist()),
            tuple(P[-1, :2].tolist()),
            float(S[-1] - S[first]),
            int(owners[near]),
            _where(c),
            reason,
        ),
    )
    s = _flying(setup, s, t, goals, lost=lost, ends=True)
    x, y = goals[-1][:2]
    detail = (
        f"the rest of the coverage path ({lost[-1].length_m:.2f} m) is out of reach past "
        f"obstacle {int(owners[near])} at ({c.x:.2f}, {c.y:.2f}) m: the flight ends at "
        f"({x:.2f}, {y:.2f}) m ({reason})"
    )
    return _note(s, t, "end", detail)


def _out_of_discs(setup, s, p, discs):
    """Where a search starts when the carrot stands inside a disc (an obstacle's estimate
    grew round it, or it was sensed late): the carrot's place moved straight away from the
    disc's centre to just outside every disc, if that piece keeps the canopy's clearance,
    the reference first brought to rest there. Returns (state, start)."""
    if not len(discs) or disc_clearance(p[None, :2], discs)[0] >= 0.0:
        return s, p
    k = int(np.argmin(np.hypot(discs[:, 0] - p[0], discs[:, 1] - p[1]) - discs[:, 2]))
    away = p[:2] - discs[k, :2]
    away = away / max(float(np.linalg.norm(away)), 1e-9)
    for step in np.arange(0.05, 2.0, 0.05):
        q = p[:2] + away * step
        if disc_clearance(q[None], discs)[0] >= _REJOIN_MARGIN_M:
            if piece_is_clear(setup.detour, np.zeros((0, 3)), p[:2], q):
                return dataclasses.replace(s, carrot_t_s=-1.0), np.array([*q, p[2]])
            break
    return s, p


def _into_room(setup, s, p, discs):
    """Where a search starts when the carrot stands nearer the canopy or the field's edge
    than a route keeps (the APF's room is the inflated free space, a route keeps a few
    centimetres more: a carrot slid along the room's edge can be between the two, where no
    piece of a route may start): the nearest place, 2 cm steps out to a metre, that keeps a
    route's clearance and lies outside the discs, reached by a straight piece that comes no
    nearer the canopy than the carrot is, the reference first brought to rest there.
    Returns (state, start)."""
    dmap = setup.detour
    here = float(dmap.clearance.at(p[None, :2])[0])
    if here >= dmap.least_m:
        return s, p
    angles = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
    ring = np.column_stack([np.cos(angles), np.sin(angles)])
    for step in np.arange(0.02, 1.0 + 1e-9, 0.02):
        qs = p[:2] + step * ring
        room = dmap.clearance.at(qs)
        fits = (room >= dmap.least_m) & (disc_clearance(qs, discs) >= _REJOIN_MARGIN_M)
        for q in qs[fits][np.argsort(-room[fits], kind="stable")]:
            pts = along(p[:2], q)
            if (dmap.clearance.at(pts) >= here - 1e-3).all() and (
                disc_clearance(pts, discs) >= 0.0
            ).all():
                return dataclasses.replace(s, carrot_t_s=-1.0), np.array([*q, p[2]])
    return s, p


def _route_via(setup, start, stops, end, discs):
    """The route from start through `stops` (reached by a clear straight piece, else by a
    searched one: the path before a blocked stretch seen from its far side is flown from
    its own end, not left out unsaid; a stop no route reaches is skipped) to end, or None."""
    pts = [np.asarray(start, float)]
    for q in stops:
        if math.dist(pts[-1], q) <= setup.cfg.reach_m:
            continue
        if piece_is_clear(setup.detour, discs, pts[-1], q):
            pts.append(np.asarray(q, float))
            continue
        leg = find_route(setup.detour, pts[-1], q, discs)
        if leg is not None:
            pts.extend(np.asarray(leg[1:], float))
    route = find_route(setup.detour, pts[-1], end, discs)
    if route is None and len(pts) > 1:
        pts = pts[:1]
        route = find_route(setup.detour, pts[0], end, discs)
    if route is None:
        return None
    return np.vstack([np.array(pts), route[1:]])


def _follow(setup, s, t, why, route, joined, discs, owners):
    """The state that flies `route` (its points after the first) a goal at a time, then the
    coverage path from the rejoin to the corner after it, recording the stretch left out."""
    a, b, k = joined
    ts, P, S = setup.ahead
    goals = _rest_here(s)
    if math.dist(route[0], s.carrot_end[:2]) > 1e-6:  # backed out of a disc first
        goals.append(_goal(setup, route[0]))
    goals += [_goal(setup, q) for q in route[1:-1]]
    lost = s.lost[: s.lost_from]  # a re-plan's stretch replaces the episode's last one
    stop = _next_inside(setup, discs, b, k) if b is not None else None
    if b is not None:
        goals.append((*P[b].tolist(), float(ts[b])))
        first = max(a - 1, 0)
        near = int(np.argmin(np.hypot(discs[:, 0] - P[a, 0], discs[:, 1] - P[a, 1]) - discs[:, 2]))
        lost = lost + (
            LostStretch(
                tuple(P[first, :2].tolist()),
                tuple(P[b, :2].tolist()),
                float(S[b] - S[first]),
                int(owners[near]),
                _where(s.obstacles[int(owners[near])]),
                why,
            ),
        )
    else:
        goals.append(_goal(setup, route[-1]))
    length = float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())
    if stop is not None:  # along the path to the next blocked stretch, then a new search
        goals.append((*P[stop - 1].tolist(), float(ts[stop - 1])))
        s = _flying(setup, s, t, goals, lost=lost, resume=True)
    else:
        s = _flying(setup, s, t, goals, k, lost=lost)
    left = f", {lost[-1].length_m:.2f} m of the path left out" if b is not None else ""
    return _note(s, t, "route", f"a route of {length:.1f} m, {len(goals)} goals{left} ({why})")


def _where(c):
    return (float(c.x), float(c.y), float(c.radius), float(c.height))


def _note(s, t, action, detail):
    return dataclasses.replace(
        s, notes=s.notes + (DetourNote(float(t), s.obstacle, action, detail),)
    )


def _monitor(setup, s, t):
    """An episode under the search: the next goal once the target is reached (and, on a
    route, the reference has come to it), the look at an unseen top ended when the top is
    seen or the time is up, a new search when an obstacle sensed since threatens the route
    or the carrot has stopped coming nearer its target."""
    if s.look_until_s >= 0.0:
        c = s.obstacles[s.obstacle]
        if c.height < UNSEEN_TOP_HEIGHT_M or t >= s.look_until_s:
            s = dataclasses.replace(s, look_until_s=-2.0)
            seen = c.height < UNSEEN_TOP_HEIGHT_M
            return _take_over(setup, s, t, "its top seen" if seen else "its top unseen")
        return s
    s = _advance(setup, s, t)
    if s.resume and not s.goals and _settled(s):
        # At the next blocked stretch of the path: search on from here.
        s = dataclasses.replace(s, resume=False, carrot_t_s=s.from_t_s, lost_from=len(s.lost))
        return _search(setup, s, t, "the path blocked again ahead")
    if s.episode.way is not Way.ROUTE and _within_reach(setup, s):
        # The APF's carrot within `reach` of its goal: the rest straight (an equilibrium
        # with a repulsion short of the goal holds it there otherwise).
        s = dataclasses.replace(s, episode=_route_episode(setup), settle=True, best=(math.inf, t))
    if s.obstacles != s.route_obstacles and s.episode.way is Way.ROUTE:
        if not _route_clear(setup, s):
            return _replan(setup, s, t, "an obstacle sensed since stands on the route", True)
        s = dataclasses.replace(s, route_obstacles=s.obstacles)
    d = math.dist(s.carrot_end, s.target)
    if d < s.best[0] - _PROGRESS_M:
        return dataclasses.replace(s, best=(d, t))
    if t - s.best[1] > setup.cfg.no_progress_s and not _settling(s, d):
        return _replan(setup, s, t, f"no progress for {setup.cfg.no_progress_s:g} s")
    return s


def _within_reach(setup, s):
    """Whether the carrot is within `replanner.reach` of its target, with a clear straight
    piece to it."""
    if math.dist(s.carrot_end, s.target) > setup.cfg.reach_m:
        return False
    discs, _ = blocking_discs(s.obstacles, setup.barrier, setup.altitude_agl_m)
    return not len(discs) or _segment_disc_clearance(s.carrot_end[:2], s.target[:2], discs) >= 0.0


def _settling(s, d):
    """Whether the carrot is at its target, the reference coming to it by the filter's own
    dynamics (progress, not a stall)."""
    return d < 1e-3


def _settled(s):
    """Whether the carrot is at its target and the reference has come to rest there."""
    z = s.chain_end
    return (
        math.dist(s.carrot_end, s.target) < 1e-3
        and math.dist(z[0:3], s.target) <= SETTLE_M
        and math.sqrt(z[3] ** 2 + z[4] ** 2 + z[5] ** 2) <= _SETTLE_SPEED_M_S
    )


def _advance(setup, s, t):
    """The next goal, once the target is reached."""
    if not s.goals:
        return s
    if s.settle:
        reached = _settled(s)
    else:
        reached = math.dist(s.carrot_end, s.target) <= setup.cfg.reach_m
    if not reached:
        return s
    goal, rest = s.goals[0], s.goals[1:]
    from_t = goal[3] if goal[3] >= 0.0 else s.from_t_s
    return dataclasses.replace(
        s,
        episode=_route_episode(setup),
        target=tuple(goal[:3]),
        goals=rest,
        settle=True,
        best=(math.inf, t),
        from_t_s=from_t,
    )


def _route_clear(setup, s):
    """Whether the route left (carrot, target, goals) keeps out of the barriers of the
    obstacles as now sensed (of those whose top plus the barrier reaches each piece's
    height)."""
    discs, owners = blocking_discs(s.obstacles, setup.barrier, setup.altitude_agl_m)
    if not len(discs):
        return True
    # A piece flown at height keeps out of only the barriers that reach that height.
    tops = np.array([s.obstacles[k].top for k in owners]) + setup.barrier
    pts = [s.carrot_end, s.target, *(g[:3] for g in s.goals)]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        up = tops > min(a[2], b[2]) - _THREAT_M
        if up.any() and _segment_disc_clearance(a[:2], b[:2], discs[up]) < -_THREAT_M:
            return False
    return True


def _segment_disc_clearance(a, b, discs):
    """The least distance (m) of the segment a-b outside the discs (negative inside)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    L2 = float(ab @ ab)
    c = discs[:, :2]
    u = np.clip(((c - a) @ ab) / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(c))
    foot = a + u[:, None] * ab
    return float((np.hypot(*(c - foot).T) - discs[:, 2]).min())


def _replan(setup, s, t, why, threat=False):
    """A new search from where the carrot is, the reference first brought to rest there.
    `threat`: for an obstacle sensed since on the route (else for want of progress)."""
    if s.stalls >= _MAX_REPLANS or s.threats >= _MAX_THREATS:
        count = s.threats if s.threats >= _MAX_THREATS else s.stalls
        reason = (
            f"every re-plan failed: {count} searches since obstacle {s.obstacle} was "
            f"sensed at t = {s.episode_start_s:.2f} s, the last because {why}; the vehicle "
            f"near ({s.chain_end[0]:.2f}, {s.chain_end[1]:.2f}) m"
        )
        s = dataclasses.replace(s, mode=Mode.BLOCKED, blocked_reason=reason)
        return _note(s, t, "blocked", reason)
    s = dataclasses.replace(
        s, stalls=s.stalls + (not threat), threats=s.threats + threat, carrot_t_s=-1.0
    )
    return _take_over(setup, s, t, why)
