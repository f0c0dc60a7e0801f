"""Online re-planning around unmapped obstacles: the improved APF (paper Sec. 2.3.3, Eqs. 14-19,
ERRATA 8-12) as a Drake system between the reference source and the controller.

How the particle of the paper becomes a reference the quadrotor can fly:
- a *carrot* point moves through the improved potential field toward the target (the next
  corner of the global path), at most at `max_speed` (Eqs. 14-19: attraction k_att (P_g - P),
  repulsion F_rep1 away from the obstacle's nearest point and F_rep2 toward the target);
- the reference is the carrot passed through a linear filter (s + w)^-5 realised as the chain
  position..snap driven by crackle. Its impulse response is positive with unit area, so the
  reference's speed never exceeds the carrot's, and |a| <= 0.39 w max_speed: w is chosen from
  `max_accel`, which makes both limits hold by construction; position to snap are continuous;
- the collinear local minimum (ERRATA 11) is escaped by tilting the repulsion toward an
  escape axis chosen when the obstacle is sensed: up when the obstacle is low enough to fly
  over, else sideways toward the side of the corridor with room; the corridor's sides (the
  inflated vine rows) repel too, so the detour stays between the rows. An obstacle neither
  low enough nor with room beside it blocks the corridor: the reference stops and the flight
  ends with a report;
- at the target the chain merges onto the global trajectory, shifted in time by the detour's
  delay: its error from it decays by the filter's own dynamics, and once they agree to 1e-9
  in every derivative the reference hands back to it: no jump.

The reference is planned 20 ms at a time and played by a C++ TrajectorySource, so the
controller never waits on Python for it (see `Planner`).

The math is in plain functions (`cylinder_distance`, `apf_velocity`, `ChainFilter`,
`bernstein_matrix`); the Drake systems are `Planner` with its C++ correction source and
Adder (`add_replanner`), and the ideal range sensor `RangeSensor` in front of them.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from drake_gnc.riccati import SAME_TIME_S, PiecewiseReference, combine

IDLE, AVOIDING, RESUMED, BLOCKED, MERGING = 0, 1, 2, 3, 4
_TANGENT = 2.0  # weight of the tangent in a "beside" episode's repulsion
_MAX_EPISODE_S = 60.0
_MERGE_TOL = 0.01  # m and m/s from rest at the corner before merging
_AHEAD_DT_S = 0.05  # s between the samples of the global path the re-planner looks along
# an avoidance still going after this is reported, not waited for
_ACCEL_BOUND = 4**4 * math.exp(-4.0) / 12.0  # int |h'| = 2 max h for (s + w)^-5, over w


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder standing on the ground (map frame, m)."""

    x: float
    y: float
    radius: float
    base: float  # ground height at its centre
    top: float  # base + height


@dataclass(frozen=True)
class Episode:
    """What the re-planner decided when an obstacle was sensed."""

    mode: str  # "over", "beside" or "blocked"
    escape: tuple  # unit escape axis (map frame)
    walls: tuple  # ((point, inward normal), ...) of the corridor's sides, horizontal
    barrier: float  # m kept from obstacle surfaces: vehicle.radius + safety_radius + clearance
    wall_reach: float = 0.5  # m: the corridor's sides repel within this of them
    reason: str = ""
    sense: float = 1.0  # +1: round the obstacle counter-clockwise seen from above


def cylinder_distance(p, c: Cylinder, infinite=False):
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


def _improved_repulsion(rho, grad, p, target, d_o, k_rep, n):
    """Eqs. 18-19 (ERRATA 9-10): F_rep1 along grad (away from the obstacle), F_rep2 toward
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
    the escape axis (ERRATA 11), the corridor's sides repelling, capped at max_speed.

    Distances are measured to a barrier `episode.barrier` outside each obstacle's surface
    (the airframe's radius, the safety radius and the re-planner's clearance), so the field
    keeps the carrot at least that far from it."""
    k_att, k_rep, n, d_o = cfg.k_att, cfg.k_rep, cfg.n, cfg.d_o_m
    F = [k_att * (target[i] - p[i]) for i in range(3)]  # Eq. 15
    beside = episode.mode == "beside"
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
        else:
            tilted = (grad[0] + e[0], grad[1] + e[1], grad[2] + e[2])
        k = 1.0 / math.sqrt(tilted[0] ** 2 + tilted[1] ** 2 + tilted[2] ** 2)
        f = _improved_repulsion(rho, (tilted[0] * k, tilted[1] * k, tilted[2] * k), p, target,
                                d_o, k_rep, n)  # fmt: skip
        F = [F[i] + f[i] for i in range(3)]
    for point, normal in episode.walls:
        rho = (p[0] - point[0]) * normal[0] + (p[1] - point[1]) * normal[1]
        rho = max(rho, 1e-3)
        f = _wall_repulsion(rho, normal, episode.wall_reach, k_rep)
        F = [F[i] + f[i] for i in range(3)]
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


