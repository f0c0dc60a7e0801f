"""Issue 11: a verdict that is true. Each rule against independent truth; flights that break
it end with the reason; the mixer, the heading, the event grid, exit codes and interrupts."""

import json
import math
import shutil
import signal
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from processes import start_fly

from drake_gnc import cli
from drake_gnc.config import load_mission
from drake_gnc.errors import FlightError
from drake_gnc.outputs.flight_folder import fly
from drake_gnc.outputs.metrics import corridor_excursion_m
from drake_gnc.planning.plan import plan_mission
from drake_gnc.planning.waypoints import make_waypoints
from drake_gnc.sim.diagram import HORIZON_TICKS, build_closed_loop, tick_period
from drake_gnc.sim.flight import simulate
from drake_gnc.sim.stability import hover_trajectory
from drake_gnc.sim.verdict import FlightChecks, Surroundings, evidence, surroundings
from drake_gnc.systems.controller import (
    allocate,
    bearing,
    desired_attitude,
    heading_profile,
    make_gains,
)
from drake_gnc.world.dem import Terrain
from drake_gnc.world.grid import OccupancyGrid
from drake_gnc.world.obstacles import Obstacle

ROOT = Path(__file__).resolve().parents[1]
FLAT = ROOT / "maps" / "flat_rectangle"


@pytest.fixture(scope="module")
def flat_plan():
    return plan_mission(load_mission(FLAT / "mission.yaml"))


def scenario(tmp_path, text):
    d = tmp_path / "sc"
    shutil.copytree(FLAT, d)
    (d / "mission.yaml").write_text("map: ogm.yaml\ndem: dem.tif\n" + text)
    return d / "mission.yaml"


# --- the mixer ----------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(
    f=st.floats(-20.0, 200.0),
    tx=st.floats(-20.0, 20.0),
    ty=st.floats(-20.0, 20.0),
    tz=st.floats(-5.0, 5.0),
)
def test_mixer_stays_within_the_rotors_and_gives_up_yaw_first(flat_plan, f, tx, ty, tz):
    m = flat_plan.mission
    g = make_gains(m.vehicle, m.controller, m.sensors, flat_plan.pointing_target(), -0.5 * math.pi)
    M = np.array(g.allocation)
    u, exact = allocate(g, f, (tx, ty, tz))
    u = np.array(u)
    top = g.rotor_max_thrust
    assert np.all(u >= -1e-9) and np.all(u <= top + 1e-9)
    ideal = np.linalg.solve(M, [f, tx, ty, tz])
    given_ = M @ u
    if np.all(ideal >= 1e-9) and np.all(ideal <= top - 1e-9):  # feasible: all of it, exactly
        assert exact
    if exact:  # feasible, or on the range's edge to round-off: all of it was given
        assert np.all(ideal >= -1e-9) and np.all(ideal <= top + 1e-9)
        np.testing.assert_allclose(given_, [f, tx, ty, tz], atol=1e-9)
        return
    # Without yaw, is thrust + roll/pitch feasible? Then those are kept to the digit.
    no_yaw = np.linalg.solve(M, [f, tx, ty, 0.0])
    if np.all(no_yaw >= -1e-12) and np.all(no_yaw <= top + 1e-12):
        np.testing.assert_allclose(given_[:3], [f, tx, ty], atol=1e-9)
        assert abs(given_[3]) <= abs(tz) + 1e-9 and given_[3] * tz >= -1e-12
        return
    assert abs(given_[3]) < 1e-9  # yaw given up first
    share = np.linalg.solve(M, [0.0, tx, ty, 0.0])
    if share.max() - share.min() <= top:  # some collective fits the whole roll/pitch torque
        np.testing.assert_allclose(given_[1:3], [tx, ty], atol=1e-9)
    else:  # scaled together: the torque keeps its axis
        k = given_[1] / tx if abs(tx) > abs(ty) else given_[2] / ty
        assert 0.0 <= k < 1.0
        np.testing.assert_allclose(given_[1:3], [k * tx, k * ty], atol=1e-9)


# --- the heading -------------------------------------------------------------------------


def _pass(offset, sp_z=0.0, speed=1.0, alt=2.0, dt=0.002, length=16.0):
    """A straight pass along x at `alt` past S_p at lateral `offset`: the reference as rows of
    position, velocity, acceleration, jerk, snap (a constant-speed leg)."""
    t = np.arange(0.0, length / speed, dt)
    ref = np.zeros((len(t), 15))
    ref[:, 0] = -0.5 * length + speed * t
    ref[:, 1] = -offset
    ref[:, 2] = alt
    ref[:, 3] = speed
    return ref


