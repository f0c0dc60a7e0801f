"""Corridors in metres (docs/coverage.md [clearance], [corridors], [width]): on vineyards drawn
at random (tests/vineyards.py) and rasterised at 0.05 to 0.2 m cells, at any angle, every
corridor the airframe fits is flown and none it does not fit is entered; the same field at
three cell sizes plans the same corridors; refusals say what is too narrow and why."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from vineyards import NEED_M, RADIUS_M, SAFETY_M, Vineyard, random_vineyard

from drake_gnc.config import load_mission
from drake_gnc.errors import InputError
from drake_gnc.planning.corridors import find_corridors, row_direction
from drake_gnc.planning.isoa import _densify, plan_coverage
from drake_gnc.planning.plan import check_coverage, plan_mission
from drake_gnc.world.clearance import Clearance

INFLATION_M = RADIUS_M + SAFETY_M
# A dozen random fields a property in `make test`; DRAKE_GNC_EXAMPLES=500 to search deeper.
EXAMPLES = int(os.environ.get("DRAKE_GNC_EXAMPLES", "12"))
SLOW = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _plan(v: Vineyard, res):
    grid = v.grid(res)
    return grid, plan_coverage(grid, Clearance(grid), v.spacing, INFLATION_M, 0.1)


def _match(v: Vineyard, corridors):
    """Each drawn corridor's detected parts: those whose measured centre lies within a
    quarter of the drawn corridor's width of its centre line (cross-track)."""
    d, n = v.axes()
    centres, _ = v.corridor_centres()
    out = []
    for sc in centres:
        mine = []
        for c in corridors:
            s = (c.samples - np.asarray(v.origin)) @ n
            if abs(float(np.median(s)) - sc) < 0.25 * v.spacing:
                mine.append(c)
        out.append(mine)
    return out


def _inside_band(v: Vineyard, points, k, shrink):
    """Which points lie inside drawn corridor k's band, `shrink` in from its canopy edges and
    along its rows."""
    d, n = v.axes()
    rel = np.asarray(points) - np.asarray(v.origin)
    u, s = rel @ d, rel @ n
    centres, (u0, u1) = v.corridor_centres()
    half = 0.5 * v.widths_m[k] - shrink
    return (np.abs(s - centres[k]) < half) & (u > u0 + shrink) & (u < u1 - shrink)


@SLOW
@given(seed=st.integers(0, 10**6), res=st.sampled_from([0.05, 0.1, 0.2]))
def test_every_corridor_that_fits_is_covered_and_none_that_does_not_is_entered(seed, res):
    """On a random vineyard: each corridor drawn a cell wider than the airframe needs is found
    flyable and planned covered to 97 % or more; each drawn a cell narrower is found not
    flyable and the planned path never enters it (its interior, half a cell in from its
    canopy); the path keeps vehicle.radius + safety_radius from every occupied cell's centre
    less half a cell, by brute force."""
    v = random_vineyard(np.random.default_rng(seed))
    grid, path = _plan(v, res)
    pts = _densify(path.vertices, 0.5 * res)
    fits_all = [w > NEED_M for w in v.widths_m]
    for k, (fits, parts) in enumerate(zip(fits_all, _match(v, path.corridors), strict=True)):
        assert parts, f"corridor {k} not found"
        if fits:
            assert all(c.flyable for c in parts), [(c.width_m, c.reason) for c in parts]
            assert all(c.planned_coverage >= 0.97 for c in parts)
        else:
            assert not any(c.flyable for c in parts), [c.width_m for c in parts]
            assert not _inside_band(v, pts, k, 0.5 * res).any(), "entered a narrow corridor"
    i, j = np.nonzero(np.pad(~grid.free, 1, constant_values=True))
    tree = cKDTree(
        np.column_stack([grid.origin[0] + (j - 0.5) * res, grid.origin[1] + (i - 0.5) * res])
    )
    assert (tree.query(pts)[0] - 0.5 * res).min() >= INFLATION_M - 0.5 * res - 1e-9


