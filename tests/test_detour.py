"""Issue 26: the search above the APF (planning/detour.py) and the flights it finishes.

The search is checked against references computed another way (scipy's Dijkstra on the
same graph, brute-force distances to every occupied cell's centre and to every disc); the
flights, one per place a post can stand (a corridor's middle and end, a headland, a corner,
the field's edge), against the log: no airframe within its safety radius of a post, the
stretch left out as long as the geometry of the barrier says, every corridor's reachable
centre line flown, measured here by brute force.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from vineyards import random_vineyard

from drake_gnc.config import ReplannerConfig, load_mission
from drake_gnc.outputs.metrics import outcome_metrics
from drake_gnc.planning.detour import (
    SETTLE_M,
    DetourMap,
    _astar,
    blocking_discs,
    find_route,
    reachable,
)
from drake_gnc.planning.isoa import grid_graph
from drake_gnc.sim.mission import simulate_mission
from drake_gnc.world.clearance import Clearance
from drake_gnc.world.obstacles import Obstacle

ROOT = Path(__file__).resolve().parents[1]
FLAT = ROOT / "maps" / "flat_rectangle"
RADIUS_M, SAFETY_M = 0.435, 0.3
BARRIER_M = RADIUS_M + SAFETY_M + ReplannerConfig().clearance_m


# --- the search, alone --------------------------------------------------------------------


def test_astar_finds_the_shortest_path_dijkstra_does():
    """On random grids (8-connected, a diagonal step only between two free cells), guided by
    coarse grids of 1-6 cells a side: A*'s path is a chain of free neighbours from start to
    goal, exactly as long as scipy's Dijkstra's shortest, and it finds none exactly when
    Dijkstra does not."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        h, w = rng.integers(5, 40, size=2)
        free = rng.random((h, w)) > rng.uniform(0.1, 0.45)
        cells = np.argwhere(free)
        if len(cells) < 2:
            continue
        (si, sj), (gi, gj) = cells[rng.choice(len(cells), 2, replace=False)]
        rows, cols, wts = grid_graph(free, corner_cutting=False)
        g = csr_matrix((wts, (rows, cols)), shape=(h * w, h * w))
        best = dijkstra(g, directed=False, indices=si * w + sj)[gi * w + gj]
        path = _astar(free, si, sj, gi, gj, int(rng.integers(1, 7)))  # any coarse grid
        if not np.isfinite(best):
            assert len(path) == 0
            continue
        assert tuple(path[0]) == (si, sj) and tuple(path[-1]) == (gi, gj)
        assert free[path[:, 0], path[:, 1]].all()
        steps = np.diff(path, axis=0)
        assert (np.abs(steps).max(axis=1) == 1).all()
        for (i, j), (di, dj) in zip(path[:-1], steps, strict=True):
            if di and dj:  # no corner cut
                assert free[i + di, j] and free[i, j + dj]
        assert np.hypot(*steps.T).sum() == pytest.approx(best, abs=1e-9)


def _along(a, b, step):
    """Points from a to b at most `step` apart."""
    n = max(int(np.hypot(*(b - a)) / step), 1) + 1
    return a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]


def _field(v, res):
    grid = v.grid(res)
    return SimpleNamespace(grid=grid, clearance=Clearance(grid))