def test_heading_sweep_has_no_singular_point(flat_plan):
    """Passes at lateral offsets from S_p across +-3 m in 1 cm steps (at 2 m, 1 m/s): the
    commanded yaw rate never exceeds 1 rad/s and the yaw torque the commanded attitude asks
    (J_zz Omega_d,z' plus the gyroscopic part) stays inside what the rotors give at hover.
    The memoryless law of before asked up to 6000 N m in this sweep."""
    m = flat_plan.mission
    g = make_gains(m.vehicle, m.controller, m.sensors, (0.0, 0.0, 0.0), -0.5 * math.pi)
    J = np.array(m.vehicle.inertia_kg_m2)
    hover = 0.25 * m.vehicle.mass_kg * m.vehicle.gravity_m_s2
    yaw_capacity = 4 * m.vehicle.moment_ratio_m * min(hover, m.vehicle.rotor_max_thrust_n - hover)
    worst_rate = worst_torque = 0.0
    for offset in np.arange(-3.0, 3.0 + 1e-9, 0.01):
        ref = _pass(offset, dt=0.01)
        H = heading_profile(g, ref, 0.01)
        for y, h in zip(ref[::5], H[::5], strict=True):
            _, _, W, dW = desired_attitude(g, y[:3], y[3:6], y, h, np.zeros(3))
            worst_rate = max(worst_rate, abs(W[2]))
            gyro = (J[1] - J[0]) * W[0] * W[1]
            worst_torque = max(worst_torque, abs(J[2] * dW[2] + gyro))
    assert worst_rate <= m.controller.max_yaw_rate_rad_s + 1e-9
    assert worst_torque < 0.5 * yaw_capacity


def test_heading_points_at_the_target_away_from_it(flat_plan):
    """Far from S_p the commanded b2d lies in the vertical plane through S_p (the paper's
    pointing), once the heading has caught up."""
    m = flat_plan.mission
    g = make_gains(m.vehicle, m.controller, m.sensors, (0.0, 0.0, 0.0), -0.5 * math.pi)
    ref = _pass(6.0, dt=0.01, length=30.0)
    H = heading_profile(g, ref, 0.01)
    for y, h in list(zip(ref, H, strict=True))[::100]:
        psi, _, weight = bearing(g, y[:3], y[3:6])
        assert weight == 1.0
        b2 = np.array(desired_attitude(g, y[:3], y[3:6], y, h, np.zeros(3))[1][1])
        s = -y[:2] / np.linalg.norm(y[:2])
        assert b2[:2] @ s / np.linalg.norm(b2[:2]) > math.cos(math.radians(1.0))


@pytest.mark.parametrize("offset", [0.40, 0.44, 0.48])
def test_pointing_target_beside_a_pass_is_flown_with_small_yaw_torque(tmp_path, offset):
    """The issue's case: S_p moved across the rows from under a pass (yaw torques of 10 to
    6000 N m before); now completed with the yaw torque far inside the rotors' reach."""
    cx, cy = 10.0, 3.75  # under the pass along y = 3.75
    mission = scenario(tmp_path, f"pointing_target: [{cx}, {cy + offset}, 0.0]\n")
    res = fly(mission, tmp_path / "out")
    m = res.metrics
    assert m["mission_completed"], m["failure"]
    assert m["peak_torque_n_m"][2] < 0.5
    assert m["peak_yaw_rate_command_rad_s"] <= 1.0 + 1e-9
    lo, hi = m["rotor_thrust_demand_range_n"]
    assert lo >= 0.0 and hi <= 30.0


# --- what the airframe must not touch ----------------------------------------------------


