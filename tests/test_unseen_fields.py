"""Fields no one designed: a random convex block with random row angle, slope, flight height,
speed, pointing target and an obstacle on a corridor, flown by the whole `fly` job. A
"completed" verdict is checked against the map's own pixels, the DEM's plane and the
cylinder's formula, computed here from the files (not by the project's code)."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from scipy import ndimage
from scipy.spatial import cKDTree

from drake_gnc.config import load_mission
from drake_gnc.outputs.flight_folder import fly
from drake_gnc.planning.plan import plan_mission

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "maps"))
import make_maps  # noqa: E402

RADIUS_M = 0.435  # vehicle.radius's default
ROTOR_MAX_N = 30.0  # vehicle.rotor_max_thrust's default
SPACING_M = 2.5


def _random_mission(root, seed):
    """A random field (make_maps' rasteriser) and its mission; returns (mission path, DEM
    plane (a, b, c) of z = a x + b y + c, the obstacles)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 7))
    half = rng.uniform(10.0, 16.0, 2)
    ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False) + rng.uniform(-0.2, 0.2, n)
    rot = rng.uniform(0.0, np.pi)
    R = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]])
    poly = np.column_stack([half[0] * np.cos(ang), half[1] * np.sin(ang)]) @ R.T + 20.0
    theta = float(rng.uniform(0.0, 180.0))
    t = math.radians(theta)
    s = -math.sin(t) * poly[:, 0] + math.cos(t) * poly[:, 1]
    u = math.cos(t) * poly[:, 0] + math.sin(t) * poly[:, 1]
    offsets = np.arange(s.min() + rng.uniform(0.5, SPACING_M), s.max(), SPACING_M)
    plane = (float(rng.uniform(-0.08, 0.08)), float(rng.uniform(-0.08, 0.08)), 30.0)
    name = f"unseen_{seed}"
    make_maps.write_scenario(name, poly.tolist(), theta, offsets.tolist(), 2.5, plane, root=root)
    # A post on the middle corridor's centre line, 0.3 m above the flight's height: in the
    # way, and low enough to fly over (its top and the barrier under altitude + max_climb).
    altitude = round(float(rng.uniform(1.8, 2.6)), 2)
    sc = offsets[len(offsets) // 2 - 1] + 0.5 * SPACING_M
    uc = 0.5 * (u.min() + u.max())
    post = {
        "x": round(float(math.cos(t) * uc - math.sin(t) * sc), 3),
        "y": round(float(math.sin(t) * uc + math.cos(t) * sc), 3),
        "radius": 0.15,
        "height": altitude + 0.3,
    }
    path = Path(root) / name / "mission.yaml"
    text = path.read_text()
    text = text.replace("altitude_agl: 2.0", f"altitude_agl: {altitude}")
    text = text.replace("cruise_speed: 1.0", f"cruise_speed: {rng.uniform(0.7, 1.3):.2f}")
    target = rng.uniform(5.0, 35.0, 2)
    text = text.replace(
        "pointing_target: centroid", f"pointing_target: [{target[0]:.2f}, {target[1]:.2f}, 5.0]"
    )
    text += "obstacles:\n  - {" + ", ".join(f"{k}: {v}" for k, v in post.items()) + "}\n"
    path.write_text(text)
    return path, plane, post


def _occupied_centres(folder):
    meta = yaml.safe_load((folder / "ogm.yaml").read_text())
    img = np.array(Image.open(folder / meta["image"]))[::-1]  # row 0 = south
    i, j = np.nonzero(img < 128)
    res, (x0, y0) = meta["resolution"], meta["origin"][:2]
    return np.column_stack([x0 + (j + 0.5) * res, y0 + (i + 0.5) * res]), res


@pytest.mark.parametrize("seed", [3, 11])
def test_a_completed_verdict_holds_against_the_files(tmp_path, seed):
    mission, (a, b, c), post = _random_mission(tmp_path, seed)
    result = fly(mission, tmp_path / "out")
    m = result.metrics
    assert m["mission_completed"], m["failure"]
    log = np.load(tmp_path / "out" / "log.npz")
    assert (log["replanner_mode"] == 1).any()  # the post was in the way: a detour was flown
    p = log["position"]
    # Rows and the field's edge: the nearest occupied pixel, less half its diagonal.
    centres, res = _occupied_centres(mission.parent)
    to_pixels = cKDTree(centres).query(p[:, :2])[0].min()
    assert to_pixels - res / math.sqrt(2.0) > RADIUS_M
    reported = m["min_airframe_clearance_by_kind_m"]
    assert to_pixels - RADIUS_M - res <= reported["rows"] <= to_pixels - RADIUS_M + 1e-6
    # The ground: the DEM is the plane z = a x + b y + c.
    above = p[:, 2] - (a * p[:, 0] + b * p[:, 1] + c)
    assert above.min() > RADIUS_M
    np.testing.assert_allclose(reported["ground"], above.min() - RADIUS_M, atol=0.01)
    # The post: a cylinder standing on the plane.
    top = a * post["x"] + b * post["y"] + c + post["height"]
    side = np.hypot(p[:, 0] - post["x"], p[:, 1] - post["y"]) - post["radius"]
    over = p[:, 2] - top
    to_post = np.where(over > 0.0, np.hypot(np.maximum(side, 0.0), over), side).min()
    assert to_post > RADIUS_M
    np.testing.assert_allclose(reported["obstacles"], to_post - RADIUS_M, atol=0.01)
    demand = log["rotor_thrust_demand"]
    assert demand.min() >= 0.0 and demand.max() <= ROTOR_MAX_N
    assert m["max_position_error_m"] < 0.01


def _widest_free_point(folder):
    """The free pixel farthest from any occupied one (a pad in the widest headland)."""

    meta = yaml.safe_load((folder / "ogm.yaml").read_text())
    free = np.array(Image.open(folder / meta["image"]))[::-1] >= 128
    i, j = np.unravel_index(np.argmax(ndimage.distance_transform_edt(free)), free.shape)
    res, (x0, y0) = meta["resolution"], meta["origin"][:2]
    return x0 + (j + 0.5) * res, y0 + (i + 0.5) * res


@pytest.mark.parametrize("seed", [0, 3, 9])
def test_a_plan_covers_the_field_alone_and_in_sorties(tmp_path, seed):
    """On random fields, alone and in sorties from a pad: both plans are made and cover the
    same (flying in sorties splits the coverage, it does not change it), every flyable
    corridor to the end. (Before, the sorties of seeds 3 and 9 were planned to cover under
    half of what the single flight does, and wider margins closed the corridors.)"""

    mission, _, _ = _random_mission(tmp_path, seed)
    x, y = _widest_free_point(mission.parent)
    in_sorties = mission.with_name("sorties.yaml")
    in_sorties.write_text(mission.read_text() + f"endurance: 260\nhome: [{x:.2f}, {y:.2f}]\n")
    paths = [plan_mission(load_mission(p)).path for p in (mission, in_sorties)]
    covered = [p.coverage_fraction for p in paths]
    assert min(covered) > 0.85 and max(covered) - min(covered) <= 0.01
    for p in paths:
        assert [c for c in p.corridors if c.flyable], "no corridor found"
        assert all(c.planned_coverage > 0.97 for c in p.corridors if c.flyable)


def test_the_field_whose_margins_closed_its_corridors_is_flown_covered(tmp_path):
    """Seed 2's field was refused: every planning margin that kept its corridors open let the
    trajectory out of the free space inflated on cells, and a wider one closed them. In
    metres (docs/coverage.md [clearance]) it plans at the default radii, every corridor
    covered, and its trajectory keeps vehicle.radius + safety_radius from every occupied
    pixel's centre of its own PNG, less half a pixel and a centimetre (checked here with a
    k-d tree of the pixels, and the field's edge as the ring of pixels round the image)."""

    mission, _, _ = _random_mission(tmp_path, 2)
    plan = plan_mission(load_mission(mission))
    assert all(c.planned_coverage > 0.97 for c in plan.path.corridors if c.flyable)
    assert plan.path.corridor_coverage_fraction > 0.97
    meta = yaml.safe_load((mission.parent / "ogm.yaml").read_text())
    img = np.pad(np.array(Image.open(mission.parent / meta["image"]))[::-1], 1)
    i, j = np.nonzero(img < 128)
    res, (x0, y0) = meta["resolution"], meta["origin"][:2]
    tree = cKDTree(np.column_stack([x0 + (j - 0.5) * res, y0 + (i - 0.5) * res]))
    t, xyz = plan.dense(200_000)
    clearance = tree.query(xyz[:, :2])[0] - 0.5 * res
    assert clearance.min() >= RADIUS_M + 0.3 - 0.5 * res - 0.01 - 1e-9