def plan_episode(field, obstacle: Cylinder, ref_p, direction, ceiling, cfg, barrier) -> Episode:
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
        return Episode("over", (0.0, 0.0, 1.0), walls, barrier, reach)
    s_c = (c[0] - foot[0]) * n[0] + (c[1] - foot[1]) * n[1]  # obstacle's lateral offset
    room_plus = w_plus - (s_c + obstacle.radius)
    room_minus = (s_c - obstacle.radius) + w_minus
    room, sign = max((room_plus, 1.0), (room_minus, -1.0))
    # The inflated walls already keep the airframe clear of the rows; from the obstacle the
    # centre must keep the barrier, with 5 cm to move in.
    if room >= barrier + 0.05:
        e = (sign * n[0], sign * n[1])
        sense = 1.0 if (-e[1] * direction[0] + e[0] * direction[1]) >= 0 else -1.0  # (z x e).d
        return Episode("beside", (e[0], e[1], 0.0), walls, barrier, reach, sense=sense)
    return Episode(
        "blocked",
        (0.0, 0.0, 0.0),
        walls,
        barrier,
        reach,
        f"too tall to fly over (top {obstacle.top:.2f} m + barrier {barrier:.2f} m"
        f" > ceiling {ceiling:.2f} m) and no room beside it ({max(room, 0.0):.2f} m left in"
        f" the corridor, {barrier + 0.05:.2f} m needed)",
    )


def run_particle(start, target, obstacles, episode, cfg, dt=0.002, t_max=60.0):
    """The paper's particle test: the carrot alone moved by the field from start to target.
    Returns the (K, 3) path."""
    p = list(map(float, start))
    path = [tuple(p)]
    for _ in range(int(t_max / dt)):
        v = apf_velocity(p, target, obstacles, episode, cfg)
        p = [p[i] + dt * v[i] for i in range(3)]
        path.append(tuple(p))
        if math.dist(p, target) < 1e-3:
            break
    return np.array(path)


@functools.lru_cache(maxsize=8)
def bernstein_matrix(n, length):
    """W such that (coefficients of a degree n - 1 polynomial in local time, over `length`)
    @ W = its Bezier control points: b_i = sum_{m <= i} binom(i, m) / binom(n - 1, m) L^m a_m."""
    W = np.zeros((n, n))
    for m in range(n):
        for i in range(m, n):
            W[m, i] = math.comb(i, m) / math.comb(n - 1, m) * length**m
    return W