def test_surroundings_against_brute_force():
    """Distances to the occupied squares against dense samples of their edges; to a cylinder
    against its sampled surface; to a sloped ground against the plane's normal distance."""
    rng = np.random.default_rng(3)
    free = rng.random((30, 40)) > 0.15
    grid = OccupancyGrid(free, 0.1, np.array([-1.0, 2.0]))

    class Field:
        pass

    def plane_height(x, y):
        return 0.1 * np.asarray(x) - 0.05 * np.asarray(y) + 0.3

    # A DEM of the plane (bilinear interpolation reproduces a plane exactly).
    xs, ys = np.arange(-2.0, 4.01, 0.5), np.arange(1.0, 6.01, 0.5)
    field = Field()
    field.grid = grid
    field.terrain = Terrain(plane_height(*np.meshgrid(xs, ys)), xs[0], ys[0], 0.5, 0.5)
    c = Obstacle(0.5, 3.0, 0.3, 1.0)
    sur = Surroundings(field, [c], 0.435)
    i, j = np.nonzero(~free)
    edge = np.linspace(-0.05, 0.05, 21)
    sq = []
    for x, y in zip(*grid.cell_centres(i, j), strict=True):
        for e in edge:
            sq += [(x + e, y - 0.05), (x + e, y + 0.05), (x - 0.05, y + e), (x + 0.05, y + e)]
    sq = np.array(sq)
    x0, x1, y0, y1 = grid.extent
    pts = np.column_stack([rng.uniform(x0, x1, 60), rng.uniform(y0, y1, 60)])
    pts = pts[grid.is_free(pts[:, 0], pts[:, 1])]
    brute = np.linalg.norm(sq[None] - pts[:, None], axis=2).min(axis=1)
    brute = np.minimum(
        brute,
        np.minimum.reduce([pts[:, 0] - x0, x1 - pts[:, 0], pts[:, 1] - y0, y1 - pts[:, 1]]),
    )
    np.testing.assert_allclose(sur.to_rows(pts), brute, atol=0.005)
    p = np.array([[1.2, 3.1, 0.5], [0.5, 3.0, 1.7], [0.0, 2.0, 1.5]])
    n = np.array([-0.1, 0.05, 1.0])
    plane = (p[:, 2] - plane_height(p[:, 0], p[:, 1])) / np.linalg.norm(n)
    np.testing.assert_allclose(sur.to_ground(p), plane, atol=1e-6)
    assert sur.to_obstacles(p)[1] == pytest.approx(0.7)  # 0.7 m above the top


def _checks(plan, loop):
    return FlightChecks.for_flight(plan, loop.mixer, surroundings(plan))


def test_flight_into_a_vine_row_ends_as_a_collision(flat_plan):
    """A hover reference at 2 m beside a row, the airframe's edge 5 cm into it."""
    p0 = flat_plan.waypoints.position[0].copy()
    row_edge_y = 0.3  # the row along y = 0 spans |y| <= 0.3 (x in [2, 18])
    start = np.array([5.0, row_edge_y + 0.435 - 0.05, p0[2]])
    ref = hover_trajectory(flat_plan, 3.0, at=start)
    loop = build_closed_loop(flat_plan, trajectory=ref)
    with pytest.raises(FlightError, match="touched a vine row"):
        simulate(loop, t_final=1.0, initial_position=start, checks=_checks(flat_plan, loop))


def test_flight_into_the_ground_ends_as_a_collision(flat_plan):
    p0 = flat_plan.waypoints.position[0].copy()
    p0[2] = 0.3  # the airframe (0.435 m) cuts 13.5 cm into the flat ground
    ref = hover_trajectory(flat_plan, 3.0)
    loop = build_closed_loop(flat_plan, trajectory=ref)
    with pytest.raises(FlightError, match="touched the ground"):
        simulate(loop, t_final=1.0, initial_position=p0, checks=_checks(flat_plan, loop))


def test_flight_into_an_obstacle_ends_as_a_collision(flat_plan):
    """An obstacle on the path that no re-planner sees (the checks know it; the diagram,
    built from the plan without obstacles, does not)."""
    w = flat_plan.waypoints.position
    obstacle = Obstacle(w[0, 0] + 3.0, w[0, 1], 0.2, 3.0)
    sur = Surroundings(flat_plan.field, [obstacle], flat_plan.mission.vehicle.radius_m)
    loop = build_closed_loop(flat_plan)
    checks = FlightChecks.for_flight(flat_plan, loop.mixer, sur)
    with pytest.raises(FlightError, match="touched an obstacle") as e:
        simulate(loop, t_final=20.0, checks=checks)
    # The flight up to it goes with the error, and ends at the sample that touched.
    log = e.value.log
    assert log["t"][-1] == e.value.t_s and f"t = {log['t'][-1]:.3f} s" in str(e.value)
    clear = sur.hull_clearance(log["position"])["obstacles"]
    assert clear[-1] < 0.0 and (clear[:-1] >= 0.0).all()


