"""Figures of a flight computed from its log (docs/contracts.md `metrics.json`).

Every number here is computed from the logged time series, never from the simulation's
internals, so a log written to `log.npz` and read back gives the same figures.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from drake_gnc.planning.corridors import CorridorBands, corridor_coverage
from drake_gnc.planning.isoa import coverage_fraction
from drake_gnc.sim.flight_log import blocks, length, read_rows
from drake_gnc.sim.verdict import (
    KINDS,
    TRANSIENT_S,
    held_end,
    infeasible_by_construction,
    mission_failure,
    surroundings,
    truly_blocked,
)


def angle_deg(a, b):
    """Angle between rows of a and b (unit vectors), degrees."""
    c = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def settled(t, sortie, takeoff_s):
    """Which samples (times t; sortie numbers from 1, or None: the paper's single flight) come
    after their sortie's take-over transient: t over its take-off time (`takeoff_s`, per
    sortie from 1) plus TRANSIENT_S."""
    takeoff = np.asarray(takeoff_s, float)
    index = np.zeros(len(t), int) if sortie is None else np.asarray(sortie) - 1
    return np.asarray(t) - takeoff[index] > TRANSIENT_S


def _settled_blocks(log, keys, takeoff_s):
    """(first row, block of `keys`, its settled samples) a block at a time (flight_log)."""
    extra = tuple(k for k in ("t", "sortie") if k in log and k not in keys)
    for a, r in blocks(log, (*keys, *extra)):
        yield a, r, settled(r["t"], r.get("sortie"), takeoff_s)


class _Tracking:
    """tracking_figures' running figures, fed a block of settled samples at a time (`err`:
    their |x - x_ref|), so that flight_metrics computes them in its own pass."""

    KEYS = ("position", "reference_position", "torque", "b2", "pointing_command")

    def __init__(self):
        self.err_max = self.err_sq = self.pointing = 0.0
        self.count, self.tau_max, self.tau_sq = 0, np.zeros(3), np.zeros(3)

    def add(self, r, w, err):
        if not w.any():
            return
        tau = r["torque"][w]
        self.err_max = max(self.err_max, float(err.max()))
        self.err_sq, self.count = self.err_sq + np.sum(err**2), self.count + len(err)
        angle = angle_deg(r["b2"][w], r["pointing_command"][w])
        self.pointing = max(self.pointing, float(angle.max()))
        self.tau_max = np.maximum(self.tau_max, np.abs(tau).max(axis=0))
        self.tau_sq = self.tau_sq + np.sum(tau**2, axis=0)

    def figures(self):
        if not self.count:
            return {}
        return {
            "max_position_error_m": self.err_max,
            "rms_position_error_m": float(np.sqrt(self.err_sq / self.count)),
            "max_pointing_error_deg": self.pointing,
            "peak_torque_n_m": self.tau_max.tolist(),
            "rms_torque_n_m": np.sqrt(self.tau_sq / self.count).tolist(),
        }


class _Navigation:
    """navigation_figures' running figures, fed a block of settled samples at a time."""

    KEYS = ("position", "estimated_position", "reference_position", "quaternion_wxyz",
            "estimated_quaternion_wxyz")  # fmt: skip

    def __init__(self):
        self.tracked = self.estimated = self.attitude = self.sq = 0.0
        self.count = 0

    def add(self, r, w):
        if not w.any():
            return
        x, x_hat = r["position"][w], r["estimated_position"][w]
        q, q_hat = r["quaternion_wxyz"][w], r["estimated_quaternion_wxyz"][w]
        q_hat = q_hat / np.linalg.norm(q_hat, axis=1, keepdims=True)
        cos_half = np.clip(np.abs(np.einsum("ij,ij->i", q, q_hat)), 0.0, 1.0)
        off = np.linalg.norm(x_hat - r["reference_position"][w], axis=1)
        self.tracked = max(self.tracked, float(off.max()))
        self.estimated = max(self.estimated, float(np.linalg.norm(x_hat - x, axis=1).max()))
        self.sq, self.count = (
            self.sq + np.sum(np.sum((x_hat - x) ** 2, axis=1)),
            self.count + len(x),
        )
        self.attitude = max(self.attitude, float(np.degrees(2.0 * np.arccos(cos_half)).max()))

    def figures(self):
        if not self.count:
            return {}
        return {
            "max_estimated_position_error_m": self.tracked,
            "max_estimation_error_m": self.estimated,
            "rms_estimation_error_m": float(np.sqrt(self.sq / self.count)),
            "max_attitude_estimation_error_deg": self.attitude,
        }