def _make_planner():
    from pydrake.systems.framework import LeafSystem
    from pydrake.trajectories import BezierCurve, CompositeTrajectory

    from drake_gnc.coverage import segment_is_free

    class Planner(LeafSystem):
        """The re-planner's Python half (Sec. 2.3.3): it plans the correction that the
        re-planner's own C++ TrajectorySource plays (see `add_replanner`).

        Input: `ranges` (N): sensed distances to the obstacles' surfaces (m). Output `status`
        (5, held, a C++ state port): mode (0 idle, 1 avoiding, 2 resumed with a time shift,
        3 blocked, 4 merging back onto the shifted global trajectory), index of the obstacle
        of the last episode (-1 none), the time shift (s), the episode count, the episode's
        start time (s).

        It samples the ranges and updates every `period`, a whole number of control ticks
        (on their instants: no extra simulator steps). Until an obstacle is sensed the
        correction is zero. During an episode each update plans the next segment of the
        detour (the carrot moved by the field, the chain filter's exact response), and the
        correction source gets the segment playing now and the new one, as Bezier curves
        (`TrajectorySource.UpdateTrajectory`). A segment starts half a tick after its update,
        so nothing evaluated up to now changes. After a merge the correction is the global
        trajectory delayed by the detours minus the global trajectory.

        The running episode's plan (its mode, escape axis, corridor sides, the obstacles it
        repels from) and the correction's trajectory are kept on the systems, set when an
        episode starts and reset when a simulation starts: one simulation at a time per
        diagram, as `simulate` runs them."""

        def __init__(self, plan, obstacles, cfg, correction, period, tick):
            super().__init__()
            self.set_name("replanner")
            self.cfg, self.correction = cfg, correction
            self.period, self.tick = period, tick  # s: between updates; the control tick
            self.obstacles = list(obstacles)
            self.field = plan.field
            self.filter = ChainFilter(cfg.max_speed_m_s, cfg.max_accel_m_s2, period)
            w = plan.waypoints
            self.corner_t = w.t[w.corner.astype(bool)]
            self.global_reference = PiecewiseReference.from_trajectory(plan.trajectory)
            self._global_pp = self.global_reference.to_drake()
            zero = zero_correction(self.global_reference.breaks[-1])
            self._zero = (zero, zero.to_drake())
            # What the correction source plays: contiguous (PiecewiseReference, Drake
            # trajectory) pieces, and their composite.
            self._pieces, self._traj = [self._zero], self._zero[1]
            self._delayed_by = (0.0, self.global_reference)
            alt = plan.mission.altitude_agl_m
            self.ceilings = [c.base + alt + cfg.max_climb_m for c in self.obstacles]
            m = plan.mission
            self.barrier = m.vehicle.radius_m + m.safety_radius_m + cfg.clearance_m
            # The global path sampled every 50 ms with its arc length: what lies ahead.
            ts = np.arange(0.0, plan.trajectory.t_final + _AHEAD_DT_S, _AHEAD_DT_S)
            self._ahead_t = ts
            self._ahead_p = plan.trajectory.derivatives(ts)[:, :3]
            steps = np.linalg.norm(np.diff(self._ahead_p, axis=0), axis=1)
            self._ahead_s = np.concatenate([[0.0], np.cumsum(steps)])
            self.episode = None
            self.in_corridor = []  # obstacles the episode's field repels from
            self.blocked_reason = ""
            n = len(self.obstacles)
            self._ranges = self.DeclareVectorInputPort("ranges", n)
            self._status = self.DeclareDiscreteState([IDLE, -1.0, 0.0, 0.0, 0.0])
            # chain state where the next segment starts, or its error from the delayed
            # global trajectory when merging (15), carrot (3), target (3), target's global
            # time (1), the next segment's start (1), armed (n)
            self._int = self.DeclareDiscreteState(np.concatenate([np.zeros(23), np.ones(n)]))
            self.DeclareInitializationDiscreteUpdateEvent(self._initialise)
            self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
            self.DeclareStateOutputPort("status", self._status)

        def status(self, root_context):
            """The status (see above) in a simulation's root context."""
            ctx = self.GetMyContextFromRoot(root_context)
            return ctx.get_discrete_state(self._status).get_value().copy()

        def _initialise(self, context, state):
            if len(self._pieces) != 1 or self._pieces[0] is not self._zero:
                self._play([self._zero])
            self.episode, self.in_corridor, self.blocked_reason = None, [], ""

        def _play(self, pieces):
            """Make the correction source play `pieces`: (PiecewiseReference, its Drake
            trajectory) pairs, contiguous in time."""
            self._pieces = pieces
            trajs = [traj for _, traj in pieces]
            self._traj = trajs[0] if len(trajs) == 1 else CompositeTrajectory(trajs)
            self.correction.UpdateTrajectory(self._traj)

        def _delayed(self, shift):
            """The global trajectory delayed by `shift` (kept while the shift holds)."""
            if self._delayed_by[0] != shift:
                self._delayed_by = (shift, self.global_reference.shifted(shift))
            return self._delayed_by[1]

        def _reference_at(self, t):
            """The tracked reference's 15 numbers at t: global + correction, as the Adder."""
            g = self._global_pp.value(t)[:, 0].tolist()
            c = self._traj.value(t)[:, 0].tolist()
            return [a + b for a, b in zip(g, c, strict=True)]

        def _update(self, context, state):
            st = context.get_discrete_state(self._status).get_value().tolist()
            x = context.get_discrete_state(self._int).get_value().tolist()
            t = context.get_time()
            mode = self._watch(context, st, x, int(st[0]), t)
            if mode in (AVOIDING, BLOCKED, MERGING):
                mode = self._next_segment(st, x, mode, t)
            elif mode == RESUMED and self._traj.end_time() < t + 2.0 * self.period:
                self._play(
                    [*self._playing_until(t), self._resumed_piece(st[2], self._traj.end_time())]
                )
            st[0] = mode
            state.get_mutable_vector(self._int).SetFromVector(x)
            state.get_mutable_vector(self._status).SetFromVector(st)

        def _watch(self, context, st, x, mode, t):
            """Start (or join) an episode for an obstacle sensed in sight. Returns the mode.

            While avoiding, every obstacle sensed in sight joins the episode's field. At any
            other time (watching, merging, resumed) an obstacle sensed in sight starts an
            episode when it stands within the barrier of the path ahead: the global trajectory
            (delayed by the detours) over the next 2 d_det of its length. So no obstacle that
            is in range and in the way is ever ignored: not after a merge, not on the leg
            after a corner, not the one an episode has just passed (armed is cleared only
            for the running episode's own obstacles)."""
            r = self._ranges.Eval(context).tolist()
            d_det, n = self.cfg.d_det_m, len(self.obstacles)
            armed = x[23 : 23 + n] if mode == AVOIDING else [1.0] * n
            hits = [i for i in range(n) if armed[i] and r[i] <= d_det]
            if hits:  # one behind a vine row, in the next corridor, is no threat
                now = self._reference_at(t)
                hits = [i for i in hits if self._in_sight(now[0:2], i)]
            if hits and mode not in (AVOIDING, BLOCKED):
                ahead = self._path_ahead(t - st[2], 2.0 * d_det)
                hits = [i for i in hits if self._threatens(i, ahead)]
            if mode == AVOIDING:  # a second obstacle joins the running episode
                for i in hits:
                    armed[i] = 0.0
                    if i not in self.in_corridor:
                        self.in_corridor.append(i)
            elif hits and mode != BLOCKED:
                i = min(hits, key=lambda k: r[k])
                if mode != MERGING:  # not streaming yet: the first segment half a tick on
                    x[22] = t + 0.5 * self.tick
                # The chain starts from the reference where the next segment starts.
                mode = self._start(x, st, armed, i, self._reference_at(x[22]), t)
            x[23 : 23 + n] = armed
            return mode

        def _next_segment(self, st, x, mode, t):
            """Give the correction source the next period. Returns the mode."""
            cfg, L, t0 = self.cfg, self.period, x[22]
            carrot, target = x[15:18], x[18:21]
            if (
                mode == AVOIDING
                and math.dist(carrot, target) < 1e-3
                and math.dist(x[0:3], target) < _MERGE_TOL
                and math.sqrt(x[3] ** 2 + x[4] ** 2 + x[5] ** 2) < _MERGE_TOL
            ):
                # The chain has come (nearly) to rest at the corner, where the global
                # trajectory stops too: merge from there, so the error to take out is small.
                # From here the chain is kept as its error from the delayed global trajectory.
                mode, st[2] = MERGING, t0 - x[21]
                g = self._global_pp.value(x[21])[:, 0].tolist()
                x[0:15] = [a - b for a, b in zip(x[0:15], g, strict=True)]
            if mode in (AVOIDING, MERGING) and t - st[4] > _MAX_EPISODE_S:
                if mode == MERGING:  # back to the chain itself
                    g = self._delayed(st[2]).values(t0)
                    x[0:15] = [a + b for a, b in zip(x[0:15], g, strict=True)]
                mode, carrot = BLOCKED, x[0:3]  # a local minimum the escape did not break
                self.blocked_reason = (
                    f"the re-planner did not reach the corner at ({target[0]:.2f}, "
                    f"{target[1]:.2f}) m within {_MAX_EPISODE_S:.0f} s of sensing "
                    f"obstacle {int(st[1])}: stuck near ({x[0]:.2f}, {x[1]:.2f}) m"
                )
            glob = (-1.0, self.global_reference)
            if mode == MERGING and max(abs(e) for e in x[0:15]) < 1e-9:
                # Merged, with no jump: from here on the delayed global trajectory, handed
                # to the source an interval at a time.
                self._play([*self._playing_until(t, t0), self._resumed_piece(st[2], t0)])
                x[0:15] = [0.0] * 15
                return RESUMED
            if mode == MERGING:
                # Onto the delayed global trajectory: the chain's error from it decays by the
                # filter's own dynamics (a carrot leading the trajectory by the filter's
                # inverse would do the same).
                coeffs, end = self.filter.segment(x[0:15])
                terms = ((1.0, self._delayed(st[2])), glob)
            else:
                v = (0.0, 0.0, 0.0)
                if mode == AVOIDING:
                    known = [self.obstacles[k] for k in self.in_corridor]
                    v = apf_velocity(carrot, target, known, self.episode, cfg)
                coeffs, end = self.filter.segment(x[0:15], carrot, v)
                x[15:18] = [carrot[i] + L * v[i] for i in range(3)]
                terms = (glob,)
            x[0:15], x[22] = end.tolist(), t0 + L
            chain = PiecewiseReference(np.array([t0, t0 + L]), coeffs[None])
            segment = combine(((1.0, chain), *terms), t0, t0 + L)
            curves = []
            for k, (a, b) in enumerate(zip(segment.breaks[:-1], segment.breaks[1:], strict=True)):
                c = segment.coeffs[k]
                piece = PiecewiseReference(segment.breaks[k : k + 2], segment.coeffs[k : k + 1])
                curves.append((piece, BezierCurve(a, b, c @ bernstein_matrix(c.shape[1], b - a))))
            self._play([*self._playing_until(t, t0), *curves])
            return mode

        def _playing_until(self, t, t0=None):
            """The correction's pieces playing from now (t) on, cut at t0 if given: each kept
            with its start and polynomials, so nothing evaluated up to now changes."""
            out = []
            for ref, traj in self._pieces:
                if traj.end_time() <= t:
                    continue
                if t0 is not None and traj.start_time() >= t0 - SAME_TIME_S:
                    break
                if t0 is not None and traj.end_time() > t0 + SAME_TIME_S:
                    ref = ref.window(t, t0)
                    traj = ref.to_drake()
                out.append((ref, traj))
            return out

        def _resumed_piece(self, shift, start):
            """The correction from `start` to the next break of the delayed or the global
            trajectory: the delayed global trajectory minus the global one (zero, held, once
            both have ended)."""
            delayed, glob = self._delayed(shift), self.global_reference
            later = [b for r in (delayed, glob) for b in r.breaks if b > start + SAME_TIME_S]
            ref = combine(((1.0, delayed), (-1.0, glob)), start, min(later, default=start + 1e6))
            return ref, ref.to_drake()

        def _path_ahead(self, t_global, length):
            """Samples (K, 3) of the global path from global time t_global over `length` m."""
            k0 = min(int(np.searchsorted(self._ahead_t, t_global)), len(self._ahead_t) - 1)
            k1 = int(np.searchsorted(self._ahead_s, self._ahead_s[k0] + length, "right"))
            return self._ahead_p[k0 : max(k1, k0 + 1)]

        def _threatens(self, i, path):
            """Whether the path passes within the barrier of obstacle i."""
            c = self.obstacles[i]
            return min(cylinder_distance(p, c)[0] for p in path) < self.barrier

        def _in_sight(self, xy, i):
            c = self.obstacles[i]
            d = math.hypot(c.x - xy[0], c.y - xy[1])
            if d <= c.radius:
                return True
            k = 1.0 - c.radius / d  # up to the obstacle's surface
            end = (xy[0] + k * (c.x - xy[0]), xy[1] + k * (c.y - xy[1]))
            return segment_is_free(self.field.grid, xy, end)

        def _start(self, x, st, armed, i, chain, t):
            """A new episode for obstacle i sensed at t, the chain starting at `chain`."""
            n = len(self.obstacles)
            armed[i] = 0.0
            t_glob = t - st[2]
            k = int(np.searchsorted(self.corner_t, t_glob + 1e-6))
            k = min(k, len(self.corner_t) - 1)
            # Where the global trajectory is at that corner (at rest: ERRATA 7).
            target = self._global_pp.value(float(self.corner_t[k]))[0:3, 0].tolist()
            p = chain[0:3]
            # The corridor runs toward the target corner (the velocity turns at corners).
            h = math.hypot(target[0] - p[0], target[1] - p[1])
            d = ((target[0] - p[0]) / h, (target[1] - p[1]) / h) if h > 1e-6 else (1.0, 0.0)
            self.in_corridor = [k for k in range(n) if k == i or self._in_sight(p[0:2], k)]
            c = self.obstacles[i]
            self.episode = plan_episode(
                self.field, c, p, d, self.ceilings[i], self.cfg, self.barrier
            )
            if self.episode.mode == "blocked":
                self.blocked_reason = (
                    f"obstacle {i} at ({c.x:.2f}, {c.y:.2f}) m blocks the corridor: "
                    f"{self.episode.reason}; sensed at t = {t:.2f} s with the vehicle at "
                    f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m"
                )
                carrot, mode = list(p), BLOCKED  # stop: the chain brakes onto here
            else:
                carrot, mode = self.filter.carrot_for(chain), AVOIDING
            x[0:15], x[15:18], x[18:21], x[21] = chain, carrot, target, self.corner_t[k]
            st[1], st[3], st[4] = float(i), st[3] + 1.0, t
            return mode

    return Planner