def test_checks_name_every_other_failure():
    """NaN, divergence, rotor limits, tracking and pointing limits on synthetic samples."""
    t = np.arange(10) * 1.0
    p = np.zeros((10, 3))
    cmd = np.tile([42.6, 0.0, 0.0, 0.0], (10, 1))
    b2 = np.tile([0.0, 1.0, 0.0], (10, 1))
    M = np.linalg.inv(
        np.array([[1, 1, 1, 1], [0, 0.3, 0, -0.3], [-0.3, 0, 0.3, 0], [0.02, -0.02, 0.02, -0.02]])
    )
    checks = FlightChecks(
        mixer=M,
        rotor_max_thrust_n=30.0,
        max_position_error_m=0.2,
        max_pointing_error_deg=10.0,
    )
    checks.check(t, p, p, cmd, b2, b2)  # all well
    bad = p.copy()
    bad[4, 1] = np.nan
    with pytest.raises(FlightError, match="NaN.*t = 4.000"):
        checks.check(t, bad, p, cmd, b2, b2)
    far = p.copy()
    far[3, 0] = 2.5
    with pytest.raises(FlightError, match="diverged.*t = 3.000"):
        checks.check(t, far, p, cmd, b2, b2)
    yaw = cmd.copy()
    yaw[7, 3] = 5.0  # 5 N m of yaw: a rotor would need negative thrust
    with pytest.raises(FlightError, match="rotor limit.*t = 7.000"):
        checks.check(t, p, p, yaw, b2, b2)
    off = p.copy()
    off[2:, 0] = 0.3  # before the 5 s transient it is allowed
    with pytest.raises(FlightError, match="tracking error 0.300.*t = 6.000"):
        checks.check(t, off, p, cmd, b2, b2)
    turned = b2.copy()
    turned[8] = [math.sin(0.3), math.cos(0.3), 0.0]  # 17 deg
    with pytest.raises(FlightError, match="pointing error 17.2.*t = 8.000"):
        checks.check(t, p, p, cmd, turned, b2)
    # Two rules broken in one chunk: the earlier sample is the failure, whichever rule it is.
    with pytest.raises(FlightError, match="tracking error.*t = 6.000") as e:
        checks.check(t, off, p, yaw, b2, b2)
    assert e.value.t_s == 6.0


@pytest.mark.parametrize("bound", ["lower", "upper"])
def test_the_rotors_range_is_judged_at_both_of_its_ends(flat_plan, bound):
    """A command whose rotor thrusts are exactly 0 N (or exactly the top) is within the rotors'
    range; a millionth of a newton past either end is a rotor-limit failure, in flight and in
    the report's evidence. The thrusts are chosen; the command is their (f, tau) through an
    allocation of arm 0.3 m and yaw ratio 0.02 m, so the mixer is that allocation's inverse."""
    top = 30.0
    allocation = np.array(
        [[1, 1, 1, 1], [0, 0.3, 0, -0.3], [-0.3, 0, 0.3, 0], [0.02, -0.02, 0.02, -0.02]], float
    )
    checks = FlightChecks(mixer=np.linalg.inv(allocation), rotor_max_thrust_n=top)
    edge = 0.0 if bound == "lower" else top
    step = -1e-6 if bound == "lower" else 1e-6
    t, p, b2 = np.arange(3.0), np.zeros((3, 3)), np.tile([0.0, 1.0, 0.0], (3, 1))

    def command(last_rotor_n):
        thrusts = np.array([[12.0, 14.0, 16.0, last_rotor_n]] * 3)
        return thrusts @ allocation.T

    checks.check(t, p, p, command(edge), b2, b2)  # at the end of the range: within it
    with pytest.raises(FlightError, match="rotor limit"):
        checks.check(t, p, p, command(edge + step), b2, b2)
    # The report's evidence judges the measured range against the mission's own top.
    rule = "every rotor's thrust demand within the rotors' range"
    edge = 0.0 if bound == "lower" else flat_plan.mission.vehicle.rotor_max_thrust_n
    for value, held in ((edge, True), (edge + step, False)):
        m = {"rotor_thrust_demand_range_n": [min(1.0, value), max(1.0, value)]}
        rows = {r[0]: r[3] for r in evidence(flat_plan.mission, m)}
        assert rows[rule] is held


def _with_posts(plan, *posts):
    """`plan` with the mission's obstacles replaced by `posts` (the path is the same: the
    planner never sees them)."""
    import dataclasses

    return dataclasses.replace(plan, mission=dataclasses.replace(plan.mission, obstacles=posts))