def test_a_route_keeps_the_canopys_clearance_and_the_discs_and_is_found_when_one_exists():
    """Random vineyards at 0.05-0.2 m cells, random posts: every route found keeps at least
    its clearance (less what piece_is_clear allows: half of SETTLE_M and half its 2 cm
    sampling) from every occupied cell's centre
    less half a cell (brute force, a k-d tree of all of them) and stays out of every disc
    (sampled every centimetre); a route is refused (a ring of posts round one end, or the
    map's own walls) only where the free grid less the discs, labelled here by scipy, leaves
    the two ends in different parts."""
    rng = np.random.default_rng(11)
    found = refused = 0
    for trial in range(12):
        v = random_vineyard(rng)
        res = float(rng.choice([0.05, 0.1, 0.2]))
        f = _field(v, res)
        least = RADIUS_M + SAFETY_M - 0.5 * res + SETTLE_M
        dmap = DetourMap.build(f, least)
        free_pts = dmap.origin + (np.argwhere(dmap.free)[:, ::-1] + 0.5) * dmap.cell_m
        occ = np.argwhere(~f.grid.free)
        occ_xy = np.column_stack(f.grid.cell_centres(occ[:, 0], occ[:, 1]))
        tree = cKDTree(occ_xy)
        for _ in range(4):
            a, b = free_pts[rng.choice(len(free_pts), 2, replace=False)]
            posts = free_pts[rng.choice(len(free_pts), int(rng.integers(0, 3)))]
            discs = np.column_stack([posts, rng.uniform(0.9, 1.3, len(posts))])
            discs = discs[np.hypot(*(discs[:, :2] - a).T) > discs[:, 2] + 0.2]
            discs = discs[np.hypot(*(discs[:, :2] - b).T) > discs[:, 2] + 0.2]
            if rng.random() < 0.3:  # a ring of posts round b: nothing reaches it
                ring = np.linspace(0.0, 2.0 * np.pi, 9)[:-1]
                around = b + 1.3 * np.column_stack([np.cos(ring), np.sin(ring)])
                discs = np.vstack([discs, np.column_stack([around, np.full(8, 0.9)])])
            route = find_route(dmap, a, b, discs)
            if route is None:
                refused += 1
                cells = dmap.free.copy()
                centres = dmap.origin + (np.indices(cells.shape)[::-1].T + 0.5) * dmap.cell_m
                for x, y, r in discs:
                    cells &= np.hypot(centres[..., 0] - x, centres[..., 1] - y).T > r
                labels, _ = ndimage.label(cells, structure=np.ones((3, 3), bool))
                ia, ja = ((a - dmap.origin) // dmap.cell_m).astype(int)[::-1]
                ib, jb = ((b - dmap.origin) // dmap.cell_m).astype(int)[::-1]
                assert labels[ia, ja] != labels[ib, jb], (trial, a, b)
                continue
            found += 1
            np.testing.assert_allclose(route[0], a)
            np.testing.assert_allclose(route[-1], b)
            pts = np.concatenate(
                [_along(p, q, 0.01) for p, q in zip(route[:-1], route[1:], strict=True)]
            )
            clearance = tree.query(pts)[0] - 0.5 * res
            assert clearance.min() >= least - 0.5 * SETTLE_M - 0.0105, (trial, clearance.min())
            for x, y, r in discs:
                assert np.hypot(pts[:, 0] - x, pts[:, 1] - y).min() >= r - 0.006
    assert found >= 20 and refused >= 1


def test_the_search_grid_is_where_the_clearance_allows():
    """DetourMap.build (bounds from the map's distance transform, the exact clearance where
    they straddle) against the clearance of every cell centre measured by brute force: the
    distance to the nearest occupied cell's centre (a k-d tree), less half a cell."""
    rng = np.random.default_rng(5)
    for _ in range(6):
        v = random_vineyard(rng)
        res = float(rng.choice([0.05, 0.1, 0.2]))
        f = _field(v, res)
        least = float(rng.uniform(0.5, 0.9))
        dmap = DetourMap.build(f, least)
        centres = dmap.origin + (np.argwhere(np.ones_like(dmap.free))[:, ::-1] + 0.5) * dmap.cell_m
        occ = np.argwhere(~f.grid.free)
        tree = cKDTree(np.column_stack(f.grid.cell_centres(occ[:, 0], occ[:, 1])))
        x0, x1, y0, y1 = f.grid.extent
        edge = np.minimum.reduce([centres[:, 0] - x0, x1 - centres[:, 0], centres[:, 1] - y0,
                                  y1 - centres[:, 1]])  # fmt: skip
        brute = np.minimum(tree.query(centres)[0], edge + 0.5 * res) - 0.5 * res
        sure = np.abs(brute - least) > 1e-9  # a centre exactly at the limit may go either way
        np.testing.assert_array_equal(dmap.free.ravel()[sure], (brute >= least)[sure])


def test_reachable_is_the_part_of_the_free_space_the_start_is_in():
    """A wall of discs across a corridor of free cells: points beyond it are unreachable,
    points before it reachable."""
    free = np.ones((12, 60), bool)
    free[[0, -1], :] = False
    dmap = DetourMap(free, np.zeros(2), 0.1, None, 0.0)
    discs = np.array([[3.0, 0.6, 0.7]])
    pts = np.array([[1.0, 0.6], [2.0, 0.3], [4.0, 0.6], [5.5, 0.9]])
    np.testing.assert_array_equal(reachable(dmap, discs, (0.5, 0.6), pts), [1, 1, 0, 0])
    np.testing.assert_array_equal(reachable(dmap, np.zeros((0, 3)), (0.5, 0.6), pts), [1] * 4)


def test_only_what_reaches_the_flights_height_is_a_disc():
    """A post blocks when its top plus the barrier comes over the flight's height above its
    ground; its disc is its radius plus the barrier plus SETTLE_M."""
    low = Obstacle(1.0, 2.0, 0.2, 2.0 - BARRIER_M - 1e-6)
    high = Obstacle(3.0, 4.0, 0.3, 2.0 - BARRIER_M + 1e-6, base=5.0)
    discs, owners = blocking_discs([low, high], BARRIER_M, 2.0)
    np.testing.assert_array_equal(owners, [1])
    np.testing.assert_allclose(discs, [[3.0, 4.0, 0.3 + BARRIER_M + SETTLE_M]])


def _flat_setup():
    """maps/flat_rectangle's plan and the re-planner's setup for it, as the diagram builds it."""
    from drake_gnc.planning.plan import plan_mission
    from drake_gnc.planning.replanner import ReplannerSetup

    mission = load_mission(FLAT / "mission.yaml")
    plan = plan_mission(mission)
    w = plan.waypoints
    setup = ReplannerSetup.build(
        plan.field, plan.trajectory, w.t[w.corner.astype(bool)], mission.altitude_agl_m,
        plan.barrier_m, mission.replanner, 0.02,
    )  # fmt: skip
    return plan, setup


def test_a_carrot_between_the_rooms_edge_and_a_routes_clearance_still_gets_a_route():
    """The APF's room is the inflated free space (the airframe's radius plus the safety
    radius from the canopy); a route keeps a few centimetres more. A carrot slid along the
    room's edge before a tall post in a corridor (a campaign's flight on tilted_hexagon
    ended "blocked" there) gets a route back through the headland, whose first piece comes
    no nearer the canopy than the carrot is, and every later point of it keeps a route's
    clearance, measured here by brute force from the map's occupied cells."""
    import dataclasses

    from drake_gnc.planning import replanner as rp

    plan, setup = _flat_setup()
    post = Obstacle(3.5, 1.2375, 0.2, 3.0)  # ahead: the first corridor is flown westward
    occ = np.argwhere(~plan.field.grid.free)
    tree = cKDTree(np.column_stack(plan.field.grid.cell_centres(occ[:, 0], occ[:, 1])))
    res = plan.field.grid.resolution
    ts, P, _ = setup.ahead
    k = int(np.argmin(np.hypot(P[:, 0] - 6.0, P[:, 1] - 1.2375) + 10.0 * (P[:, 2] < 1.0)))
    # Between the first corridor's centre line and the row below it, 5 mm inside the room's
    # edge (less what the cells cannot tell), where no piece of a route may pass (a route's
    # clearance less half of SETTLE_M).
    aim = plan.field.inflation_m - 0.5 * res + 0.005
    ys = np.linspace(1.2375 - 0.95, 1.2375, 2000)
    c = plan.field.clearance.at(np.column_stack([np.full_like(ys, 6.0), ys]))
    start = (6.0, float(ys[np.argmin(np.abs(c - aim))]), float(P[k, 2]))
    here = float(plan.field.clearance.at(np.array([start[:2]]))[0])
    assert plan.field.inflation_m - 0.5 * res < here < setup.detour.least_m - 0.5 * SETTLE_M
    s = dataclasses.replace(
        rp.PlannerState(), mode=rp.Mode.AVOIDING, obstacles=(post,), obstacle=0,
        carrot_end=start, carrot_t_s=float(ts[k]), from_t_s=float(ts[k]),
        target_time_s=float(setup.corner_times[np.searchsorted(setup.corner_times, ts[k])]),
    )  # fmt: skip
    new = rp._search(setup, s, 0.0, "test")
    assert new.mode != rp.Mode.BLOCKED, new.blocked_reason
    assert new.goals, "a route: the corridor's far end only through the headland behind"
    route = np.array([start[:2]] + [g[:2] for g in (new.target, *new.goals)])
    first = _along(route[0], route[1], 0.005)
    assert (tree.query(first)[0] - 0.5 * res).min() >= here - 0.5 * res - 1e-3
    rest = np.concatenate([_along(a, b, 0.01) for a, b in zip(route[1:-1], route[2:], strict=True)])
    assert (tree.query(rest)[0] - 0.5 * res).min() >= setup.detour.least_m - 0.5 * SETTLE_M - 0.011


def test_the_path_before_a_post_seen_from_its_far_side_is_flown_not_skipped():
    """A tall post in the first corridor and the vehicle on its far (west) side, the path
    still to fly up to the post's east edge: the route reaches that stop round a row's end,
    in from the corridor's other end (a straight piece cannot), then goes on to its end, every
    piece out of the post's disc (a campaign's flight skipped the stop and left 5.4 m of the
    corridor unflown and unsaid)."""
    from drake_gnc.planning import replanner as rp
    from drake_gnc.planning.detour import blocking_discs, disc_clearance

    plan, setup = _flat_setup()
    post = Obstacle(10.0, 1.2375, 0.2, 3.0)
    discs, _ = blocking_discs([post], setup.barrier, setup.altitude_agl_m)
    start, stop, end = np.array([7.5, 1.2375]), np.array([12.5, 1.2375]), np.array([7.0, 1.2375])
    route = rp._route_via(setup, start, [stop], end, discs)
    assert route is not None
    assert np.hypot(*(route - stop).T).min() < 1e-9  # the stop itself is on the route
    np.testing.assert_allclose(route[[0, -1]], [start, end])
    pts = np.concatenate([_along(a, b, 0.01) for a, b in zip(route[:-1], route[1:], strict=True)])
    assert disc_clearance(pts, discs).min() >= -0.006
    assert np.abs(pts[:, 1] - 1.2375).max() > 2.0  # out of the corridor, round a row's end


# --- flights ------------------------------------------------------------------------------


def _mission(tmp_path, obstacles, extra=""):
    d = tmp_path / "sc"
    d.mkdir()
    for name in ("ogm.png", "ogm.yaml", "dem.tif"):
        shutil.copy(FLAT / name, d / name)
    text = (FLAT / "mission.yaml").read_text() + extra + "obstacles: " + obstacles + "\n"
    (d / "mission.yaml").write_text(text)
    return d / "mission.yaml"


def _surface_distance(p, c):
    """Distance from points (K, 3) to a vertical cylinder standing on z = 0 (the flat field)."""
    radial = np.hypot(p[:, 0] - c["x"], p[:, 1] - c["y"]) - c["radius"]
    above = p[:, 2] - c["height"]
    return np.where(above <= 0, radial, np.where(radial <= 0, above, np.hypot(radial, above)))


def _fly(tmp_path, posts, extra=""):
    text = (
        "["
        + ", ".join("{" + ", ".join(f"{k}: {v}" for k, v in p.items()) + "}" for p in posts)
        + "]"
    )
    outcome = simulate_mission(load_mission(_mission(tmp_path, text, extra)))
    return outcome, outcome_metrics(outcome)


def _flown_shares(outcome, posts):
    """Per corridor, the share of its centre line (every 2 cm) that the flown path passed
    within its half width of, leaving out what lies within the barrier of a post too tall
    to fly over or between two of them in the corridor (brute force on the log)."""
    p = outcome.log["position"]
    tree = cKDTree(p[:, :2])
    out = []
    for c in outcome.plan.path.corridors:
        line = np.asarray(c.centre)
        pts = np.concatenate([_along(a, b, 0.02) for a, b in zip(line[:-1], line[1:], strict=True)])
        keep = np.ones(len(pts), bool)
        tall = [q for q in posts if q["height"] + BARRIER_M > 2.0 + 1.5]
        for q in tall:
            keep &= np.hypot(pts[:, 0] - q["x"], pts[:, 1] - q["y"]) >= q["radius"] + BARRIER_M
        # Between two tall posts standing in the corridor, the stretch is closed off.
        at = [
            int(np.argmin(np.hypot(pts[:, 0] - q["x"], pts[:, 1] - q["y"])))
            for q in tall
            if np.hypot(pts[:, 0] - q["x"], pts[:, 1] - q["y"]).min() < 0.5 * c.width_m
        ]
        if len(at) >= 2:
            keep[min(at) : max(at) + 1] = False
        out.append(float(np.mean(tree.query(pts[keep])[0] <= 0.5 * c.width_m)))
    return out


def _chord(post, path_y):
    """The stretch of a straight path at y = path_y inside a post's disc, with the rejoin's
    5 cm and a sample's 5 cm past it."""
    r = post["radius"] + BARRIER_M + SETTLE_M
    return 2.0 * math.sqrt(r * r - (post["y"] - path_y) ** 2) + 0.05


# The flat field (maps/flat_rectangle): corridors' centre lines at y = 1.2375, 3.7375, 6.2375
# between rows at y = 0, 2.5, 5, 7.5 (x from 2 to 18), the headland beams at y = -1.38 and
# 8.92, the turns at x = 0.85 and 19.12. A post 3 m tall is too tall to fly over (its top and
# the 0.785 m barrier over the 3.5 m ceiling); one 1.5 m tall is flown over.
CASES = {
    "corridor middle, tall: back, round and in from the other end": (
        [{"x": 8.0, "y": 1.24, "radius": 0.2, "height": 3.0}], "route", 1.2375),
    "corridor middle, low: over": (
        [{"x": 8.0, "y": 1.24, "radius": 0.2, "height": 1.5}], None, None),
    "corridor end, tall": (
        [{"x": 17.5, "y": 3.74, "radius": 0.25, "height": 3.0}], "route", 3.7375),
    "headland, tall: back through a corridor": (
        [{"x": 10.0, "y": -1.38, "radius": 0.2, "height": 3.0}], "route", -1.38),
    "corner, low: over, the corner dropped": (
        [{"x": 19.175, "y": 6.075, "radius": 0.2, "height": 2.2}], "over", None),
    "corner, tall: round": (
        [{"x": 19.175, "y": 6.075, "radius": 0.25, "height": 3.0}], "route", None),
    "next to the field's edge: beside it": (
        [{"x": 10.0, "y": 9.8, "radius": 0.2, "height": 3.0}], None, None),
    "the last corner beside a post: the flight ends short of it": (
        [{"x": 18.925, "y": 8.125, "radius": 0.24, "height": 2.35}], "end", None),
    "a tall post and a low one close the field between them: over the low one": (
        [{"x": 19.125, "y": 3.125, "radius": 0.34, "height": 2.93},
         {"x": 1.075, "y": 6.775, "radius": 0.21, "height": 1.58}], "over", None),
    "a corridor closed by a tall post and a low one at its ends: over the low one": (
        [{"x": 4.675, "y": 1.075, "radius": 0.31, "height": 2.83},
         {"x": 18.625, "y": 1.525, "radius": 0.28, "height": 1.95}], "over", None),
    "two posts in one corridor: the stretch between them out of reach": (
        [{"x": 6.0, "y": 3.74, "radius": 0.2, "height": 3.0},
         {"x": 12.0, "y": 3.74, "radius": 0.2, "height": 3.0}], "route", None),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_post_anywhere_is_passed_and_the_rest_of_the_field_flown(tmp_path, case):
    posts, action, path_y = CASES[case]
    outcome, m = _fly(tmp_path, posts)
    assert m["mission_completed"], m["failure"]
    p = outcome.log["position"]
    for q in posts:  # the hull kept its safety radius, less a centimetre of tracking
        assert _surface_distance(p, q).min() - RADIUS_M >= SAFETY_M - 0.01
    if action is not None:
        assert action in [d["action"] for d in m["detours"]]
    shares = _flown_shares(outcome, posts)
    assert min(shares) > 0.97, shares
    np.testing.assert_allclose([c["flown_coverage"] for c in m["corridors"]], shares, atol=0.02)
    if path_y is not None:  # one stretch left out, as long as the barrier's chord
        (lost,) = m["coverage_lost"]
        assert lost["length_m"] == pytest.approx(_chord(posts[0], path_y), abs=0.12)
        assert lost["obstacle"]["at"] == pytest.approx([posts[0]["x"], posts[0]["y"]])


def test_a_post_that_cuts_the_field_in_two_leaves_out_the_half_out_of_reach(tmp_path):
    """A post 5 m wide across the middle of the field, too tall to fly over: every stretch
    of the coverage path on the start's side is flown, the half beyond is left out, each
    stretch said, and the flight ends where the path goes out of reach for good. What no
    flight can reach is not counted against it: completed."""
    post = {"x": 10.0, "y": 3.75, "radius": 5.0, "height": 5.0}
    outcome, m = _fly(tmp_path, [post])
    assert m["mission_completed"], m["failure"]
    assert m["detours"][-1]["action"] == "end"
    lost = m["coverage_lost"]
    assert lost and all(e["obstacle"]["index"] == 0 for e in lost)
    end = outcome.plan.waypoints.position[-1, :2]
    assert lost[-1]["to"] == pytest.approx(end, abs=0.05)  # the rest, to the path's end
    p = outcome.log["position"]
    assert (np.hypot(p[:, 0] - 10.0, p[:, 1] - 3.75) - 5.0).min() - RADIUS_M >= SAFETY_M - 0.01
    # The west half (x < 4.2, clear of the barrier) flown: every corridor's stretch there.
    tree = cKDTree(p[:, :2])
    for c in outcome.plan.path.corridors:
        line = np.asarray(c.centre)
        pts = np.concatenate([_along(a, b, 0.02) for a, b in zip(line[:-1], line[1:], strict=True)])
        west = pts[np.hypot(pts[:, 0] - 10.0, pts[:, 1] - 3.75) > 5.0 + BARRIER_M + 0.1]
        west = west[west[:, 0] < 10.0]
        if len(west):
            assert np.mean(tree.query(west)[0] <= 0.5 * c.width_m) > 0.97
    assert np.all(p[:, 0] < 10.0)  # never beyond the post


def test_a_top_the_lidar_has_not_seen_is_looked_at_before_going_round(tmp_path):
    """The realistic world (lidar, EKF): a 3 m post in a corridor, whose top the lidar's
    highest beam still hits from the flight's height: the vehicle climbs to the ceiling to
    look, sees the top, and goes round; completed, nothing touched."""
    posts = [{"x": 8.0, "y": 1.24, "radius": 0.2, "height": 3.0}]
    outcome, m = _fly(tmp_path, posts, "sensors: {model: realistic}\n")
    assert m["mission_completed"], m["failure"]
    actions = [d["action"] for d in m["detours"]]
    assert actions[0] == "look" and "route" in actions
    assert "its top seen" in next(d["detail"] for d in m["detours"] if d["action"] == "route")
    p = outcome.log["position"]
    assert p[:, 2].max() > 3.3  # it climbed to look
    assert _surface_distance(p, posts[0]).min() - RADIUS_M >= SAFETY_M - 0.01


def test_the_paper_apf_alone_cannot_pass_what_the_search_does(tmp_path):
    """detour: none is the paper's APF alone: the tall post in a corridor that the search
    takes the vehicle round ends its flight, reported as blocking the corridor."""
    posts = [{"x": 8.0, "y": 1.24, "radius": 0.2, "height": 3.0}]
    outcome, m = _fly(tmp_path, posts, "replanner: {detour: none}\n")
    assert not m["mission_completed"] and "blocks the corridor" in m["failure"]
    assert m["detours"] == [] and m["coverage_lost"] == []
