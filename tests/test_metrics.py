"""metrics.json's figures against the log they come from, each computed here another way:
brute force over every logged sample, the map's PNG read with PIL, the plan's corridors.

One flight of maps/flat_rectangle is flown for the module; `make mutate` flies it once
before mutating and points DRAKE_GNC_FLOWN at it, so each mutant reads the same log
instead of flying again.
"""

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from scipy.spatial import cKDTree

from drake_gnc.config import load_mission
from drake_gnc.outputs.flight_folder import fly
from drake_gnc.outputs.metrics import flight_metrics
from drake_gnc.planning.plan import plan_mission
from drake_gnc.world.obstacles import Obstacle

ROOT = Path(__file__).resolve().parents[1]
FLAT = ROOT / "maps" / "flat_rectangle"
TRANSIENT_S = 5.0  # docs/contracts.md: the accuracy figures start 5 s after take-over


def flown_folder(tmp_path_factory):
    """A flight folder of maps/flat_rectangle: DRAKE_GNC_FLOWN's when it holds one."""
    cached = os.environ.get("DRAKE_GNC_FLOWN")
    if cached and (Path(cached) / "log.npz").is_file():
        return Path(cached)
    out = tmp_path_factory.mktemp("flown") / "flat_rectangle"
    fly(FLAT / "mission.yaml", out)
    return out


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    folder = flown_folder(tmp_path_factory)
    with np.load(folder / "log.npz") as f:
        log = {k: f[k] for k in f.files}
    plan = plan_mission(load_mission(FLAT / "mission.yaml"))
    assert not plan.field.frame_origin.any()  # log.npz's map frame is the local one
    return plan, log, json.loads((folder / "metrics.json").read_text())


def _rows(log, keep):
    return {k: v[keep] for k, v in log.items()}


def test_tracking_figures_are_those_of_every_settled_sample(flown):
    """The largest and the RMS |position - reference| and the largest angle between b2 and
    its command, over the samples after the 5 s transient."""
    plan, log, _ = flown
    m = flight_metrics(plan, log, 1.0, 0)
    late = log["t"] > TRANSIENT_S
    err = np.linalg.norm(log["position"] - log["reference_position"], axis=1)[late]
    assert m["max_position_error_m"] == pytest.approx(err.max(), rel=1e-12)
    assert m["rms_position_error_m"] == pytest.approx(math.sqrt(np.mean(err**2)), rel=1e-9)
    b2, cmd = log["b2"][late], log["pointing_command"][late]
    cos = np.sum(b2 * cmd, axis=1) / (np.linalg.norm(b2, axis=1) * np.linalg.norm(cmd, axis=1))
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    assert m["max_pointing_error_deg"] == pytest.approx(angle.max(), rel=1e-9)
    # An error put in the transient is not counted; one just after it is.
    bumped = dict(log, position=log["position"].copy())
    first_late = int(np.argmax(late))
    bumped["position"][first_late - 1, 0] += 0.5
    assert flight_metrics(plan, bumped, 1.0, 0)["max_position_error_m"] == pytest.approx(err.max())
    bumped["position"][first_late, 0] += 0.5
    assert flight_metrics(plan, bumped, 1.0, 0)["max_position_error_m"] > 0.49


def test_peaks_and_ranges_are_those_of_every_sample(flown):
    """The peak thrust, the rotors' ranges (given and asked for) and the yaw-rate command's
    peak over all samples, the torque's peak and RMS per axis over the settled ones."""
    plan, log, _ = flown
    m = flight_metrics(plan, log, 1.0, 0)
    assert m["peak_thrust_n"] == pytest.approx(np.abs(log["thrust"]).max())
    for key in ("rotor_thrust", "rotor_thrust_demand"):
        assert m[f"{key}_range_n"] == pytest.approx([log[key].min(), log[key].max()])
    assert m["peak_yaw_rate_command_rad_s"] == pytest.approx(
        np.abs(log["heading_rate_rad_s"]).max()
    )
    tau = log["torque"][log["t"] > TRANSIENT_S]
    assert m["peak_torque_n_m"] == pytest.approx(np.abs(tau).max(axis=0).tolist())
    assert m["rms_torque_n_m"] == pytest.approx(np.sqrt(np.mean(tau**2, axis=0)).tolist())