@pytest.mark.parametrize("past_ceiling_m", [-0.01, 0.01])
def test_what_no_flight_can_reach_is_the_barrier_of_a_post_too_tall(flat_plan, past_ceiling_m):
    """Two posts (r 0.2 m) in the first corridor (centre line y = 1.25 m), at x = 6 and 14 m.
    Their tops plus the barrier (vehicle.radius + safety_radius + replanner.clearance) 1 cm
    over the ceiling (altitude_agl + max_climb = 3.5 m): no flight reaches within the
    barrier of either (to a centimetre of it), nor the stretch of the corridor between them;
    the corridor beside them is reachable. 1 cm under the ceiling: nothing is blocked."""
    from drake_gnc.sim.verdict import truly_blocked

    m = flat_plan.mission
    barrier = flat_plan.barrier_m
    ceiling = m.altitude_agl_m + m.replanner.max_climb_m
    h = ceiling - barrier + past_ceiling_m
    plan = _with_posts(flat_plan, Obstacle(6.0, 1.25, 0.2, h), Obstacle(14.0, 1.25, 0.2, h))
    blocked = truly_blocked(plan)
    if past_ceiling_m < 0:
        assert blocked is None
        return
    reach = 0.2 + barrier
    points = np.array(
        [
            [6.0 - reach + 0.01, 1.25],  # inside the first post's barrier, the far side
            [6.0 - reach - 0.01, 1.25],  # just outside it, on the open side
            [10.0, 1.25],  # between the posts: cut off
            [13.0, 1.25],
            [10.0, 3.75],  # the next corridor
            [14.0 + reach + 0.01, 1.25],  # past the second post, on the open side
            [-50.0, -50.0],  # off the map, either side: no obstacle's doing
            [500.0, 500.0],
        ]
    )
    assert blocked(points).tolist() == [True, False, True, True, False, False, False, False]


@pytest.mark.parametrize("off_m", [-0.01, 0.01])
@pytest.mark.parametrize("past_ceiling_m", [-0.01, 0.01])
def test_a_draw_is_infeasible_exactly_when_a_post_too_tall_holds_the_start(
    flat_plan, off_m, past_ceiling_m
):
    """A post (r 0.2 m) beside the path's start, its barrier's edge `off_m` beyond the start
    (negative: the start inside), its top plus the barrier `past_ceiling_m` over the ceiling
    (altitude_agl + max_climb): infeasible only with the start inside and the post too tall,
    the message naming the start in the map frame and the post."""
    from drake_gnc.sim.verdict import infeasible_by_construction

    m = flat_plan.mission
    barrier = flat_plan.barrier_m
    h = m.altitude_agl_m + m.replanner.max_climb_m - barrier + past_ceiling_m
    x, y = flat_plan.path.vertices[0][:2]
    d = 0.2 + barrier + off_m  # the post's centre from the start, across the headland
    plan = _with_posts(flat_plan, Obstacle(6.0, 6.0, 0.2, 1.0), Obstacle(x, y - d, 0.2, h))
    why = infeasible_by_construction(plan)
    if off_m < 0 and past_ceiling_m > 0:
        at = plan.field.to_map(np.array([x, y]))
        assert why.startswith(f"the start ({at[0]:.2f}, {at[1]:.2f}) is within obstacle 1's")
    else:
        assert why is None


@pytest.mark.parametrize("past_height_m", [-0.01, 0.01])
def test_the_end_out_of_reach_begins_where_the_path_meets_the_posts_barrier(
    flat_plan, past_height_m
):
    """A post (r 0.2 m) on the last way-point, its top plus the barrier 1 cm over the flight's
    height (altitude_agl over its ground): the path's end is out of reach, and where that
    begins is the global path's last point outside the post's barrier, sampled every 20 ms
    (within 2 cm of the barrier, at the cruise speed). 1 cm under the flight's height, the
    path flies over it and the end is reachable."""
    from drake_gnc.sim.verdict import held_end

    end = flat_plan.waypoints.position[-1]
    h = flat_plan.mission.altitude_agl_m - flat_plan.barrier_m + past_height_m
    plan = _with_posts(flat_plan, Obstacle(float(end[0]), float(end[1]), 0.2, h))
    at = held_end(plan)
    if past_height_m < 0:
        assert at is None
        return
    reach = 0.2 + flat_plan.barrier_m
    gap = math.hypot(at[0] - end[0], at[1] - end[1])
    assert reach <= gap < reach + 0.021
    t = np.arange(0.0, plan.trajectory.t_final, 0.02)
    on_path = plan.trajectory.derivatives(t)[:, :3]
    assert np.linalg.norm(on_path - at, axis=1).min() < 1e-9  # a sample of the global path
    assert held_end(_with_posts(flat_plan, Obstacle(10.0, 3.75, 0.2, 5.0))) is None