def tracking_figures(log, takeoff_s=(0.0,)):
    """Max/RMS position error, max pointing error, peak/RMS torque per axis, over the settled
    samples (`settled`; the thrust's peak, over the whole flight, is in `flight_metrics`);
    empty when no sample is."""
    sums = _Tracking()
    for _, r, w in _settled_blocks(log, _Tracking.KEYS, takeoff_s):
        sums.add(r, w, np.linalg.norm(r["position"][w] - r["reference_position"][w], axis=1))
    return sums.figures()


def navigation_figures(log, takeoff_s=(0.0,)):
    """With an estimator (docs/estimator.md), over the settled samples (as tracking_figures):
    the tracking error against the position the controller read (the estimate), and the
    estimate's own errors: position (m), attitude (deg, the angle of R_hat^T R). Empty
    without one, or when no sample is settled."""
    if "estimated_position" not in log:
        return {}
    sums = _Navigation()
    for _, r, w in _settled_blocks(log, _Navigation.KEYS, takeoff_s):
        sums.add(r, w)
    return sums.figures()


class CorridorExcursion:
    """How far points lie past the inflated free space of `field` (0 inside it), m: the
    distance transform of the inflated obstacles (computed once), read at the points' cells."""

    def __init__(self, field):
        self.grid = g = field.inflated
        outside = ~g.free
        self.dist = (
            ndimage.distance_transform_edt(outside) * g.resolution if outside.any() else None
        )

    def __call__(self, xy):
        if self.dist is None:
            return np.zeros(len(xy))
        g = self.grid
        i, j = g.to_cell(xy[:, 0], xy[:, 1])
        h, w = g.shape
        inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        out = np.full(len(xy), np.inf)
        out[inside] = np.maximum(self.dist[i[inside], j[inside]] - 0.5 * g.resolution, 0.0)
        return out


def corridor_excursion_m(field, xy):
    """CorridorExcursion of `field` at the points xy (K, 2)."""
    return CorridorExcursion(field)(xy)


def outcome_metrics(outcome):
    """`flight_metrics` of a simulated flight (sim.mission.Outcome)."""
    return flight_metrics(
        outcome.plan,
        outcome.log,
        outcome.wall_s,
        outcome.plan.mission.seed,
        outcome.failure,
        outcome.surroundings,
        outcome.coverage_lost,
        outcome.detours,
    )


class _Clearance:
    """The airframe's least clearance, per kind of surface and overall with its time and kind,
    fed a block at a time; `airframe` is the block's own, per sample."""

    def __init__(self, around):
        self.around = around
        self.kinds = dict.fromkeys(KINDS, np.inf)
        self.closest = (np.inf, None, None)  # (m, t, kind)

    def add(self, r):
        hull = self.around.hull_clearance(r["position"])
        airframe = np.minimum.reduce(list(hull.values()))
        for k, v in hull.items():
            self.kinds[k] = min(self.kinds[k], float(v.min()))
        k = int(np.argmin(airframe))
        if airframe[k] < self.closest[0]:
            kind = min(hull, key=lambda q: hull[q][k])
            self.closest = (float(airframe[k]), float(r["t"][k]), kind)
        return airframe


