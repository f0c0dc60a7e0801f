"""Issue 5: the improved APF re-planner, alone (the paper's particle test) and in closed loop."""

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest
from fields import flat_rectangle_mission
from scipy.linalg import expm

from drake_gnc.config import ReplannerConfig, load_mission
from drake_gnc.errors import FlightError
from drake_gnc.outputs.flight_folder import fly
from drake_gnc.outputs.metrics import corridor_excursion_m
from drake_gnc.planning.plan import plan_mission
from drake_gnc.planning.replanner import (
    ChainFilter,
    Mode,
    Way,
    apf_velocity,
    plan_episode,
    run_particle,
)
from drake_gnc.sim.diagram import build_closed_loop
from drake_gnc.sim.flight import Flight, collect_log, simulate
from drake_gnc.systems.replanner import RangeSensor
from drake_gnc.world.obstacles import (
    UNSEEN_TOP_HEIGHT_M,
    Obstacle,
    cylinder_distance,
    obstacle_clearance_m,
)

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
FLAT = ROOT / "maps" / "flat_rectangle"
# Flat field: corridors' centre lines at y = 1.25, 3.75, 6.25 between rows at 0, 2.5, 5, 7.5
# (x in [2, 18]); the inflated free corridor is 0.65 m either side of a centre line.
# The airframe's 0.435 m radius plus the 0.3 m safety radius leave its centre a 0.43 m band
# in each corridor: a tall obstacle leaves room beside it only close to a row.
THREE = """
  - {x: 8.0, y: 1.25, radius: 0.2, height: 1.5}    # dead centre, low: flown over
  - {x: 12.0, y: 4.55, radius: 0.1, height: 4.0}   # off centre, too tall: passed beside
  - {x: 17.0, y: 6.25, radius: 0.2, height: 1.0}   # near a row's end
"""
BARRIER = 0.435 + 0.3 + ReplannerConfig().clearance_m  # kept from obstacle surfaces


def scenario(tmp_path, obstacles, extra=""):
    d = tmp_path / "sc"
    shutil.copytree(FLAT, d)
    text = (FLAT / "mission.yaml").read_text() + extra + "obstacles:" + obstacles
    (d / "mission.yaml").write_text(text)
    return d / "mission.yaml"


@pytest.fixture(scope="module")
def flat_plan():
    return plan_mission(load_mission(FLAT / "mission.yaml"))


def _surface(c):
    """Dense samples of a cylinder's side and top: the nearest one approximates a distance."""
    h = c.top - c.base
    th, z = np.meshgrid(np.linspace(0, 2 * np.pi, 400), np.linspace(0, h, 120))
    side = np.column_stack(
        [
            c.x + c.radius * np.cos(th.ravel()),
            c.y + c.radius * np.sin(th.ravel()),
            c.base + z.ravel(),
        ]
    )
    rr, tt = np.meshgrid(np.linspace(0, c.radius, 60), np.linspace(0, 2 * np.pi, 200))
    r, t = rr.ravel(), tt.ravel()
    top = np.column_stack([c.x + r * np.cos(t), c.y + r * np.sin(t), np.full(r.size, c.top)])
    return np.vstack([side, top])


def _outside(p, c):
    return np.hypot(p[0] - c.x, p[1] - c.y) >= c.radius or p[2] >= c.top


def test_cylinder_distance_against_brute_force():
    c = Obstacle(1.0, 2.0, 0.5, 3.0)
    surface = _surface(c)
    rng = np.random.default_rng(0)
    for _ in range(40):
        p = rng.uniform([-2, -1, 0.5], [4, 5, 6])
        if not _outside(p, c):
            continue
        d, grad = cylinder_distance(p, c)
        brute = np.linalg.norm(surface - p, axis=1).min()
        assert d == pytest.approx(brute, abs=0.02)
        # The gradient points away: moving along it increases the distance at unit rate.
        d2, _ = cylinder_distance(p + 1e-4 * np.array(grad), c)
        assert (d2 - d) / 1e-4 == pytest.approx(1.0, abs=1e-3)