def test_the_end_of_a_flight_is_judged_at_its_tolerances():
    """mission_failure on the whole log (docs/verdict.md): a flight ends within 0.1 m of its
    last way-point, or, when the rest of its path is out of reach, within 0.1 + 0.3 m of
    where that begins; no earlier than 10 ms before the trajectory's end (unless the end is
    out of reach); a contact the checks missed is a collision; a rule broken in flight
    stands whatever the rest."""
    from drake_gnc.sim.verdict import mission_failure

    clear = (0.2, 1.0, "rows")
    assert mission_failure(None, clear, 0.0999, 10.0, 10.0) is None
    assert mission_failure(None, clear, 0.1, 10.0, 10.0) == "ended 0.100 m from the last way-point"
    assert mission_failure(None, clear, 0.3999, 5.0, 10.0, held=True) is None
    assert "out of reach" in mission_failure(None, clear, 0.4, 5.0, 10.0, held=True)
    assert mission_failure(None, clear, 0.0, 9.991, 10.0) is None
    assert "before the mission's end" in mission_failure(None, clear, 0.0, 9.989, 10.0)
    touched = mission_failure(None, (-1e-6, 3.0, "obstacles"), 0.0, 10.0, 10.0)
    assert touched == "collision: the airframe touched an obstacle at t = 3.000 s"
    assert mission_failure(None, (0.0, 3.0, "ground"), 0.0, 10.0, 10.0) is None
    assert mission_failure("NaN at t = 2 s", clear, 5.0, 1.0, 10.0, 0.1, 0.95) == "NaN at t = 2 s"


def test_the_reports_evidence_judges_each_rule_at_its_limit(flat_plan):
    """The report's table (docs/verdict.md [evidence]) against the mission's own limits: each
    figure at its limit holds as the verdict holds it, and just past it does not; a figure
    not measured is "n/a" and neither."""
    import dataclasses

    mission = dataclasses.replace(flat_plan.mission, endurance_s=600.0)
    v = mission.verdict
    at = {
        "min_airframe_clearance_m": 1e-6,
        "rotor_thrust_demand_range_n": [0.0, mission.vehicle.rotor_max_thrust_n],
        "max_position_error_m": v.max_position_error_m,
        "max_pointing_error_deg": v.max_pointing_error_deg,
        "corridor_coverage_fraction": v.min_coverage,
        "final_waypoint_error_m": 0.0999,
        "sorties": [{"flight_time_s": 300.0}, {"flight_time_s": 600.0}],
    }
    past = {
        "min_airframe_clearance_m": 0.0,
        "rotor_thrust_demand_range_n": [0.0, mission.vehicle.rotor_max_thrust_n + 1e-6],
        "max_position_error_m": v.max_position_error_m + 1e-6,
        "max_pointing_error_deg": v.max_pointing_error_deg + 1e-6,
        "corridor_coverage_fraction": v.min_coverage - 1e-6,
        "final_waypoint_error_m": 0.1,
        "sorties": [{"flight_time_s": 600.1}],
    }
    held = [r[3] for r in evidence(mission, at)]
    assert held == [True] * 7
    assert [r[3] for r in evidence(mission, past)] == [False] * 7
    rows = evidence(mission, {})
    assert len(rows) == 6  # no sorties measured: no battery row
    assert all(r[2] == "n/a" and r[3] is None for r in rows)
    limits = [r[1] for r in evidence(mission, at)]
    assert limits[2] == f"<= {1e3 * v.max_position_error_m:g} mm"
    assert limits[4] == f">= {v.min_coverage:.0%}" and limits[6] == "<= 600 s"


def test_a_flights_checks_are_the_missions_own_limits(flat_plan):
    """FlightChecks.for_flight judges by the mission's verdict limits and rotors, not the
    defaults: with limits of 0.05 m, 3 deg and rotors of 9 N, a tracking error of 0.0501 m,
    a pointing error of 3.01 deg or a rotor asked for 9.001 N each ends the flight, and
    0.0499 m, 2.99 deg, 8.999 N do not."""
    import dataclasses

    from drake_gnc.sim.verdict import FlightChecks

    m = flat_plan.mission
    mission = dataclasses.replace(
        m,
        verdict=dataclasses.replace(
            m.verdict, max_position_error_m=0.05, max_pointing_error_deg=3.0
        ),
        vehicle=dataclasses.replace(m.vehicle, rotor_max_thrust_n=9.0),
    )
    plan = dataclasses.replace(flat_plan, mission=mission)
    checks = FlightChecks.for_flight(plan, np.eye(4), None)  # the mixer: thrusts = (f, tau)
    t, p, b2 = np.array([6.0]), np.zeros((1, 3)), np.array([[0.0, 1.0, 0.0]])

    def flies(error_m=0.0, turn_deg=0.0, rotor_n=1.0):
        ref = p + [error_m, 0.0, 0.0]
        a = math.radians(turn_deg)
        try:
            checks.check(
                t, p, ref, np.array([[rotor_n, 1, 1, 1]]), b2, [[math.sin(a), math.cos(a), 0]]
            )
        except FlightError:
            return False
        return True

    assert flies(0.0499) and not flies(0.0501)
    assert flies(turn_deg=2.99) and not flies(turn_deg=3.01)
    assert flies(rotor_n=8.999) and not flies(rotor_n=9.001)