def RangeSensor(obstacles):  # noqa: N802
    """Ideal ranges to the obstacles (the paper's assumption), computed when read: the
    re-planner samples them (pydrake imported lazily: the math above needs none).

    Input `plant_state` (13, as the plant's). Output `ranges` (N): distance from the
    vehicle's centre to each obstacle's surface (m). A noisy range sensor can replace it."""
    from pydrake.systems.framework import LeafSystem

    class _RangeSensor(LeafSystem):
        def __init__(self):
            super().__init__()
            self.set_name("range_sensor")
            self._state = self.DeclareVectorInputPort("plant_state", 13)
            # Only the plant's state: no other change has to reach it.
            self.DeclareVectorOutputPort(
                "ranges",
                len(obstacles),
                self._ranges,
                prerequisites_of_calc={self.input_port_ticket(self._state.get_index())},
            )

        def _ranges(self, context, out):
            s = self._state.Eval(context).tolist()
            p = (s[4], s[5], s[6])
            out.SetFromVector([cylinder_distance(p, c)[0] for c in obstacles])

    return _RangeSensor()


def add_replanner(builder, plan, obstacles, cfg, period, tick):
    """Add the re-planner between the reference source and the controller to a DiagramBuilder:
    the planner (LeafSystem `replanner`), the correction it plans (a C++ TrajectorySource,
    zero while nothing is sensed) and a C++ Adder of the global reference and the correction
    (so the global reference passes bit for bit until an obstacle is sensed). All in the same
    diagram: an exported port of a sub-diagram costs more on every tick.

    Returns (planner, global_reference, reference): the planner (its input `ranges` and
    output `status`, see `Planner`), the input port for the global trajectory's position,
    velocity, acceleration, jerk, snap (15: m, s, map frame) and the output port of the
    reference the controller tracks (15, same units)."""
    from pydrake.systems.primitives import Adder, TrajectorySource

    correction = builder.AddSystem(TrajectorySource(zero_correction(1.0).to_drake()))
    correction.set_name("replanner_correction")
    planner = builder.AddSystem(_make_planner()(plan, obstacles, cfg, correction, period, tick))
    add = builder.AddSystem(Adder(2, 15))
    add.set_name("replanned_reference")
    builder.Connect(correction.get_output_port(), add.get_input_port(1))
    return planner, add.get_input_port(0), add.get_output_port()


def zero_correction(t_end):
    """No correction, from 0 to t_end s (held at zero after)."""
    return PiecewiseReference(np.array([0.0, float(t_end)]), np.zeros((1, 15, 1)))


def cylinders(mission, terrain):
    """The mission's obstacles as cylinders standing on the DEM's ground."""
    out = []
    for ob in mission.obstacles:
        base = float(terrain.height(ob.x, ob.y))
        out.append(Cylinder(ob.x, ob.y, ob.radius, base, base + ob.height))
    return out