@SLOW
@given(seed=st.integers(0, 10**6))
def test_the_same_field_at_three_cell_sizes_plans_the_same_corridors(seed):
    """One field drawn at 0.05, 0.1 and 0.2 m cells, its rows at a random angle: the same
    corridors are found, flyable the same, and their widths agree to a cell of the coarser
    drawing."""
    v = random_vineyard(np.random.default_rng(seed))
    found = []
    for res in (0.05, 0.1, 0.2):
        grid = v.grid(res)
        theta = row_direction(grid)
        assert theta is not None
        assert abs(np.remainder(np.degrees(theta) - v.theta_deg + 90.0, 180.0) - 90.0) < 0.5
        parts = _match(v, find_corridors(grid, theta, v.spacing, NEED_M))
        found.append((res, [([c.flyable for c in p], [c.width_m for c in p]) for p in parts]))
    (_, fine), *coarser = found
    for res, other in coarser:
        for (fly_a, w_a), (fly_b, w_b) in zip(fine, other, strict=True):
            # A cross-path (gaps in two neighbouring rows, 3 m or more together) may cut a
            # corridor in two at one cell size and not at another: the same ground either way.
            assert (all(fly_a), any(fly_a)) == (all(fly_b), any(fly_b))
            assert abs(min(w_a) - min(w_b)) <= res + 0.05


@settings(max_examples=30, deadline=None)
@given(
    theta=st.floats(0.0, 180.0),
    res=st.sampled_from([0.05, 0.1, 0.2]),
    width=st.floats(1.2, 2.2),
)
def test_a_corridors_width_is_the_drawn_one_to_a_cell(theta, res, width):
    """Three corridors drawn `width` m wide at any angle and cell size measure that width to
    within a cell (a raster's own uncertainty: an edge's cells turn at the nearest cell), and
    to within 0.4 of a cell where the rows are oblique (the staircase averaged out)."""
    v = Vineyard(theta, 0.5, [width] * 3, 16.0, 4.0, 1.5)
    grid = v.grid(res)
    corridors = find_corridors(grid, np.radians(theta), v.spacing, NEED_M)
    parts = [p for p in _match(v, corridors) if p]
    assert len(parts) == 3
    phi = abs(np.remainder(theta + 45.0, 90.0) - 45.0)  # the rows' angle to the nearest axis
    tol = 0.4 * res if 5.0 < phi < 40.0 else res
    for p in parts:
        assert abs(min(c.width_m for c in p) - width) <= tol + 0.01


def test_a_post_on_the_map_cuts_its_corridor_into_parts():
    """A post drawn on the map in a corridor's middle (0.4 m across, one cell per 5 cm) leaves
    0.75 m each side of it: the corridor is cut there into a flyable part on each side, flown
    in and back out, and a part too narrow to fly, with its width."""
    v = Vineyard(0.0, 0.5, [1.9, 1.9, 1.9], 20.0, 4.0, 1.5)
    grid = v.grid(0.05)
    centres, (u0, _) = v.corridor_centres()
    i, j = grid.to_cell(np.array([u0 + 10.0]), np.array([centres[1]]))
    grid.free[int(i[0]) - 4 : int(i[0]) + 4, int(j[0]) - 4 : int(j[0]) + 4] = False
    grid._padded = None
    path = plan_coverage(grid, Clearance(grid), v.spacing, INFLATION_M, 0.1)
    parts = _match(v, path.corridors)[1]
    assert [c.flyable for c in parts] == [True, False, True]
    assert parts[1].width_m < NEED_M and "wide" in parts[1].reason
    assert all(c.planned_coverage > 0.97 for c in parts if c.flyable)
    assert _match(v, path.corridors)[0][0].planned_coverage > 0.97