def test_corridor_excursion_and_coverage_can_fail(flat_plan):
    """A point 0.2 m into an inflated row measures 0.2 m (to a cell); a path along one
    corridor covers about a fifth of the field."""
    from drake_gnc.planning.isoa import coverage_fraction

    inflation = flat_plan.field.inflation_m
    y_in = 0.3 + inflation - 0.2  # 0.2 m past the inflated edge of the row at y = 0
    e = corridor_excursion_m(flat_plan.field, np.array([[10.0, y_in], [10.0, 1.25]]))
    assert e[0] == pytest.approx(0.2, abs=0.06) and e[1] == 0.0
    one = np.array([[2.0, 1.25], [18.0, 1.25]])
    frac = coverage_fraction(flat_plan.field.grid, one, 2.5)
    assert 0.1 < frac < 0.3


def test_headland_obstacle_near_a_corner_is_guarded(tmp_path):
    """The issue's case: a 0.25 m cylinder 2.6 m tall on the headland transfer, within d_det
    of a row-end corner, was flown through (clearance -0.13 m) and called completed."""
    mission = scenario(tmp_path, "obstacles:\n  - {x: 19.1, y: 0.0, radius: 0.25, height: 2.6}\n")
    res = fly(mission, tmp_path / "out")
    m = res.metrics
    log = np.load(tmp_path / "out" / "log.npz")
    assert m["min_airframe_clearance_m"] > 0.0
    assert m["min_obstacle_clearance_m"] > 0.435
    assert m["mission_completed"], m["failure"]
    assert (log["replanner_obstacle"] == 0).any()


def test_two_obstacles_in_one_corridor_are_both_passed(tmp_path):
    mission = scenario(
        tmp_path,
        "obstacles:\n  - {x: 7.0, y: 1.25, radius: 0.2, height: 1.2}\n"
        "  - {x: 11.0, y: 1.25, radius: 0.2, height: 1.2}\n",
    )
    res = fly(mission, tmp_path / "out")
    m = res.metrics
    assert m["mission_completed"], m["failure"]
    assert m["min_obstacle_clearance_m"] > 0.435


# --- plans, rates, way-points -----------------------------------------------------------


def test_waypoint_speeds_agree_with_their_spacing(flat_plan):
    """Between corners each way-point's speed is the piece's length over its duration, and
    way-points are equally spaced in time and distance along each piece."""
    v = np.array([[0.0, 0.0], [16.4, 0.0], [16.4, 2.5]])
    w = make_waypoints(v, flat_plan.field.terrain, 2.0, 1.0, 4.0)
    corners = np.flatnonzero(w.corner)
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        length = np.linalg.norm(w.position[b, :2] - w.position[a, :2])
        duration = w.t[b] - w.t[a]
        steps = np.linalg.norm(np.diff(w.position[a : b + 1, :2], axis=0), axis=1)
        np.testing.assert_allclose(steps, length / (b - a))
        for k in range(a + 1, b):
            assert np.linalg.norm(w.velocity[k, :2]) == pytest.approx(length / duration)
    assert np.linalg.norm(w.velocity[1, :2]) == pytest.approx(16.4 / 20.0)  # not 1 m/s


@pytest.mark.parametrize("rate,slow", [(500, 50), (300, 50), (300, 30), (1000, 10), (600, 25)])
def test_every_slower_clock_falls_on_the_ticks(rate, slow):
    """Drake's event times, offset + j (n P), and the ticks (o + j n) P are the same numbers
    (exact rationals, not 1 ulp apart) for every offset o and every j within the horizon."""
    n = rate // slow
    P = tick_period(rate)
    assert abs(P * rate - 1.0) < 1e-9
    last = HORIZON_TICKS // n - 1
    j = np.r_[np.arange(200_000), np.arange(last - 1000, last + 1)].astype(float)
    for o in (0, 1, n - 1):
        np.testing.assert_array_equal(o * P + j * (n * P), (o + j * n) * P)
        assert Fraction((o + last * n) * P) == (o + last * n) * Fraction(P)