def test_clearance_to_the_rows_is_that_of_the_maps_pixels(flown):
    """The airframe's least clearance to the rows and the field's edge: the flown positions'
    least distance to an occupied pixel of ogm.png (read with PIL), less half a pixel's
    diagonal at most, less the airframe's radius; to the ground: the height over the flat DEM
    less the radius."""
    plan, log, _ = flown
    m = flight_metrics(plan, log, 1.0, 0)
    meta = yaml.safe_load((FLAT / "ogm.yaml").read_text())
    img = np.array(Image.open(FLAT / meta["image"]))[::-1]  # row 0 = south
    i, j = np.nonzero(img < 128)
    res, (x0, y0) = meta["resolution"], meta["origin"][:2]
    centres = np.column_stack([x0 + (j + 0.5) * res, y0 + (i + 0.5) * res])
    p = log["position"]
    to_centres = cKDTree(centres).query(p[:, :2])[0].min()
    radius = plan.mission.vehicle.radius_m
    rows = m["min_airframe_clearance_by_kind_m"]["rows"]
    assert to_centres - radius - res / math.sqrt(2.0) - 1e-9 <= rows <= to_centres - radius + 1e-9
    ground = plan.field.terrain.height(p[:, 0], p[:, 1])
    assert m["min_airframe_clearance_by_kind_m"]["ground"] == pytest.approx(
        (p[:, 2] - ground).min() - radius, abs=1e-6
    )
    assert m["min_airframe_clearance_by_kind_m"]["obstacles"] is None
    assert m["min_airframe_clearance_m"] == pytest.approx(
        min(rows, (p[:, 2] - ground).min() - radius)
    )


def test_the_airframes_clearance_counts_the_obstacles(flown):
    """The same flight judged against a map that also has a post beside its path, nearer than
    any row: the least airframe clearance is the post's, by brute force the least distance
    from the flown positions to the cylinder's side, less the airframe's radius."""
    plan, log, _ = flown
    p = log["position"]
    k = len(p) // 2  # a post 0.45 m to the side of the path halfway, 5 m tall
    v = log["velocity"][k, :2]
    side = np.array([-v[1], v[0]]) / np.linalg.norm(v)
    x, y = (float(c) for c in p[k, :2] + (0.45 + 0.1) * side)
    post = Obstacle(x, y, 0.1, 5.0)
    with_post = dataclasses.replace(
        plan, mission=dataclasses.replace(plan.mission, obstacles=(post,))
    )
    m = flight_metrics(with_post, log, 1.0, 0)
    to_post = (np.hypot(p[:, 0] - x, p[:, 1] - y) - 0.1).min()
    expected = to_post - plan.mission.vehicle.radius_m
    assert to_post < 0.46  # the post is as near as it was put
    assert expected < m["min_airframe_clearance_by_kind_m"]["rows"] - 0.05
    assert m["min_airframe_clearance_m"] == pytest.approx(expected, abs=1e-6)
    assert m["min_obstacle_clearance_m"] == pytest.approx(to_post, abs=1e-6)
    assert m["min_airframe_clearance_by_kind_m"]["obstacles"] == pytest.approx(expected, abs=1e-6)


def _brute_coverage(plan, xy):
    """The share of the flyable corridors' centre lines within half their width of a flown
    point, every centimetre, and each corridor's own share."""
    tree = cKDTree(xy)
    covered = total = 0
    shares = []
    for c in plan.path.corridors:
        if not c.flyable:
            continue
        line = np.asarray(c.centre)
        near = n_all = 0
        for a, b in zip(line[:-1], line[1:], strict=True):
            n = max(2, int(np.linalg.norm(b - a) / 0.01))
            pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
            near += int((tree.query(pts)[0] <= c.width_m / 2).sum())
            n_all += n
        shares.append(near / n_all)
        covered, total = covered + near, total + n_all
    return covered / total, shares


@pytest.mark.parametrize("stop_s", [45.0, 80.0])
def test_coverage_is_that_of_the_flown_path(flown, stop_s):
    """The flight cut at stop_s: its corridor coverage is the share of the corridors' centre
    lines its positions passed within half the corridor's width of (brute force), not the
    plan's; under verdict.min_coverage it is not completed, and the reason says the share."""
    plan, log, _ = flown
    cut = _rows(log, log["t"] <= stop_s)
    m = flight_metrics(plan, cut, 1.0, 0)
    share, per_corridor = _brute_coverage(plan, cut["position"][:, :2])
    assert 0.1 < share < 0.9  # the test means something: part of the field was flown
    assert m["corridor_coverage_fraction"] == pytest.approx(share, abs=0.02)
    flown_shares = [c["flown_coverage"] for c in m["corridors"] if c["flyable"]]
    np.testing.assert_allclose(flown_shares, per_corridor, atol=0.03)
    assert m["mission_completed"] is False


def test_the_whole_flight_is_completed_and_covers_its_corridors(flown):
    """The whole log: every flyable corridor flown (brute force > 99 %), ended at the last
    way-point, completed; the figures the flight wrote are those computed here again."""
    plan, log, written = flown
    m = flight_metrics(plan, log, written["sim_wall_time_s"], written["seed"])
    share, _ = _brute_coverage(plan, log["position"][:, :2])
    assert share > 0.99 and m["corridor_coverage_fraction"] == pytest.approx(share, abs=0.01)
    end = np.linalg.norm(log["position"][-1] - plan.waypoints.position[-1])
    assert m["final_waypoint_error_m"] == pytest.approx(end, abs=1e-9)
    assert m["mission_completed"] is True and m["failure"] is None
    for key in ("max_position_error_m", "corridor_coverage_fraction", "min_airframe_clearance_m"):
        assert m[key] == pytest.approx(written[key], rel=1e-12), key