def test_range_sensor_is_the_distance_to_each_surface():
    """The range sensor system, fed a whole plant state, against the sampled surfaces."""
    cs = [Obstacle(8.0, 1.25, 0.2, 1.5), Obstacle(12.0, 4.1, 0.15, 3.7, base=0.3)]
    surfaces = [_surface(c) for c in cs]
    sensor = RangeSensor(cs)
    ctx = sensor.CreateDefaultContext()
    rng = np.random.default_rng(4)
    for p in np.c_[rng.uniform(6, 14, 40), rng.uniform(0, 6, 40), rng.uniform(0.5, 5, 40)]:
        if not all(_outside(p, c) for c in cs):
            continue
        q = rng.normal(size=4)
        x = np.concatenate([q / np.linalg.norm(q), p, rng.normal(size=6)])  # attitude, rates
        sensor.GetInputPort("plant_state").FixValue(ctx, x)
        sensed = sensor.GetOutputPort("sensed").Eval(ctx)
        assert sensed.obstacles == tuple(cs)  # the paper's: the true ones
        got = sensed.ranges
        brute = [np.linalg.norm(sf - p, axis=1).min() for sf in surfaces]
        np.testing.assert_allclose(got, brute, atol=0.02)


@pytest.mark.parametrize(
    "obstacle,way",
    [
        (Obstacle(8.0, 1.25, 0.2, 1.5), Way.OVER),  # dead centre: the collinear minimum
        # Too tall, against either row: the airframe (0.87 m across) passes on the far side.
        (Obstacle(8.0, 2.05, 0.1, 5.0), Way.BESIDE),
        (Obstacle(8.0, 0.45, 0.1, 5.0), Way.BESIDE),
    ],
)
def test_particle_passes_cylinders_in_the_flat_field(flat_plan, obstacle, way):
    """The paper's test: the re-planner's field alone moves a point around the cylinder."""
    cfg = ReplannerConfig()
    start, target = (5.0, 1.25, 2.0), (17.9, 1.25, 2.0)
    ep = plan_episode(flat_plan.field, obstacle, start, (1.0, 0.0), 3.5, cfg, BARRIER)
    assert ep.mode == Mode.AVOIDING and ep.way == way
    path = run_particle(start, target, [obstacle], ep, cfg)
    assert np.linalg.norm(path[-1] - target) < 1e-3  # reached, no stall
    clear = obstacle_clearance_m([obstacle], path)
    assert clear.min() >= BARRIER - 0.01
    assert corridor_excursion_m(flat_plan.field, path[:, :2]).max() == 0.0
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / 0.002
    assert speed.max() <= cfg.max_speed_m_s + 1e-9
    if way == Way.OVER:
        assert path[:, 2].max() > obstacle.top + BARRIER - 0.01


def test_blocked_corridor_is_reported_not_crashed(flat_plan):
    cfg = ReplannerConfig()
    wide = Obstacle(8.0, 1.25, 0.5, 5.0)
    ep = plan_episode(flat_plan.field, wide, (5.0, 1.25, 2.0), (1.0, 0.0), 3.5, cfg, BARRIER)
    assert ep.mode == Mode.BLOCKED and ep.way is None and "no room beside it" in ep.reason
    assert "too tall to fly over (top 5.00 m" in ep.reason
    # Perception's cylinder whose top no beam has seen: said so, not as a 1 km top.
    unseen = dataclasses.replace(wide, height=UNSEEN_TOP_HEIGHT_M)
    ep = plan_episode(flat_plan.field, unseen, (5.0, 1.25, 2.0), (1.0, 0.0), 3.5, cfg, BARRIER)
    assert ep.mode == Mode.BLOCKED and "its top unseen" in ep.reason
    assert "1000" not in ep.reason and "no room beside it" in ep.reason


@pytest.fixture(scope="module")
def three_cylinders(tmp_path_factory):
    mission = scenario(tmp_path_factory.mktemp("three"), THREE)
    res = fly(mission, mission.parent / "out")
    return res, np.load(res.out / "log.npz"), plan_mission(load_mission(mission))


