"""The lidar and perception (docs/perception.md): ray casts against a brute-force march,
the circle fit against exact circles, obstacles estimated from a hovering vehicle's scans,
and a realistic flight past an obstacle it only sees through them."""

import math

import numpy as np
import pytest
from fields import flat_rectangle_mission, vineyard
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from drake_gnc.config import SensorConfig, load_mission
from drake_gnc.outputs.metrics import outcome_metrics
from drake_gnc.signals import ESTIMATOR_OUTPUTS, ESTIMATOR_STATE, PLANT_STATE
from drake_gnc.sim.diagram import tick_period
from drake_gnc.sim.mission import simulate_mission
from drake_gnc.systems.perception import (
    Lidar,
    Perception,
    Track,
    World,
    beam_directions,
    cast_ray,
    fit_circle,
    track_obstacle,
)
from drake_gnc.world.clearance import Clearance
from drake_gnc.world.dem import Terrain
from drake_gnc.world.field import Field
from drake_gnc.world.obstacles import Obstacle

SLOPE = (0.03, -0.02)  # the test field's ground: z = 0.03 x - 0.02 y + 0.1


def _field():
    grid = vineyard([(0, 0), (20, 0), (20, 12), (0, 12)], 0.0, [2.5, 5.0, 7.5, 10.0])
    x0, y0 = grid.origin
    xs = x0 + np.arange(0, 24, 0.5)
    ys = y0 + np.arange(0, 16, 0.5)
    heights = 0.1 + SLOPE[0] * xs[None, :] + SLOPE[1] * ys[:, None]
    terrain = Terrain(heights, xs[0], ys[0], 0.5, 0.5)
    return Field(grid, Clearance(grid), grid, terrain, 0.0)


CYLINDERS = (Obstacle(8.0, 3.75, 0.2, 1.5, base=0.2), Obstacle(14.0, 6.25, 0.1, 4.0, base=0.2))


def _brute(field, cylinders, o, d, far, step=5e-4):
    """The first point of o + s d (s up to far) in a row cell, under the ground or inside a
    cylinder, by steps of 0.5 mm; NaN if none. Off the map nothing is hit."""
    g = field.grid
    s = np.arange(0.0, far, step)
    p = o + s[:, None] * d
    i, j = g.to_cell(p[:, 0], p[:, 1])
    h, w = g.free.shape
    on = (i >= 0) & (j >= 0) & (i < h) & (j < w)
    row = np.zeros(len(s), bool)
    row[on] = ~g.free[i[on], j[on]]
    ground = p[:, 2] <= field.terrain.height(p[:, 0], p[:, 1])
    hit = row | ground
    for c in cylinders:
        inside = np.hypot(p[:, 0] - c.x, p[:, 1] - c.y) <= c.radius
        hit |= inside & (p[:, 2] >= c.base) & (p[:, 2] <= c.top)
    k = np.flatnonzero(hit)
    return s[k[0]] if len(k) else math.nan


def test_ray_casts_match_a_brute_force_march():
    """300 random beams from points in the corridors: the sphere-traced range equals the
    first hit of a 0.5 mm march (rows, sloping ground, two cylinders) to 2 mm, or both see
    nothing within range."""
    field = _field()
    world = World.of(field, CYLINDERS)
    rng = np.random.default_rng(3)
    args = (world.clearance, world.origin, world.resolution, world.heights, world.dem,
            world.cylinders)  # fmt: skip
    kinds = set()
    for _ in range(300):
        o = np.array([rng.uniform(2, 18), rng.choice([1.25, 3.75, 6.25, 8.75]), 0.0])
        o[1] += rng.uniform(-0.5, 0.5)
        o[2] = float(field.terrain.height(o[0], o[1])) + rng.uniform(0.5, 3.0)
        if any(math.hypot(o[0] - c.x, o[1] - c.y) <= c.radius + 0.05 for c in CYLINDERS):
            continue
        d = rng.normal(size=3)
        d[2] *= 0.3  # mostly level beams, as a lidar's
        d /= np.linalg.norm(d)
        got = cast_ray(o, d, 8.0, *args)
        want = _brute(field, CYLINDERS, o, d, 8.0)
        if math.isnan(want):
            assert math.isnan(got)
            kinds.add("none")
        else:
            assert got == pytest.approx(want, abs=2e-3)
            kinds.add("hit")
    assert kinds == {"none", "hit"}