class _Peaks:
    """The corridor excursion's, thrust's and yaw rate command's peaks and the rotors' ranges
    (of the thrust and of its demand), over every sample."""

    ROTORS = ("rotor_thrust", "rotor_thrust_demand")
    KEYS = ("thrust", "heading_rate_rad_s", *ROTORS)

    def __init__(self, field):
        self.excursion = CorridorExcursion(field)
        self.exc = self.thrust = self.yaw_rate = 0.0
        self.rotors = {k: [np.inf, -np.inf] for k in self.ROTORS}

    def add(self, r):
        self.exc = max(self.exc, float(self.excursion(r["position"][:, :2]).max()))
        self.thrust = max(self.thrust, float(r["thrust"].max()))
        self.yaw_rate = max(self.yaw_rate, float(np.abs(r["heading_rate_rad_s"]).max()))
        for key, span in self.rotors.items():
            span[0], span[1] = min(span[0], float(r[key].min())), max(span[1], float(r[key].max()))


class _Sorties:
    """Per sortie: its last sample's time and position, worst settled tracking error, least
    airframe clearance (sortie_figures' input)."""

    def __init__(self):
        self.flown = {}

    def add(self, r, w, err, airframe):
        pos = r["position"]
        number = r["sortie"] if "sortie" in r else np.ones(len(pos), int)
        for s in np.unique(number):
            mine = number == s
            last = np.flatnonzero(mine)[-1]
            f = self.flown.setdefault(int(s), {"error": None, "airframe": np.inf})
            f["t_end"], f["end"] = float(r["t"][last]), pos[last].copy()
            if (mine & w).any():
                f["error"] = max(f["error"] or 0.0, float(err[mine & w].max()))
            f["airframe"] = min(f["airframe"], float(airframe[mine].min()))


class _CorridorCoverage:
    """Which of the corridors' measured centre points the flown path passed within their half
    width of, fed a block at a time (the flown points taken half a cell apart at the cruise
    speed: a pass within the half width is seen to that half cell)."""

    def __init__(self, plan, period_s, blocked=None):
        self.corridors = plan.path.corridors
        self.bands = CorridorBands(self.corridors)
        self.covered = np.zeros(len(self.bands.half) if self.bands.count else 0, bool)
        # The centre points no flight can reach (`blocked`: sim.verdict.truly_blocked's test)
        # are not counted.
        self.excluded = np.zeros_like(self.covered)
        if blocked is not None and self.bands.count:
            self.excluded = blocked(self.bands.samples)
        self.reach_m = float(self.bands.half.max()) if self.bands.count else 0.0
        speed = max(plan.mission.cruise_speed_m_s, 1e-3)
        self.stride = max(int(0.5 * plan.field.grid.resolution / (speed * period_s)), 1)

    def add(self, a, r):
        if not self.bands.count:
            return
        p = r["position"][(-a) % self.stride :: self.stride, :2]
        # Every centre point within the widest half width, kept where within its own.
        balls = self.bands.tree.query_ball_point(p, r=self.reach_m)
        counts = np.fromiter((len(b) for b in balls), int, len(balls))
        if not counts.sum():
            return
        k = np.concatenate([np.asarray(b, int) for b in balls])
        q = np.repeat(p, counts, axis=0)
        near = np.hypot(*(self.bands.samples[k] - q).T) <= self.bands.half[k]
        self.covered[k[near]] = True

    def shares(self):
        """Per corridor, the share of its reachable centre points covered (1 when none is)."""
        out = []
        for i in range(self.bands.count):
            mine = (self.bands.owner == i) & ~self.excluded
            out.append(float(self.covered[mine].mean()) if mine.any() else 1.0)
        return out

    def blocked(self):
        """Per corridor, the share of its centre points no flight can reach."""
        return [float(self.excluded[self.bands.owner == i].mean()) for i in range(self.bands.count)]