def test_closed_loop_three_cylinders(three_cylinders):
    res, log, plan = three_cylinders
    m = res.metrics
    assert m["mission_completed"], m["failure"]
    assert m["min_obstacle_clearance_m"] >= BARRIER - 0.05
    assert m["min_airframe_clearance_m"] > 0.0
    assert m["max_corridor_excursion_m"] == 0.0  # the airframe never within 0.3 m of a row
    assert m["final_waypoint_error_m"] < 0.05
    assert m["coverage_fraction"] > 0.97
    # Every main segment still flown: most of its centre line within 0.3 m of the flight.
    xy = log["position"][:, :2]
    for a, b in plan.path.main_segments:
        pts = a + (b - a) * np.linspace(0, 1, 60)[:, None]
        d = np.min(np.linalg.norm(pts[:, None] - xy[None, ::20], axis=2), axis=1)
        assert np.mean(d < 0.3) > 0.8
    # Every obstacle was passed at its barrier (one may join a running episode), in more than
    # one episode, and the flight took longer.
    for c in plan.obstacles():
        clear = min(cylinder_distance(p, c)[0] for p in log["position"][::5])
        assert clear >= BARRIER - 0.05
    assert len(set(np.unique(log["replanner_obstacle"])) - {-1}) >= 2
    assert m["flight_time_s"] > plan.trajectory.t_final
    # The reference the controller tracked: continuous (a jump would show as a step far
    # above v dt at 2 ms), and the vehicle tracked it within the paper's bar.
    steps = np.linalg.norm(np.diff(log["reference_position"], axis=0), axis=1)
    assert steps.max() < 1.5 * 0.002 * 1.2
    dv = np.linalg.norm(np.diff(log["reference_velocity"], axis=0), axis=1)
    assert dv.max() < 0.002 * 2.0
    assert m["max_position_error_m"] < 0.01
    active = log["replanner_active"]
    assert active.any() and not active[-1]
    # Within the re-planner's limits while it drives: its acceleration at most max_accel; its
    # speed at most max_speed once the motion inherited from the global trajectory (which
    # leaves corners faster than cruise) has died out, two filter lags after the start, and
    # never above the global trajectory's own peak.
    cfg = plan.mission.replanner
    avoiding = log["replanner_mode"] == Mode.AVOIDING
    speed = np.linalg.norm(log["reference_velocity"], axis=1)
    accel = np.linalg.norm(log["reference_acceleration"], axis=1)
    assert accel[avoiding].max() <= cfg.max_accel_m_s2
    starts = np.flatnonzero(np.diff(avoiding.astype(int)) == 1) + 1
    ends = np.flatnonzero(np.diff(avoiding.astype(int)) == -1) + 1
    lag = 5.0 * 0.39 * cfg.max_speed_m_s / cfg.max_accel_m_s2  # 5 / w of the chain filter
    dense = np.linspace(plan.trajectory.t0, plan.trajectory.t_final, 50_000)
    v_global = np.linalg.norm(plan.reference.evaluate(dense, slice(3, 6)), axis=1).max()
    t = log["t"]
    for a, b in zip(starts, ends, strict=True):
        assert speed[a:b].max() <= v_global
        late = (t[a:b] - t[a]) > 2 * lag
        assert speed[a:b][late].max() <= cfg.max_speed_m_s + 1e-3


def test_report_shows_the_replanning(three_cylinders):
    res, _, _ = three_cylinders
    report = (res.out / "report.html").read_text()
    assert "Re-planning (Fig. 19)" in report
    assert json.loads((res.out / "metrics.json").read_text())["min_obstacle_clearance_m"] > 0.3