@settings(max_examples=60, deadline=None)
@given(
    cx=st.floats(-50, 50),
    cy=st.floats(-50, 50),
    r=st.floats(0.05, 3.0),
    start=st.floats(0, 2 * math.pi),
    span=st.floats(math.radians(40), 2 * math.pi),
    n=st.integers(5, 60),
)
def test_circle_fit_recovers_exact_circles(cx, cy, r, start, span, n):
    """Returns on an exact circle (an arc of at least 40 deg): the fit gives its centre and
    radius back (to 1e-6 of the radius)."""
    a = start + np.linspace(0.0, span, n)
    xy = np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])
    centre, radius, error = fit_circle(xy)
    assert radius == pytest.approx(r, abs=1e-6 * r)
    np.testing.assert_allclose(centre, [cx, cy], atol=1e-6 * r)
    assert error < 1e-6 * r  # no residuals, no uncertainty


def _hover_perception(field, cylinders, position, scans=5, noise=0.0):
    """A lidar and perception on a vehicle held still at `position` (attitude I), its
    estimated pose exact: the perception's `Sensed` after `scans` scans."""
    sens = SensorConfig(model="realistic", lidar_noise_std_m=noise)
    tick = tick_period(500.0)
    world = World.of(field, cylinders)
    b = DiagramBuilder()
    lidar = b.AddSystem(Lidar(sens, world, 50 * tick))
    per = b.AddSystem(Perception(lidar, world, sens, tick))
    state = np.zeros(PLANT_STATE.size)
    state[PLANT_STATE.quaternion] = (1.0, 0.0, 0.0, 0.0)
    state[PLANT_STATE.position] = position
    b.Connect(b.AddSystem(ConstantVectorSource(state)).get_output_port(), lidar.get_input_port())
    k = ESTIMATOR_OUTPUTS["navigation"].start
    nav = np.zeros(ESTIMATOR_OUTPUTS["navigation"].stop - k)
    nav[0:3] = position
    nav[ESTIMATOR_STATE.quaternion.start - k] = 1.0
    nav[ESTIMATOR_STATE.sigma.start - k : ESTIMATOR_STATE.sigma.stop - k] = 1e-4
    b.Connect(b.AddSystem(ConstantVectorSource(nav)).get_output_port(),
              per.GetInputPort("navigation"))  # fmt: skip
    b.Connect(lidar.GetOutputPort("scan"), per.GetInputPort("scan"))
    sim = Simulator(b.Build())
    lidar.set_seed(sim.get_mutable_context(), 1)
    sim.AdvanceTo(scans * 50 * tick + 2 * tick)
    return per.GetOutputPort("sensed").Eval(per.GetMyContextFromRoot(sim.get_context()))