def test_rate_that_does_not_divide_is_refused(tmp_path):
    mission = scenario(tmp_path, "replanner: {range_rate: 30}\n")
    r = subprocess.run(
        [sys.executable, "-m", "drake_gnc", "plan", str(mission), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and ": replanner.range_rate: " in r.stderr


def test_sample_free_with_barely_more_free_cells_than_asked():
    """The issue's crash: a map whose free-cell count is just above the sample size."""
    free = np.zeros((100, 100), bool)
    free.ravel()[:9000] = True
    xy, area = OccupancyGrid(free, 0.1, np.zeros(2)).sample_free(8900, seed=0)
    assert 8000 < len(xy) <= 8900 and area == pytest.approx(90.0)


# --- exit codes, atomic output, interrupts ---------------------------------------------


def test_internal_error_exits_3_with_its_traceback_in_a_file(tmp_path, monkeypatch, capsys):
    import drake_gnc.planning.plan

    def broken(mission):
        raise ZeroDivisionError("a bug of ours")

    monkeypatch.setattr(drake_gnc.planning.plan, "plan_mission", broken)
    out = tmp_path / "out"
    assert cli.main(["plan", str(FLAT / "mission.yaml"), "--out", str(out)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("internal error: ZeroDivisionError: a bug")
    log = tmp_path / "out.error.log"
    assert "Traceback" in log.read_text() and "a bug of ours" in log.read_text()
    assert not out.exists()


def test_failed_flight_exits_1_with_its_folder(tmp_path, capsys):
    # The paper's APF alone (detour: none) gives up at a post it cannot pass.
    mission = scenario(
        tmp_path,
        "replanner: {detour: none}\nobstacles:\n  - {x: 9.0, y: 1.25, radius: 0.5, height: 5.0}\n",
    )
    out = tmp_path / "out"
    assert cli.main(["fly", str(mission), "--out", str(out)]) == 1
    m = json.loads((out / "metrics.json").read_text())
    assert m["mission_completed"] is False and "blocks the corridor" in m["failure"]


def test_failure_while_writing_keeps_the_previous_folder(tmp_path, monkeypatch):
    """A failure after DIR's files have started to be written: the old DIR stays as it was,
    nothing temporary is left; a later success replaces it whole."""
    import drake_gnc.outputs.flight_folder

    out = tmp_path / "out"
    fly(FLAT / "mission.yaml", out, t_final=6.0)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def broken_report(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(drake_gnc.outputs.flight_folder, "write_report", broken_report)
    with pytest.raises(RuntimeError):
        fly(FLAT / "mission.yaml", out, seed=3, t_final=6.0)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    monkeypatch.undo()
    fly(FLAT / "mission.yaml", out, seed=3, t_final=6.0)
    assert json.loads((out / "metrics.json").read_text())["seed"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_sigint_at_random_moments_is_always_clean(tmp_path):
    """SIGINT sent at random moments of a whole `fly` (planning, building, simulating,
    writing): every run exits 130 with one 'interrupted' line and leaves nothing, or, when
    the signal came after the end, completed normally."""
    rng = np.random.default_rng(11)
    interrupted = 0
    for k, delay in enumerate(rng.uniform(0.0, 9.0, 8)):
        out = tmp_path / f"run{k}"
        proc = start_fly(FLAT / "mission.yaml", out)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert "Traceback" not in err, err
        if proc.returncode == 0:  # the flight had ended
            assert (out / "metrics.json").is_file()
            continue
        interrupted += 1
        assert proc.returncode == 130, err
        assert "interrupted" in err.strip().splitlines()[-1]
        assert not out.exists()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(f".run{k}")]
    assert interrupted >= 5


def test_sigint_while_numba_compiles_is_clean(tmp_path):
    """Ctrl-C during the first run's compile of the controller (an empty numba cache): exit
    130 and nothing written, not a compile left broken (numba's LLVM callback ignores a
    KeyboardInterrupt)."""
    out = tmp_path / "run"
    proc = start_fly(FLAT / "mission.yaml", out, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    time.sleep(6.0)  # planned (about 2 s), compiling (about 17 s)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err.strip().splitlines()[-1]
    assert not out.exists()