def test_a_flight_stopped_short_of_its_end_is_not_completed(flown):
    """Cut 1 s before its end, the flight ends away from its last way-point, or before the
    mission's end: not completed, the reason says which."""
    plan, log, _ = flown
    cut = _rows(log, log["t"] <= log["t"][-1] - 1.0)
    m = flight_metrics(plan, cut, 1.0, 0)
    assert m["mission_completed"] is False
    assert m["failure"].startswith("ended")


def test_the_reports_coverage_map_says_what_was_left_out_and_why(flown):
    """The report's coverage section lists each stretch metrics.json's coverage_lost holds,
    numbered as on the map, with its length, ends, obstacle and reason; and says so when
    nothing was left out."""
    from drake_gnc.outputs.report import corridor_section

    plan, log, written = flown
    assert "No stretch of the path was left out" in corridor_section(plan, log, written)
    lost = {
        "from": [8.8424, 3.7368],
        "to": [11.178, 3.7381],
        "length_m": 2.3356,
        "obstacle": {"index": 0, "at": [10.0, 3.75], "radius_m": 0.3, "height_m": 5.0},
        "reason": "too tall to fly over, and no room beside it",
    }
    html = corridor_section(plan, log, dict(written, coverage_lost=[lost, lost]))
    listed = html.split('<ol id="left-out">')[1].split("</ol>")[0]
    assert listed.count("<li>") == 2
    assert "2.3 m from (8.84, 3.74) to (11.18, 3.74) m, at obstacle 0" in listed
    assert "too tall to fly over, and no room beside it" in listed


def test_navigation_figures_are_those_of_a_known_estimate(flown):
    """An estimate made here: the true position shifted by 3 cm east for the settled samples
    (5 cm in one sample of the transient, which is not counted), and the true attitude
    turned by 2 deg about z. Its figures: the estimation error's max and RMS 0.03 m, the
    attitude estimate's error 2 deg, and the tracking error against the estimate, by brute
    force."""
    from drake_gnc.outputs.metrics import navigation_figures

    plan, log, _ = flown
    late = log["t"] > TRANSIENT_S
    shift = np.where(late[:, None], [0.03, 0.0, 0.0], 0.0)
    shift[int(np.argmax(late)) - 1] = [0.05, 0.0, 0.0]
    half = math.radians(2.0) / 2.0
    turn = np.array([math.cos(half), 0.0, 0.0, math.sin(half)])  # w x y z, about z

    def compose(a, b):  # Hamilton product, rows of (w, x, y, z)
        w1, x1, y1, z1 = a.T
        w2, x2, y2, z2 = b
        return np.column_stack([
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ])  # fmt: skip

    est = dict(log, estimated_position=log["position"] + shift,
               estimated_quaternion_wxyz=3.0 * compose(log["quaternion_wxyz"], turn))  # fmt: skip
    nav = navigation_figures(est)
    assert nav["max_estimation_error_m"] == pytest.approx(0.03, abs=1e-12)
    assert nav["rms_estimation_error_m"] == pytest.approx(0.03, abs=1e-12)
    assert nav["max_attitude_estimation_error_deg"] == pytest.approx(2.0, abs=1e-6)
    off = np.linalg.norm(est["estimated_position"] - log["reference_position"], axis=1)[late]
    assert nav["max_estimated_position_error_m"] == pytest.approx(off.max(), rel=1e-12)
    assert navigation_figures(log) == {}
    m = flight_metrics(plan, est, 1.0, 0)
    assert m["max_estimation_error_m"] == pytest.approx(0.03, abs=1e-12)


def test_a_stretch_left_out_is_recorded_in_the_map_frame():
    """metrics.json's coverage_lost entry: its ends and the obstacle's place shifted from the
    local frame to the map's by the field's origin, rounded to 0.1 mm; the rest as given."""
    from types import SimpleNamespace

    from drake_gnc.outputs.metrics import _lost_entry
    from drake_gnc.planning.replanner import LostStretch
    from drake_gnc.world.field import Field

    field = SimpleNamespace(frame_origin=np.array([500000.0, 4000000.0, 120.0]))
    field.to_map = lambda p: Field.to_map(field, p)
    e = LostStretch((1.00004, 2.0), (3.0, 4.00006), 2.83, 1, (2.0, 3.0, 0.25, 2.5), "blocked")
    assert _lost_entry(field, e) == {
        "from": [500001.0, 4000002.0],
        "to": [500003.0, 4000004.0001],
        "length_m": 2.83,
        "obstacle": {"index": 1, "at": [500002.0, 4000003.0], "radius_m": 0.25, "height_m": 2.5},
        "reason": "blocked",
    }