def test_no_corridor_that_fits_is_refused_naming_widths_and_keys(tmp_path):
    """Every corridor 1.3 m wide: the plan is refused (exit 2) saying the widths found, the
    width needed and the keys that set it."""
    v = Vineyard(20.0, 0.5, [1.3, 1.3, 1.3], 14.0, 4.0, 1.5)
    mission = v.write(tmp_path / "narrow", 0.1)
    with pytest.raises(InputError) as e:
        plan_mission(load_mission(mission))
    assert e.value.key == "safety_radius"
    found = re.search(r"they are ([\d., ]+) m wide", e.value.message).group(1)
    assert all(abs(float(w) - 1.3) <= 0.1 for w in found.split(", "))  # a cell at 0.1 m
    assert f"needs {NEED_M:.2f} m" in e.value.message
    assert "vehicle.radius" in e.value.message and "safety_radius" in e.value.message
    r = subprocess.run(
        [sys.executable, "-m", "drake_gnc", "plan", str(mission), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_a_utm_field_plans_its_corridors_and_lists_the_narrow_one(tmp_path):
    """A field in UTM (5e6 m from the CRS's origin) at 0.1 m cells, one corridor too narrow:
    `plan` prints how many corridors are flyable and covered and the skipped one with its
    width; plan.json's table has every corridor, its centre line in UTM, width, flyable,
    reason and planned coverage, and the corridors' coverage."""
    v = Vineyard(
        33.0, 0.5, [1.75, 1.2, 1.75, 1.75], 18.0, 4.0, 1.5, origin=(412_345.0, 4_938_765.0)
    )
    mission = v.write(tmp_path / "utm", 0.1, crs="EPSG:32632")
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "drake_gnc", "plan", str(mission), "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert "corridors: 4 found, 3 flyable" in r.stdout and "100.0% of them covered" in r.stdout
    skipped = re.search(r"skipped: 2 \(([\d.]+) m wide, 1\.47 m needed\)", r.stdout)
    assert skipped and abs(float(skipped.group(1)) - 1.2) <= 0.1
    plan = json.loads((out / "plan.json").read_text())
    table = plan["corridors"]
    assert [c["flyable"] for c in table] == [True, False, True, True]
    assert table[1]["reason"].startswith(f"{table[1]['width_m']:.2f} m wide")
    assert plan["corridor_coverage_fraction"] > 0.97
    d, n = v.axes()
    centres, _ = v.corridor_centres()
    for c, sc in zip(table, centres, strict=True):
        line = np.asarray(c["centre_line"]) - np.asarray(v.origin)
        assert np.abs(line @ n - sc).max() < 0.1  # in the CRS's coordinates, on the corridor
        assert abs(c["width_m"] - v.widths_m[table.index(c)]) < 0.1


def test_the_coverage_rule_refuses_a_plan_just_under_its_threshold():
    """verdict.min_coverage pinned at its threshold: a plan covering exactly the minimum
    passes, one a thousandth under (94.9 %) is refused naming the share and the corridor missed."""
    from types import SimpleNamespace

    from drake_gnc.planning.corridors import Corridor

    def corridor(index, length, covered):
        c = Corridor(index, 0.0, length, 1.9, 1.9, np.zeros(2), np.zeros((2, 2)),
                     np.zeros((2, 2)), np.ones(2), flyable=True)  # fmt: skip
        c.planned_coverage = covered
        return c

    for covered, refused in ((0.9, False), (0.898, True)):
        path = SimpleNamespace(corridors=[corridor(1, 50.0, 1.0), corridor(2, 50.0, covered)])
        path.corridor_coverage_fraction = (50.0 + 50.0 * covered) / 100.0
        mission = SimpleNamespace(
            path="m.yaml", verdict=SimpleNamespace(min_coverage=0.95), vehicle=None
        )
        field = SimpleNamespace(inflation_m=INFLATION_M)
        if refused:
            with pytest.raises(InputError, match=r"covers 94\.9% .* corridor 2 \(90% covered"):
                check_coverage(mission, field, path)
        else:
            check_coverage(mission, field, path)


def test_the_coverage_rule_of_a_flight_at_its_threshold():
    """verdict.min_coverage on a flight (sim.verdict.mission_failure): a flight that flew
    exactly the minimum share of its flyable corridors is completed; a thousandth less is
    not, and the reason names the share flown and the corridors missed."""
    from drake_gnc.sim.verdict import mission_failure

    fine = (1.0, None, None)
    assert mission_failure(None, fine, 0.0, 10.0, 10.0, 0.95, 0.95, "corridor 2") is None
    why = mission_failure(None, fine, 0.0, 10.0, 10.0, 0.949, 0.95, "corridor 2 (89% flown)")
    assert why.startswith("coverage: the flight flew 94.9% of the flyable corridors")
    assert "verdict.min_coverage (95%)" in why and "corridor 2 (89% flown)" in why


@pytest.fixture(scope="module")
def tight_flight(tmp_path_factory):
    """The shipped tight vineyard flown by `fly`."""
    from drake_gnc.cli import main

    out = tmp_path_factory.mktemp("tight") / "out"
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    assert main(["fly", str(root / "maps" / "tight_rows" / "mission.yaml"), "--out", str(out)]) == 0
    return root / "maps" / "tight_rows", out


def test_the_tight_vineyard_is_flown_down_every_corridor(tight_flight):
    """maps/tight_rows (rows 2.2 m apart, 0.5 m canopy: corridors of 1.7 m, 0.23 m more
    than the airframe needs): every corridor found 1.7 m wide to a cell, flyable, planned;
    the flight completed, and the share of each corridor's centre line the flown path
    passed within its half width of, computed here from log.npz by brute force, is over
    97 % and is what metrics.json says to 2 %; the hull kept from every occupied pixel's
    square of the map's PNG the safety radius less what the cells cannot tell (docs/
    coverage.md [clearance]: 0.71 of a cell and the plan's centimetre) and a centimetre of
    tracking (a k-d tree of the pixels' centres, less half a diagonal: a bound below the
    squares' distance)."""
    import yaml
    from PIL import Image

    field, out = tight_flight
    plan = json.loads((out / "plan.json").read_text())
    m = json.loads((out / "metrics.json").read_text())
    assert m["mission_completed"], m["failure"]
    table = plan["corridors"]
    assert len(table) == 6 and all(c["flyable"] for c in table)
    assert all(abs(c["width_m"] - 1.7) <= 0.1 for c in table)
    log = np.load(out / "log.npz")
    flown = cKDTree(log["position"][:, :2])
    shares = []
    for c in table:
        line = np.asarray(c["centre_line"])
        pts = np.concatenate([a + (b - a) * np.linspace(0, 1, 200)[:, None]
                              for a, b in zip(line[:-1], line[1:], strict=True)])  # fmt: skip
        shares.append(float(np.mean(flown.query(pts)[0] <= 0.5 * c["width_m"])))
    assert min(shares) > 0.97
    reported = [c["flown_coverage"] for c in m["corridors"]]
    np.testing.assert_allclose(reported, shares, atol=0.02)
    assert m["corridor_coverage_fraction"] > 0.97
    meta = yaml.safe_load((field / "ogm.yaml").read_text())
    img = np.array(Image.open(field / meta["image"]))[::-1]
    i, j = np.nonzero(img < 128)
    res, (x0, y0) = meta["resolution"], meta["origin"][:2]
    squares = cKDTree(np.column_stack([x0 + (j + 0.5) * res, y0 + (i + 0.5) * res]))
    # A square's nearest point is at most half a diagonal from its centre.
    nearest = squares.query(log["position"][:, :2])[0] - res / np.sqrt(2.0)
    assert nearest.min() - RADIUS_M >= SAFETY_M - res / np.sqrt(2.0) - 0.02


@pytest.mark.parametrize(
    "headland, expected",
    [(1.2, "no way in"), (1.6, "too short for the turn"), (2.0, None)],
)
def test_a_headland_too_short_is_said_where_and_why(tmp_path, headland, expected):
    """Three 1.9 m corridors (the airframe fits them) whose rows end `headland` m from the
    field's edge: 1.2 m is narrower than the airframe's 1.47 m, so no corridor can be
    entered; 1.6 m takes the airframe but not the smoothed trajectory's turn (it cuts the
    corner by some 0.19 m); 2.0 m flies every corridor. The refusals say which and why."""
    v = Vineyard(0.0, 0.5, [1.9, 1.9, 1.9], 14.0, headland, 2.5)
    mission = v.write(tmp_path / "f", 0.1)
    if expected is None:
        assert plan_mission(load_mission(mission)).path.corridor_coverage_fraction > 0.97
        return
    with pytest.raises(InputError, match=expected) as e:
        plan_mission(load_mission(mission))
    assert "widen the headlands" in e.value.message


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), res=st.sampled_from([0.05, 0.1, 0.2]))
def test_the_cheap_clearance_bound_never_exceeds_the_clearance(seed, res):
    """Clearance.lower_bound (the planner's dense check trusts it to rule points out) is at
    most the clearance, by brute force (distance to the nearest occupied cell's centre, the
    ring round the map included, less half a cell), and within a cell's diagonal of it on
    the map; off the map it rules nothing out."""
    from drake_gnc.world.grid import OccupancyGrid

    rng = np.random.default_rng(seed)
    free = rng.random((40, 50)) > 0.08
    grid = OccupancyGrid(free, res, np.array([rng.uniform(-5, 5), rng.uniform(-5, 5)]))
    x0, y0 = grid.origin
    pts = np.column_stack(
        [x0 + rng.uniform(-1, 51, 4000) * res, y0 + rng.uniform(-1, 41, 4000) * res]
    )
    i, j = np.nonzero(np.pad(~free, 1, constant_values=True))
    tree = cKDTree(np.column_stack([x0 + (j - 0.5) * res, y0 + (i - 0.5) * res]))
    truth = tree.query(pts)[0] - 0.5 * res
    bound = Clearance(grid).lower_bound(pts)
    on = (pts[:, 0] >= x0) & (pts[:, 0] < x0 + 50 * res) & (pts[:, 1] >= y0)
    on &= pts[:, 1] < y0 + 40 * res
    assert (bound <= truth + 1e-6).all()
    assert (truth[on] - bound[on] <= res * np.sqrt(2) + 1e-6).all()
    assert np.isneginf(bound[~on]).all()