class _Pass:
    """The figures gathered in the one pass over the log (flight_metrics)."""

    def __init__(self, plan, log, around, cut_off):
        n = length(log)
        self.clearance, self.peaks, self.per_sortie = (
            _Clearance(around),
            _Peaks(plan.field),
            _Sorties(),
        )
        self.track = _Tracking()
        self.nav = _Navigation() if "estimated_position" in log else None
        keys = {*_Tracking.KEYS, *_Peaks.KEYS}
        keys = tuple(sorted(keys | set(_Navigation.KEYS if self.nav else ())))
        t = read_rows(log, "t", 0, min(n, 2))
        dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
        self.corridors = _CorridorCoverage(plan, dt, cut_off)
        step = max(n // 20000, 1)  # the flown points the coverage is measured on
        flown_xy = []
        for a, r, w in _settled_blocks(log, keys, [s.t_takeoff_s for s in plan.sorties]):
            airframe = self.clearance.add(r)
            self.peaks.add(r)
            self.corridors.add(a, r)
            flown_xy.append(r["position"][(-a) % step :: step, :2].copy())  # a view: the block
            err = np.linalg.norm(r["position"] - r["reference_position"], axis=1)
            self.track.add(r, w, err[w])
            if self.nav is not None:
                self.nav.add(r, w)
            self.per_sortie.add(r, w, err, airframe)
        self.flown_xy = np.concatenate(flown_xy)


def flight_metrics(plan, log, wall_s, seed, failure=None, around=None, lost=(), detours=()):
    """`metrics.json` (docs/contracts.md), every figure from the log, read a block of rows at
    a time (a flight of any length in bounded memory), in one pass (an hour's log is
    gigabytes to read); `lost` and `detours`: the re-planner's records (sim.mission.Outcome).
    The verdict (`sim.verdict.mission_failure`) on the rule broken in flight, if any
    (`failure`: simulate checked them as it flew), and on the whole log."""
    n = length(log)
    t_end = float(read_rows(log, "t", n - 1, n)[0])
    cut_off = truly_blocked(plan)  # once: the end's rule and the coverage both need it
    held = held_end(plan, cut_off)
    end = plan.waypoints.position[-1] if held is None else held
    last = read_rows(log, "position", n - 1, n)[0]
    final_err = float(np.linalg.norm(last - end))
    around = surroundings(plan) if around is None else around
    got = _Pass(plan, log, around, cut_off)
    shares, blocked = got.corridors.shares(), got.corridors.blocked()
    covered = corridor_coverage(plan.path.corridors, shares, blocked)
    failure = mission_failure(failure, got.clearance.closest, final_err, t_end,
                              plan.trajectory.t_final, covered, plan.mission.verdict.min_coverage,
                              _missed(plan.path.corridors, shares), held is not None)  # fmt: skip
    m = {"mission_completed": failure is None, "failure": failure,
         "infeasible": infeasible_by_construction(plan),
         "end_position": np.round(plan.field.to_map(last), 4).tolist()}  # fmt: skip
    tracking = got.track.figures()
    m.update(_accuracy_figures(plan, around, got.clearance, got.peaks, tracking, got.flown_xy))
    m["corridor_coverage_fraction"] = covered
    m["coverage_lost"] = [_lost_entry(plan.field, e) for e in lost]
    m["detours"] = [
        {"t_s": d.t_s, "obstacle": d.obstacle, "action": d.action, "detail": d.detail}
        for d in detours
    ]
    sorties = sortie_figures(plan, got.per_sortie.flown)
    flown = float(sum(s["flight_time_s"] for s in sorties))
    m.update(
        {
            "flight_time_s": flown,
            "sim_wall_time_s": float(wall_s),
            "realtime_factor": flown / wall_s if wall_s > 0 else None,
            "seed": int(seed),
            "final_waypoint_error_m": final_err,
        }
    )
    m.update(_peak_figures(got.peaks, tracking))
    if got.nav is not None:
        m.update(got.nav.figures())
    m["sorties"] = sorties
    m["corridors"] = _corridor_rows(plan.path.corridors, shares, blocked)
    return m


def _corridor_rows(corridors, shares, blocked):
    return [
        {
            "corridor": c.index,
            "part": c.part,
            "flyable": c.flyable,
            "flown_coverage": f,
            "truly_blocked_m": c.length_m * b,
        }
        for c, f, b in zip(corridors, shares, blocked, strict=True)
    ]


def _lost_entry(field, e):
    """metrics.json's `coverage_lost` entry of a planning.replanner.LostStretch (map frame)."""
    x, y, radius, height = e.at
    return {
        "from": np.round(field.to_map(np.array(e.start)), 4).tolist(),
        "to": np.round(field.to_map(np.array(e.end)), 4).tolist(),
        "length_m": e.length_m,
        "obstacle": {
            "index": e.obstacle,
            "at": np.round(field.to_map(np.array([x, y])), 4).tolist(),
            "radius_m": radius,
            "height_m": height,
        },
        "reason": e.reason,
    }


def _missed(corridors, shares):
    """The flyable corridors the flight left partly unflown, for the verdict's message."""
    out = [
        f"corridor {c.index}{'' if c.part == 1 else f'.{c.part}'} ({f:.0%} flown, "
        f"({c.narrowest[0]:.2f}, {c.narrowest[1]:.2f}) m)"
        for c, f in zip(corridors, shares, strict=True)
        if c.flyable and f < 0.999
    ]
    return ", ".join(out[:6]) + (f" and {len(out) - 6} more" if len(out) > 6 else "")


def _accuracy_figures(plan, around, clearance, peaks, tracking, flown_xy):
    """Tracking, clearance, corridor and coverage figures of metrics.json."""
    kinds = clearance.kinds
    return {
        "max_position_error_m": tracking.get("max_position_error_m"),
        "rms_position_error_m": tracking.get("rms_position_error_m"),
        "max_pointing_error_deg": tracking.get("max_pointing_error_deg"),
        # The hull's clearance plus its radius: the centre's, to the nearest obstacle.
        "min_obstacle_clearance_m": (
            kinds["obstacles"] + around.radius_m if around.cylinders else None
        ),
        "min_airframe_clearance_m": clearance.closest[0],
        # null for a kind that is absent (no obstacles): JSON has no infinity.
        "min_airframe_clearance_by_kind_m": {
            k: v if np.isfinite(v) else None for k, v in kinds.items()
        },
        "max_corridor_excursion_m": peaks.exc,
        "coverage_fraction": coverage_fraction(
            plan.field.grid, flown_xy, plan.mission.swath_width_m
        ),
        "path_length_m": float(plan.path.length_m),
    }


def _peak_figures(peaks, tracking):
    """Torque, thrust, rotor and yaw rate figures of metrics.json."""
    return {
        "peak_torque_n_m": tracking.get("peak_torque_n_m"),
        "rms_torque_n_m": tracking.get("rms_torque_n_m"),
        "peak_thrust_n": peaks.thrust,
        "rotor_thrust_range_n": peaks.rotors["rotor_thrust"],
        "rotor_thrust_demand_range_n": peaks.rotors["rotor_thrust_demand"],
        "peak_yaw_rate_command_rad_s": peaks.yaw_rate,
    }


def sortie_figures(plan, flown):
    """Per sortie flown (`flown`: sortie number -> its last sample's time and position, worst
    settled tracking error and least airframe clearance): its take-off and last sample (s),
    flown time, how far from its planned landing point it ended, and those two figures."""
    out = []
    for number, f in flown.items():
        s = plan.sorties[number - 1]
        landing = plan.waypoints.position[np.searchsorted(plan.waypoints.t, s.t_landing_s)]
        out.append(
            {
                "sortie": s.index,
                "t_takeoff_s": s.t_takeoff_s,
                "t_end_s": f["t_end"],
                "flight_time_s": f["t_end"] - s.t_takeoff_s,
                "planned_flight_time_s": s.flight_time_s,
                "landing_error_m": float(np.linalg.norm(f["end"] - landing)),
                "max_position_error_m": f["error"],
                "min_airframe_clearance_m": f["airframe"],
            }
        )
    return out