def test_obstacles_are_estimated_from_the_returns():
    """Hovering 2 m from the low post (1.5 m tall, base 0.2 m) in its corridor, 1.2 m above
    the ground (so that the beams, 15 deg either side of level, see its side and pass over
    its top), with 2 cm range noise: it is found within 5 cm and 5 cm of its radius, its top
    between the truth and a channel's gap above; the tall post further on (8 m range) either
    unseen or tall (its top out of the beams' reach, so never flown over); nothing else is
    reported."""
    field = _field()
    position = np.array([6.0, 3.75, float(field.terrain.height(6.0, 3.75)) + 1.2])
    sensed = _hover_perception(field, CYLINDERS, position, noise=0.02)
    low = min(sensed.obstacles, key=lambda c: math.hypot(c.x - 8.0, c.y - 3.75))
    assert math.hypot(low.x - 8.0, low.y - 3.75) < 0.05
    assert low.radius == pytest.approx(0.2, abs=0.05)
    gap = 2.0 * math.tan(math.radians(30.0 / 7))  # 8 channels over 30 deg, at 2 m
    assert 1.7 - 0.03 <= low.top <= 1.7 + gap + 0.03
    others = [c for c in sensed.obstacles if c is not low]
    assert all(math.hypot(c.x - 14.0, c.y - 6.25) < 0.5 and c.height > 100 for c in others)
    assert len(sensed.ranges) == len(sensed.obstacles)
    assert sensed.ranges[sensed.obstacles.index(low)] == pytest.approx(
        math.hypot(2.0, 0.0) - 0.2, abs=0.06
    )


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    bearing=st.floats(0.0, 2.0 * math.pi),
    distance=st.floats(3.0, 8.0),
    count=st.integers(6, 12),
)
def test_a_short_arc_seen_from_afar_stays_a_post_of_its_size(seed, bearing, distance, count):
    """6-12 returns, 2 cm noise, off the 30 degrees of a 0.22 m post that face a lidar 3-8 m
    away (a campaign's flight saw such an arc and made of it a cylinder of 10.7 m, which
    closed the field): the cylinder is never wider than lidar_max_obstacle_radius, and it
    holds the returns' middle within the post's size, its centre within half a metre."""
    rng = np.random.default_rng(seed)
    post, radius = np.array([10.0, 5.0]), 0.22
    viewer = post + distance * np.array([math.cos(bearing), math.sin(bearing)])
    a = bearing + np.radians(rng.uniform(-15.0, 15.0, count))
    xy = post + radius * np.column_stack([np.cos(a), np.sin(a)])
    xy += rng.normal(0.0, 0.02, xy.shape)
    points = np.column_stack([xy, rng.uniform(0.5, 2.3, count)])
    track = Track(points, np.tile(viewer, (count, 1)), False, 0.5)
    world = World.of(_field(), [])
    c = track_obstacle(track, world, 0.02, SensorConfig().lidar_max_obstacle_radius_m)
    assert c.radius <= SensorConfig().lidar_max_obstacle_radius_m
    assert math.hypot(c.x - post[0], c.y - post[1]) < 0.5
    middle = xy.mean(axis=0)
    assert math.hypot(*(middle - (c.x, c.y))) <= c.radius + 0.1


def test_a_post_behind_a_row_is_not_seen():
    """The rows occlude: from the next corridor, the post is behind a vine row and no
    obstacle is reported."""
    field = _field()
    position = np.array([8.0, 1.25, float(field.terrain.height(8.0, 1.25)) + 1.0])
    sensed = _hover_perception(field, CYLINDERS[:1], position)
    assert sensed.obstacles == ()


def test_beams_cover_the_configured_field_of_view():
    sens = SensorConfig(lidar_horizontal_fov_deg=90.0, lidar_resolution_deg=2.0, lidar_channels=4)
    dirs, channel = beam_directions(sens)
    assert len(dirs) == 4 * 46 and set(channel) == {0, 1, 2, 3}
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    azimuth = np.degrees(np.arctan2(dirs[:, 1], dirs[:, 0]))
    assert azimuth.min() == pytest.approx(45.0) and azimuth.max() == pytest.approx(135.0)
    elevation = np.degrees(np.arcsin(dirs[:, 2]))
    assert elevation.min() == pytest.approx(-15.0) and elevation.max() == pytest.approx(15.0)


def test_realistic_flight_avoids_an_obstacle_it_only_sees_by_lidar(tmp_path):
    """flat_rectangle with one unmapped post, the realistic model: the re-planner's episode
    starts from perception's estimate, and the vehicle passes the post with its airframe
    clear, tracking within the verdict's bars."""
    mission = flat_rectangle_mission(
        tmp_path / "f",
        "sensors: {model: realistic}\n"
        "obstacles:\n  - {x: 8.0, y: 1.25, radius: 0.2, height: 1.5}\n",
    )
    outcome = simulate_mission(load_mission(mission), t_final=60.0)
    assert outcome.failure is None, outcome.failure
    log = outcome.log
    assert (log["replanner_obstacle"] == 0).any()  # an episode, on perception's obstacle 0
    m = outcome_metrics(outcome)
    assert m["min_airframe_clearance_m"] > 0.0
    p = log["position"]
    centre_distance = np.hypot(p[:, 0] - 8.0, p[:, 1] - 1.25)
    over = p[:, 2] > 1.5 + 0.435  # flew over it, or kept its distance beside it
    assert np.all(over | (centre_distance > 0.2 + 0.435))