def test_nothing_sensed_passes_the_global_reference_exactly(tmp_path):
    far = "\n  - {x: 1.0, y: 9.8, radius: 0.05, height: 1.0}\n"
    mission = scenario(tmp_path, far, extra="replanner: {d_det: 0.3}\n")
    plan = plan_mission(load_mission(mission))
    loop = build_closed_loop(plan)
    assert loop.replanner is not None
    log, _ = simulate(loop, seed=0, t_final=40.0)
    assert not log["replanner_active"].any()
    # The global trajectory's position polynomials, as Drake evaluates them, built here from
    # the generator's own Taylor coefficients.
    from pydrake.polynomial import Polynomial
    from pydrake.trajectories import PiecewisePolynomial

    c = plan.trajectory.taylor_coefficients()
    polys = [np.array([[Polynomial(c[k, :, a])] for a in range(3)]) for k in range(len(c))]
    pp = PiecewisePolynomial(polys, list(map(float, plan.trajectory.knots)))
    expect = np.array([pp.value(t)[:, 0] for t in log["t"]])
    np.testing.assert_array_equal(log["reference_position"], expect)


PAPER_APF = "replanner: {detour: none}\n"  # the paper's APF alone, no search above it


def test_blocking_obstacle_ends_the_flight_with_a_report(tmp_path):
    """The paper's APF alone (detour: none): a post too tall and too wide to pass ends the
    flight, stopped short of it, with the reason."""
    wall = "\n  - {x: 9.0, y: 1.25, radius: 0.5, height: 5.0}\n"
    mission = scenario(tmp_path, wall, PAPER_APF)
    res = fly(mission, tmp_path / "out")
    m = res.metrics
    assert m["mission_completed"] is False
    assert "blocks the corridor" in m["failure"] and "(9.00, 1.25)" in m["failure"]
    # The reason itself: the CLI and the report say "mission not completed" before it.
    assert m["failure"].startswith("obstacle 0 at (9.00, 1.25) m blocks the corridor")
    assert m["min_obstacle_clearance_m"] > 0.3  # it stopped short
    report = (tmp_path / "out" / "report.html").read_text()
    assert "NOT completed" in report and "blocks the corridor" in report


def test_blocking_obstacle_raises_flight_error_in_simulate(tmp_path):
    wall = "\n  - {x: 9.0, y: 1.25, radius: 0.5, height: 5.0}\n"
    plan = plan_mission(load_mission(scenario(tmp_path, wall, PAPER_APF)))
    with pytest.raises(FlightError, match="blocks the corridor"):
        simulate(build_closed_loop(plan), seed=0)


def test_apf_target_is_the_minimum(flat_plan):
    """At the target the field vanishes (the improved repulsion's d^n factor)."""
    cfg = dataclasses.replace(ReplannerConfig(), d_o_m=3.0)
    c = Obstacle(8.0, 1.25, 0.2, 1.5)
    ep = plan_episode(flat_plan.field, c, (5.0, 1.25, 2.0), (1.0, 0.0), 3.5, cfg, BARRIER)
    target = (9.2, 1.25, 2.0)  # inside the obstacle's influence
    v = apf_velocity(target, target, [c], ep, cfg)
    assert np.linalg.norm(v) < 1e-12
    assert flat_plan.obstacles() == []


