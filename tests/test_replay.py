"""replay.html's moving parts: the lidar's returns as the flight's lidar measured them, the
trail that never runs ahead of the vehicle, the marker that keeps a block's vehicle in sight."""

import math
from types import SimpleNamespace

import numpy as np
from fields import flat_rectangle_mission
from hypothesis import given, settings
from hypothesis import strategies as st

from drake_gnc.config import load_mission
from drake_gnc.outputs.replay import TRAIL_S, ReplayedLidar, _trail, marker_radius_m
from drake_gnc.planning.plan import plan_mission
from drake_gnc.sim.diagram import build_closed_loop
from drake_gnc.sim.flight import Flight

POST = {"x": 6.0, "y": -1.3, "radius": 0.25, "height": 2.0}  # on the headland, 5 m on


def _surface_distance(p, post):
    """Distance (m) of points (K, 3) from the post's surface (side or top), by geometry."""
    radial = np.hypot(p[:, 0] - post["x"], p[:, 1] - post["y"]) - post["radius"]
    above = p[:, 2] - post["height"]
    inside = (radial <= 0) & (above <= 0)
    outside = np.hypot(np.maximum(radial, 0.0), np.maximum(above, 0.0))
    return np.where(inside, np.minimum(-radial, -above), outside)


def test_the_replay_shows_the_returns_the_flights_lidar_measured(tmp_path):
    """The realistic world with a post 5 m ahead: every scan of the first 3 s cast again
    from the logged pose (what the replay draws) equals the scan the flight's Lidar system
    held in its Context at that instant; the returns kept as off the maps lie on the post."""
    text = "sensors: {model: realistic}\nobstacles:\n  - " + str(POST).replace("'", "") + "\n"
    plan = plan_mission(load_mission(flat_rectangle_mission(tmp_path / "f", text)))
    loop = build_closed_loop(plan)
    flight = Flight(loop, seed=11)
    lidar = ReplayedLidar(plan)
    every = round(lidar.period_s / loop.period)
    held = []
    for k in range(1, 31):
        # An update at an AdvanceTo's last instant is taken at the next step's start.
        flight.advance(k * every + 1)
        ctx = loop.lidar.GetMyContextFromRoot(flight.context)
        held.append(loop.lidar.GetOutputPort("scan").Eval(ctx).copy())
    log = flight.take_log()
    seen = []
    for k, scan in enumerate(held, start=1):
        i = int(np.argmin(np.abs(log["t"] - k * lidar.period_s)))
        assert abs(log["t"][i] - k * lidar.period_s) < 1e-9
        p, q = log["position"][i], log["quaternion_wxyz"][i]
        again = lidar.scan(p, q, 11, k)
        # The log holds the map frame and a normalised quaternion: shifted and normalised
        # there and back, a pose moves by ~1e-15 m.
        np.testing.assert_allclose(again, scan, rtol=0, atol=1e-9, equal_nan=True)
        seen.append(lidar.off_the_maps(p, q, again))
    seen = np.concatenate(seen)
    assert len(seen) > 50
    noise = plan.mission.sensors.lidar_noise_std_m
    assert _surface_distance(seen, POST).max() < 3.0 * noise + 0.01


@settings(max_examples=30, deadline=None)
@given(
    duration=st.floats(1.0, 20_000.0),
    rows=st.integers(10, 20_000),
)
def test_the_trail_never_runs_ahead_and_lags_by_a_piece(duration, rows):
    """Any flight's trail: its pieces join into the flown line (every logged point of the
    replay's sampling, in order); none is shown before its last point is flown; at any
    instant, what is shown reaches within a piece (TRAIL_S, or 1/200 of a short flight) and
    a sample of where the vehicle is."""
    t = np.linspace(0.0, duration, rows)
    position = np.column_stack([t, np.sin(t), np.zeros(rows)])

    class Recorder:
        lines, shown = {}, {}

        def SetLine(self, path, points, width, rgba):
            self.lines[path] = points.T.copy()

        def SetProperty(self, path, prop, value, time):
            assert prop == "visible"
            if value:
                self.shown[path] = time
            else:
                assert time == t[0]

    rec = Recorder()
    _trail(rec, {"t": t, "position": position})
    paths = sorted(rec.lines, key=lambda p: int(p.rsplit("/", 1)[1]))
    joined = np.concatenate([rec.lines[p][1:] if k else rec.lines[p] for k, p in enumerate(paths)])
    step = max(rows // 4000, 1)
    np.testing.assert_array_equal(joined, position[::step])
    for p in paths:
        last_t = rec.lines[p][-1, 0]  # x is t here
        assert rec.shown[p] == last_t
    piece = max(TRAIL_S, duration / 200) + 2 * duration / (rows - 1) * step
    for now in np.linspace(0.0, duration, 97):
        reach = max((rec.lines[p][-1, 0] for p in paths if rec.shown[p] <= now), default=0.0)
        assert now - piece - 1e-9 <= reach <= now


def test_a_marker_shows_the_vehicle_exactly_when_it_is_smaller_than_the_fields_share():
    """The marker's radius is 1 % of the field's longer side, drawn only where that is larger
    than the vehicle's own radius (0.435 m): a 43.5 m field is the threshold."""

    def plan(side_m, radius_m=0.435):
        grid = SimpleNamespace(extent=(0.0, side_m, 0.0, 0.5 * side_m))
        vehicle = SimpleNamespace(radius_m=radius_m)
        return SimpleNamespace(field=SimpleNamespace(grid=grid),
                               mission=SimpleNamespace(vehicle=vehicle))  # fmt: skip

    assert marker_radius_m(plan(43.5)) is None
    assert math.isclose(marker_radius_m(plan(43.6)), 0.436)
    assert math.isclose(marker_radius_m(plan(330.0)), 3.3)
    assert marker_radius_m(plan(330.0, radius_m=3.31)) is None