def test_chain_segment_is_the_filters_exact_response():
    """A segment against the matrix exponential of w^5 / (s + w)^5 (its companion form, built
    here from the binomial expansion) driven by a carrot moving at constant velocity."""
    cfg = ReplannerConfig()
    L = 0.02
    f = ChainFilter(cfg.max_speed_m_s, cfg.max_accel_m_s2, L)
    w = f.w
    A = np.zeros((7, 7))
    A[:4, 1:5] = np.eye(4)
    A[4, :5] = [-math.comb(5, k) * w ** (5 - k) for k in range(5)]
    A[4, 5], A[5, 6] = w**5, 1.0
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, c, v = rng.normal(size=15), rng.normal(size=3), rng.normal(size=3)
        coeffs, end = f.segment(x, c, v)
        m = np.arange(coeffs.shape[1])
        for tau in (0.0, 0.0071, L):
            got = coeffs @ tau**m
            for ax in range(3):
                z = expm(A * tau) @ np.r_[x[ax::3], c[ax], v[ax]]
                np.testing.assert_allclose(got[ax::3], z[:5], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(end, coeffs @ L**m, rtol=1e-14, atol=1e-14)
    # Each row is the derivative of the one three above it (position ... snap).
    d = coeffs[:, 1:] * np.arange(1, coeffs.shape[1])
    np.testing.assert_allclose(d[:12, : coeffs.shape[1] - 2], coeffs[3:, : coeffs.shape[1] - 2])


def test_replanning_does_not_depend_on_drakes_cache(tmp_path):
    """The re-planner's output is computed from its state and the time: the flight (through an
    episode's start, merge and hand-back) is the same, to the bit, with Drake's caching
    disabled; and the same diagram simulated again starts from the global trajectory again."""
    plan = plan_mission(load_mission(scenario(tmp_path, THREE)))
    loop = build_closed_loop(plan)
    logs = [simulate(loop, seed=0, t_final=66.0, caching=c)[0] for c in (True, False)]
    modes = logs[0]["replanner_mode"]
    assert {Mode.AVOIDING, Mode.MERGING, Mode.RESUMED} <= set(modes.tolist())
    for key in ("position", "reference_position", "reference_acceleration", "thrust"):
        np.testing.assert_array_equal(logs[0][key], logs[1][key])


def _same_flight(a, b):
    for key in ("position", "quaternion_wxyz", "reference_position", "thrust", "replanner_mode"):
        np.testing.assert_array_equal(a[key], b[key])


def test_one_diagram_runs_two_flights_side_by_side_and_a_clone_continues(tmp_path):
    """All per-simulation state is in the Context: two flights of one diagram (seeds 0 and 1)
    advanced alternately, chunk by chunk, are each the same to the bit as the flight simulated
    alone; a Context cloned during an episode continues as the original does."""
    plan = plan_mission(load_mission(scenario(tmp_path, THREE)))
    loop = build_closed_loop(plan)
    T = 45.0
    alone = [simulate(loop, seed=s, t_final=T)[0] for s in (0, 1)]
    assert Mode.AVOIDING in set(alone[0]["replanner_mode"].tolist())
    flights = [Flight(loop, seed=s) for s in (0, 1)]
    end = round(T / loop.period)
    for m in range(0, end + 1, 173):  # chunks that don't fall on the re-planner's updates
        for f in flights:
            f.advance(min(m, end))
    for f in flights:
        f.advance(end)
    for f, a in zip(flights, alone, strict=True):
        _same_flight(collect_log(loop, f.context), a)
    # Cloned in the middle of the first episode, and both continued.
    original = Flight(loop, seed=0)
    start = np.flatnonzero(alone[0]["replanner_mode"] == Mode.AVOIDING)[0]
    original.advance(start + 300)
    assert original.planner_state().mode == Mode.AVOIDING
    clone = original.clone()
    for f in (original, clone):
        f.advance(end)
        _same_flight(collect_log(loop, f.context), alone[0])


def test_status_read_at_every_sample_is_the_state_before_that_update(tmp_path):
    """The re-planner's status is logged at its own 50 Hz and read out at the controller's
    samples: at each sample, the state the re-planner had just before that instant's update
    (advancing to a tick stops before its updates)."""
    plan = plan_mission(load_mission(scenario(tmp_path, THREE)))
    loop = build_closed_loop(plan)
    flight = Flight(loop, seed=0)
    end = round(36.01 / loop.period)
    modes, shifts = [], []
    for m in range(end + 1):
        flight.advance(m)
        state = flight.planner_state()
        modes.append(int(state.mode))
        shifts.append(state.shift_s)
    log = collect_log(loop, flight.context)
    assert {0, 1} <= set(modes)  # an episode started
    np.testing.assert_array_equal(log["replanner_mode"], modes)
    np.testing.assert_array_equal(log["replanner_time_shift_s"], shifts)


def test_step_is_pure_and_needs_no_drake(flat_plan):
    """The mode machine alone, on numbers: an obstacle sensed ahead starts an episode; the
    state given to `step` is left as it was; the same state and ranges give the same result;
    the reference it plays starts where the global one is and stays continuous."""
    from drake_gnc.planning.replanner import (
        ReplannerSetup,
        Sensed,
        initial_state,
        reference_at,
        step,
    )

    plan, cfg = flat_plan, ReplannerConfig()
    ob = Obstacle(8.0, 1.25, 0.2, 1.5)
    w = plan.waypoints
    setup = ReplannerSetup.build(
        plan.field, plan.trajectory, w.t[w.corner.astype(bool)], 2.0, BARRIER, cfg, 0.02
    )
    s0 = initial_state(setup)
    g = setup.global_reference
    t = next(t for t in np.arange(0.0, 60.0, 0.02) if math.dist(g.values(t)[:2], (8.0, 1.25)) < 2.0)
    ranges = Sensed((ob,), (cylinder_distance(g.values(t)[:3], ob)[0],))
    s1 = step(setup, s0, ranges, t)
    assert s0 == initial_state(setup)
    assert s1.mode == Mode.AVOIDING and s1.episode.way == Way.OVER and s1.episodes == 1
    assert step(setup, s0, ranges, t).chain_end == s1.chain_end
    np.testing.assert_allclose(reference_at(setup, s1, t), g.values(t), atol=1e-12)
    s, prev = s1, reference_at(setup, s1, t)
    for k in range(1, 200):
        tk = t + 0.02 * k
        here = reference_at(setup, s, tk)  # the end of the segment playing
        s = step(setup, s, Sensed((ob,), (cylinder_distance(here[:3], ob)[0],)), tk)
        np.testing.assert_allclose(reference_at(setup, s, tk), here, atol=1e-9)
        assert np.linalg.norm(here[:3] - prev[:3]) < 0.02 * 1.01 * cfg.max_speed_m_s + 1e-9
        prev = here


def test_threat_test_is_the_distance_of_every_sample(flat_plan):
    """The vectorised distances (threat test, obstacle clearance) against `cylinder_distance`
    sample by sample."""
    from drake_gnc.planning.replanner import ReplannerSetup, _threatens
    from drake_gnc.world.obstacles import surface_distances

    w = flat_plan.waypoints
    obs = [Obstacle(8.0, 1.25, 0.2, 1.5), Obstacle(12.0, 4.1, 0.15, 3.7, base=0.3)]
    setup = ReplannerSetup.build(
        flat_plan.field, flat_plan.trajectory, w.t[w.corner.astype(bool)], 2.0, BARRIER,
        ReplannerConfig(), 0.02,
    )  # fmt: skip
    rng = np.random.default_rng(7)
    for _ in range(200):
        path = rng.uniform([6, 0, 0], [14, 6, 5], (rng.integers(1, 9), 3))
        for c in obs:
            each = [cylinder_distance(q, c)[0] for q in path]
            np.testing.assert_allclose(surface_distances(path, c), each, rtol=0, atol=1e-12)
            assert _threatens(setup, c, path) == (min(each) < BARRIER)


def _trapezoid(tmp_path, obstacles):
    """An unshipped field: a trapezoid on a plane falling to the south-west, eight rows at
    -35 deg, 3 m headlands, S_p at a corner of the field (maps/make_maps.py writes it)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_maps", ROOT / "maps" / "make_maps.py")
    make_maps = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_maps)
    make_maps.write_scenario(
        "trapezoid",
        polygon=[(0, 0), (22, -3), (24, 9), (3, 13)],
        rows_theta_deg=-35.0,
        row_offsets=[1.5, 4.0, 6.5, 9.0, 11.5, 14.0, 16.5, 19.0],
        headland=3.0,
        slope=(-0.05, 0.09, 2.0),
        extra="obstacles:" + obstacles,
        root=tmp_path,
    )
    mission = tmp_path / "trapezoid" / "mission.yaml"
    text = mission.read_text().replace(
        "pointing_target: centroid", "pointing_target: [22, -2, 1.5]"
    )
    mission.write_text(text)
    return mission


def test_obstacle_on_the_path_just_before_a_corner_is_passed(tmp_path):
    """A tall post on the path 1.2 m before a corner, sensed at d_det (2.1 m) at cruise
    speed: where the filter's lag would put the carrot (about 2 m ahead) lies past the post,
    so the carrot starts pulled back outside the barrier and the chain brakes while the field
    takes it round. (Started at the lag's place, the airframe hit the post.) Checked from the
    log against the post itself."""
    posts = """
  - {x: 3.80, y: 6.98, radius: 0.1, height: 4.0}
"""
    mission = _trapezoid(tmp_path, posts)
    res = fly(mission, tmp_path / "out")
    m = res.metrics
    assert m["mission_completed"], m["failure"]
    log = np.load(res.out / "log.npz")
    plan = plan_mission(load_mission(mission))
    for c in plan.obstacles():
        clear = min(cylinder_distance(p, c)[0] for p in log["position"][::5])
        assert clear >= BARRIER - 0.05
    assert 0 in set(log["replanner_obstacle"].tolist())  # an episode for it
    assert m["max_position_error_m"] < 0.01


def test_room_is_the_signed_distance_to_the_inflated_free_space():
    """Room.signed_m against a brute-force distance between cell centres, and the confined
    velocity never leaves: random points and velocities near the edge."""
    from drake_gnc.planning.replanner import Room
    from drake_gnc.world.grid import OccupancyGrid

    rng = np.random.default_rng(3)
    free = np.ones((30, 40), bool)
    free[10:14, 5:35] = False  # a row
    free[:, :2] = False
    grid = OccupancyGrid(free, 0.1, np.array([-1.0, 2.0]))
    room = Room.build(grid)
    ii, jj = np.mgrid[0:32, 0:42]  # the padded grid: the map's edge is occupied
    pad = np.pad(free, 1, constant_values=False)
    occ = np.column_stack([ii[~pad], jj[~pad]]) - 1
    fr = np.column_stack([ii[pad], jj[pad]]) - 1
    for _ in range(200):
        i, j = rng.integers(0, 30), rng.integers(0, 40)
        x, y = grid.cell_centres(i, j)
        d, n = room.at((x, y))
        other = occ if free[i, j] else fr
        brute = np.hypot(*(other - (i, j)).T).min() * 0.1
        assert d == pytest.approx(brute if free[i, j] else -brute, abs=1e-9)
        v = rng.normal(size=3)
        cv = room.confine((x, y), v, 0.1)
        if d < 0.1:
            assert cv[0] * n[0] + cv[1] * n[1] >= -1e-12
        else:
            np.testing.assert_array_equal(cv, v)


def test_a_post_at_a_headland_turn_never_takes_the_airframe_out(tmp_path):
    """A post on the west headland's turn (a campaign's run): the detour's carrot, drawn past
    the corridor's end with no wall there, took the airframe onto the field's edge. Kept in
    the inflated free space, the flight touches nothing, whatever the re-planner makes of
    the post."""
    mission = flat_rectangle_mission(
        tmp_path / "sc",
        "seed: 845357\nobstacles: [{x: 1.225, y: 8.525, radius: 0.242169, height: 2.347656}]\n",
    )
    res = fly(mission, tmp_path / "out")
    m = res.metrics
    assert not (m["failure"] or "").startswith("collision"), m["failure"]
    assert m["min_airframe_clearance_m"] > 0.0


def test_a_post_at_the_corner_a_detour_must_reach_is_reported_at_once(tmp_path):
    """The paper's APF alone (detour: none): a post 0.16 m from the east headland's corner (a
    campaign's run): the corner lies within the barrier, where the carrot can never come, so
    the episode reports it when it starts instead of stalling 60 s beside it; nothing is
    touched."""
    mission = flat_rectangle_mission(
        tmp_path / "sc",
        "seed: 534761\nobstacles: [{x: 19.175, y: 6.075, radius: 0.201131, height: 2.195437}]\n"
        + PAPER_APF,
    )
    m = fly(mission, tmp_path / "out").metrics
    assert not m["mission_completed"]
    w = np.loadtxt(tmp_path / "out" / "waypoints.csv", delimiter=",", skiprows=1)
    corners = w[w[:, 10] == 1, 1:3]
    x, y = corners[np.argmin(np.hypot(corners[:, 0] - 19.175, corners[:, 1] - 6.075))]
    assert f"the corner at ({x:.2f}, {y:.2f}) m it must reach lies within" in m["failure"]
    log = np.load(tmp_path / "out" / "log.npz")
    mode, t = log["replanner_mode"], log["t"]
    sensed = t[np.argmax(mode != Mode.IDLE)]
    blocked = t[np.argmax(mode == Mode.BLOCKED)]
    # It stalled 60 s before (the flight ended at 141 s); now it ends as it finds out.
    assert blocked < sensed + 20.0 and m["flight_time_s"] < blocked + 3.0
    assert m["min_airframe_clearance_m"] > 0.0


def test_control_is_handed_back_at_rest_on_a_corner(three_cylinders):
    """Each time the re-planner hands back to the global trajectory (avoiding -> merging),
    its reference is at rest on a corner of the global path: within 2 cm of a way-point
    (waypoints, the plan's) and slower than 2 cm/s. Handed back early, the merge would
    start from a moving reference short of the corner."""
    _, log, plan = three_cylinders
    mode = log["replanner_mode"]
    k = np.flatnonzero((mode[:-1] == Mode.AVOIDING) & (mode[1:] == Mode.MERGING)) + 1
    assert len(k) >= 2  # the flight passed more than one obstacle
    corners = plan.waypoints.position
    for i in k:
        gap = np.linalg.norm(corners - log["reference_position"][i], axis=1).min()
        assert gap < 0.02, (log["t"][i], gap)
        assert np.linalg.norm(log["reference_velocity"][i]) < 0.02


@pytest.mark.parametrize("past_ceiling_m", [-0.01, 0.01])
def test_a_post_is_flown_over_exactly_when_it_fits_under_the_ceiling(flat_plan, past_ceiling_m):
    """The ceiling of a detour is altitude_agl + replanner.max_climb over the post's ground
    (2.0 + 1.5 m here). A post too wide to pass beside whose top plus the barrier comes 1 cm
    under it is flown over; 1 cm over it, it is not."""
    cfg = ReplannerConfig()
    ceiling = 2.0 + cfg.max_climb_m
    post = Obstacle(8.0, 1.25, 0.5, ceiling - BARRIER + past_ceiling_m)
    ep = plan_episode(flat_plan.field, post, (5.0, 1.25, 2.0), (1.0, 0.0), ceiling, cfg, BARRIER)
    if past_ceiling_m < 0:
        assert ep.mode == Mode.AVOIDING and ep.way == Way.OVER
    else:
        assert ep.mode == Mode.BLOCKED and "too tall to fly over" in ep.reason


def test_a_flight_over_a_post_stays_under_the_ceiling(tmp_path):
    """A post dead centre, too wide to pass beside, its top plus the barrier 2 cm under the
    ceiling (altitude_agl + max_climb = 3.5 m over the flat ground): the flight goes over it
    (its height reaches the post's top plus the barrier, to the tracking error) and never
    above the ceiling."""
    ceiling = 2.0 + ReplannerConfig().max_climb_m
    height = ceiling - BARRIER - 0.02
    mission = scenario(tmp_path, f"\n  - {{x: 8.0, y: 1.25, radius: 0.5, height: {height!r}}}\n")
    res = fly(mission, tmp_path / "out", t_final=45.0)
    log = np.load(res.out / "log.npz")
    p = log["position"]
    near = np.hypot(p[:, 0] - 8.0, p[:, 1] - 1.25) < 0.5
    assert near.any()  # it passed over the post, not round it
    terrain = plan_mission(load_mission(mission)).field.terrain
    top = (p[:, 2] - terrain.height(p[:, 0], p[:, 1])).max()  # over the ground
    assert height + BARRIER - 0.01 < top <= ceiling + 0.005
    assert res.metrics["min_airframe_clearance_m"] > 0.0
