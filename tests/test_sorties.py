"""Battery sorties (docs/sorties.md): the split against brute force, every corridor once,
transits in the free space, take-off and landing at home, the endurance kept in flight, bad
`endurance` / `home` refused; and the flight log streamed to disk equal to the one in memory."""

import dataclasses
import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.common.eigen_geometry import Quaternion

from drake_gnc.config import load_mission
from drake_gnc.errors import InputError
from drake_gnc.math.rotations import rotations
from drake_gnc.outputs.metrics import outcome_metrics
from drake_gnc.outputs.report import sortie_sections
from drake_gnc.planning.plan import plan_mission
from drake_gnc.planning.sorties import TOUCHDOWN_GAP_M, _split
from drake_gnc.sim import flight_log
from drake_gnc.sim.diagram import build_closed_loop
from drake_gnc.sim.flight_log import MemoryLog, StreamedLog, save_log
from drake_gnc.sim.mission import simulate_mission

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "maps"))
import make_maps  # noqa: E402

FLAT = ROOT / "maps" / "flat_rectangle" / "mission.yaml"


def _mission(path=FLAT, **keys):
    return dataclasses.replace(load_mission(path), **keys)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.integers(1, 12), min_size=1, max_size=7),
    st.lists(st.integers(0, 6), min_size=14, max_size=14),
    st.integers(0, 3),
    st.integers(14, 40),
)
def test_split_is_the_best_of_all_splits(cover, transit, climb, usable):
    """The dynamic programme's cuts spend the least time off the coverage of all 2^(n-1)
    ways to cut the order, each sortie within `usable` (or it refuses when none fits)."""
    n = len(cover)
    cum = np.concatenate([[0], np.cumsum(cover)])

    def coverage_s(a, b):
        return float(cum[b + 1] - cum[a])

    def transit_s(kind, j):
        return float(transit[j if kind == "in" else 7 + j])

    def off(a, b):
        return 2 * climb + transit_s("in", a) + transit_s("out", b)

    best = None
    for mask in itertools.product((0, 1), repeat=n - 1):
        cuts, a = [], 0
        for j, cut in enumerate(mask):
            if cut:
                cuts.append((a, j))
                a = j + 1
        cuts.append((a, n - 1))
        if all(off(a, b) + coverage_s(a, b) <= usable for a, b in cuts):
            cost = sum(off(a, b) for a, b in cuts)
            best = cost if best is None else min(best, cost)
    if best is None:
        with pytest.raises(InputError, match="endurance"):
            _split(n, usable, climb, transit_s, coverage_s, "m.yaml")
        return
    cuts = _split(n, usable, climb, transit_s, coverage_s, "m.yaml")
    assert [a for a, _ in cuts] == [0] + [b + 1 for _, b in cuts[:-1]] and cuts[-1][1] == n - 1
    assert all(off(a, b) + coverage_s(a, b) <= usable for a, b in cuts)
    assert sum(off(a, b) for a, b in cuts) == pytest.approx(best)


def _densify(polyline, step=0.02):
    out = [polyline[:1]]
    for a, b in zip(polyline[:-1], polyline[1:], strict=True):
        k = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        out.append(a + (b - a) * (np.arange(1, k + 1)[:, None] / k))
    return np.concatenate(out)


def _check_sorties(plan, slope):
    """The plan's sorties against its coverage path and its field, whose ground is the plane
    z = slope[0] x + slope[1] y + slope[2] (make_maps' DEM, which bilinear reproduces)."""
    m, path, field, w = plan.mission, plan.path, plan.field, plan.waypoints
    mains = [
        (tuple(path.vertices[k]), tuple(path.vertices[k + 1]))
        for k, kind in enumerate(path.kinds)
        if kind == "main"
    ]
    flown = []
    for s in plan.sorties:
        v = s.polyline
        flown += [
            (tuple(v[k]), tuple(v[k + 1])) for k, kind in enumerate(s.kinds) if kind == "main"
        ]
        # Transits stay where the airframe's centre may go, checked on a fine densification.
        for k, kind in enumerate(s.kinds):
            if kind == "transit":
                p = _densify(v[k : k + 2])
                assert field.inflated.is_free(p[:, 0], p[:, 1]).all()
        # Take-off from rest on the pad at home and landing there, within the endurance.
        home = v[0]
        assert np.array_equal(v[-1], home)
        # On the pad the hull's sphere is TOUCHDOWN_GAP_M from the plane (its normal distance).
        a, b, c = slope
        i, j = np.searchsorted(w.t, [s.t_takeoff_s, s.t_landing_s])
        for k in (i, j):
            x, y, z = w.position[k]
            assert np.allclose([x, y], home) and not w.velocity[k].any()
            gap = (z - (a * x + b * y + c)) / np.sqrt(1 + a * a + b * b) - m.vehicle.radius_m
            assert gap == pytest.approx(TOUCHDOWN_GAP_M, abs=1e-6)  # the DEM's float32 heights
        assert np.all(w.sortie[i : j + 1] == s.index)
        if m.endurance_s is not None:
            assert s.t_landing_s - s.t_takeoff_s <= m.endurance_s * (1 - m.endurance_reserve)
    # Every main segment once, in the ISOA order.
    assert flown == mains


@pytest.mark.parametrize(
    "theta, headland, slope, endurance",
    [(0.0, 3.0, (0.0, 0.0, 0.0), 230.0), (27.0, 4.0, (0.05, -0.03, 1.0), 300.0)],
)
def test_sorties_cover_every_corridor_once_from_home(tmp_path, theta, headland, slope, endurance):
    poly = [(0, 0), (34, 0), (36, 22), (2, 24)]
    make_maps.write_scenario(
        "field", poly, theta, np.arange(2.5, 22, 2.5), headland, slope, root=tmp_path
    )
    base = load_mission(tmp_path / "field" / "mission.yaml")
    plan = plan_mission(dataclasses.replace(base, endurance_s=endurance))
    assert len(plan.sorties) >= 2
    _check_sorties(plan, slope)
    f = plan.sortie_figures
    assert f["transit_lower_bound_m"] <= f["transit_m"]
    # A home of the user's: the far corner of the headland.
    x0, x1, y0, y1 = plan.field.grid.extent
    free = np.argwhere(plan.field.inflated.free)
    far = free[np.argmax(free[:, 0] + free[:, 1])]
    home = np.array(plan.field.grid.cell_centres(far[0], far[1]), float)
    plan = plan_mission(dataclasses.replace(base, endurance_s=endurance, home=tuple(home)))
    assert np.allclose(plan.sorties[0].polyline[0], home)
    _check_sorties(plan, slope)


def test_flown_sorties_take_off_and_land_at_home_within_endurance():
    mission = _mission(endurance_s=150.0, battery_swap_s=20.0)
    out = simulate_mission(mission)
    m = outcome_metrics(out)
    assert m["mission_completed"], m["failure"]
    plan, log = out.plan, out.log
    assert [s["sortie"] for s in m["sorties"]] == [1, 2]
    pad = plan.waypoints.position[0]
    for s, fig in zip(plan.sorties, m["sorties"], strict=True):
        mine = log["sortie"] == s.index
        t, p = log["t"][mine], log["position"][mine]
        assert t[0] == pytest.approx(s.t_takeoff_s, abs=1e-6)  # on the ticks' grid
        assert np.linalg.norm(p[0] - pad) < 1e-12  # from rest on the pad
        assert np.linalg.norm(p[-1] - pad) < 0.01  # landed on it
        assert t[-1] - t[0] <= mission.endurance_s
        assert np.linalg.norm(log["velocity"][mine][0]) == 0.0
        assert fig["landing_error_m"] < 0.01
    # The hull never dipped into the ground: it stops TOUCHDOWN_GAP_M over the pad.
    assert m["min_airframe_clearance_by_kind_m"]["ground"] > 0.04


def test_a_sortie_over_its_endurance_is_not_completed():
    """Planned within 150 s, flown on a battery of 100 s: the verdict says so."""
    mission = _mission(endurance_s=150.0, battery_swap_s=20.0)
    plan = plan_mission(mission)
    short = dataclasses.replace(plan, mission=dataclasses.replace(mission, endurance_s=100.0))
    m = outcome_metrics(simulate_mission(short.mission, short))
    assert not m["mission_completed"] and m["failure"].startswith("battery: sortie 1 flew")


def test_streamed_log_equals_the_log_in_memory(tmp_path):
    mission = _mission(endurance_s=150.0, battery_swap_s=20.0)
    plan = plan_mission(mission)
    loop = build_closed_loop(plan)
    memory = simulate_mission(mission, plan, loop, t_final=4.0, sink=MemoryLog()).log
    streamed = simulate_mission(
        mission, plan, loop, t_final=4.0, sink=StreamedLog(tmp_path / "raw")
    ).log
    assert memory.keys() == streamed.keys() and len(memory["t"]) == 2001
    for k in memory:
        assert memory[k].dtype == streamed[k].dtype
        assert np.array_equal(memory[k], streamed[k]), k
    save_log(tmp_path / "a.npz", memory, (1.0, 2.0, 3.0))
    save_log(tmp_path / "b.npz", streamed, (1.0, 2.0, 3.0))
    a, b = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    assert sorted(a.files) == sorted(memory)
    for k in a.files:
        assert np.array_equal(a[k], b[k]), k
    assert np.array_equal(a["position"], memory["position"] + [1.0, 2.0, 3.0])


def test_streamed_log_read_a_few_rows_at_a_time(tmp_path, monkeypatch):
    """A streamed log's row reads (ranges, chosen rows, rows at times, sorties' runs), with
    blocks of 7 rows against numpy on the same arrays held whole."""
    rng = np.random.default_rng(8)
    n = 500
    whole = {
        "t": np.cumsum(rng.uniform(0.001, 0.01, n)),
        "sortie": np.repeat(np.arange(1, 6, dtype=np.int16), [90, 1, 200, 9, 200]),
        "position": rng.normal(size=(n, 3)),
        "flag": rng.random(n) > 0.5,
    }
    sink, a = StreamedLog(tmp_path / "raw"), 0
    while a < n:
        b = min(a + int(rng.integers(1, 60)), n)
        sink.append({k: v[a:b] for k, v in whole.items()})
        a = b
    stored = sink.result()
    monkeypatch.setattr(flight_log, "BLOCK_ROWS", 7)
    assert flight_log.length(stored) == n
    for a, b in ((0, 1), (6, 8), (499, 500), (13, 401)):
        assert np.array_equal(
            flight_log.read_rows(stored, "position", a, b), whole["position"][a:b]
        )
    index = np.sort(rng.choice(n, 80, replace=False))
    for k in whole:
        assert np.array_equal(flight_log.take(stored, k, index), whole[k][index]), k
    times = np.sort(rng.uniform(-1.0, whole["t"][-1] + 1.0, 300))
    expected = np.minimum(np.searchsorted(whole["t"], times), n - 1)
    assert np.array_equal(flight_log.rows_at(stored, times), expected)
    first = np.r_[0, np.cumsum([90, 1, 200, 9])]
    stops = np.r_[first[1:], n]
    runs = {s: (int(a), int(b)) for s, a, b in zip(range(1, 6), first, stops, strict=True)}
    assert flight_log.sortie_rows(stored) == runs
    got = np.concatenate([r["flag"] for _, r in flight_log.blocks(stored, ("flag",))])
    assert np.array_equal(got, whole["flag"])


def test_metrics_read_in_blocks_equal_the_whole_logs(tmp_path, monkeypatch):
    """A short flight in two sorties: its metrics.json figures from the streamed log read 7
    rows at a time equal those of the log held in memory read whole (the sums of the RMS
    figures to rounding)."""
    mission = _mission(endurance_s=150.0, battery_swap_s=20.0)
    plan = plan_mission(mission)
    loop = build_closed_loop(plan)
    memory = simulate_mission(mission, plan, loop, t_final=12.0, sink=MemoryLog())
    streamed = simulate_mission(mission, plan, loop, t_final=12.0, sink=StreamedLog(tmp_path / "r"))
    whole = outcome_metrics(memory)
    monkeypatch.setattr(flight_log, "BLOCK_ROWS", 7)
    parts = outcome_metrics(streamed)
    for k in ("sim_wall_time_s", "realtime_factor"):
        whole.pop(k), parts.pop(k)
    rms = [k for k in whole if k.startswith("rms_")]
    assert {k: v for k, v in parts.items() if k not in rms} == {
        k: v for k, v in whole.items() if k not in rms
    }
    for k in rms:
        np.testing.assert_allclose(parts[k], whole[k], rtol=1e-12)


def test_report_has_a_section_for_each_sortie_flown():
    """The report's sortie sections, for two sorties flown (a log of their rows and their
    metrics): one section each, with its own figures."""
    plan = plan_mission(_mission(endurance_s=150.0, battery_swap_s=20.0))
    assert len(plan.sorties) >= 2
    rng = np.random.default_rng(9)
    sortie = np.repeat(np.array([1, 2], np.int16), [40, 60])
    position = rng.uniform(0.0, 10.0, (100, 3))
    log = {"t": np.arange(100) * 0.002, "sortie": sortie, "position": position,
           "reference_position": position + 0.001}  # fmt: skip
    figures = {"t_takeoff_s": 0.0, "flight_time_s": 1.0, "planned_flight_time_s": 1.0,
               "landing_error_m": 0.001, "min_airframe_clearance_m": 0.4}  # fmt: skip
    metrics = {"sorties": [{"sortie": k, **figures, "max_position_error_m": 0.002 * k}
                           for k in (1, 2)]}  # fmt: skip
    html = sortie_sections(plan, log, metrics)
    assert [html.count(f"<h3>Sortie {k}</h3>") for k in (1, 2, 3)] == [1, 1, 0]
    assert html.count("<table>") == 2 and "4.00" in html  # sortie 2's 4 mm


def test_vectorised_rotations_match_drake():
    q = np.random.default_rng(3).normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = rotations(q)
    for qk, Rk in zip(q, R, strict=True):
        assert np.abs(Quaternion(qk).rotation() - Rk).max() < 1e-14


@pytest.mark.parametrize(
    "text, key",
    [
        ("endurance: -5\n", "endurance"),
        ("endurance: 0\n", "endurance"),
        ("endurance: 10\n", "endurance"),  # no segment fits in 8 s
        ("home: [500.0, 3.0]\n", "home"),  # off the map
        ("home: [10.0, 0.0]\n", "home"),  # inside the first row
        ("home: [10.0, 0.6]\n", "home"),  # beside a row, nearer than the airframe allows
        ("home: [1.0]\n", "home"),
        ("home: [12.0, 3.75]\nobstacles: [{x: 12.0, y: 4.0, radius: 0.2, height: 2.0}]\n", "home"),
        ("endurance_reserve: 1.5\n", "endurance_reserve"),
    ],
)
def test_bad_endurance_or_home_exits_2(tmp_path, text, key):
    mission = tmp_path / "mission.yaml"
    mission.write_text(FLAT.read_text().replace("map: ogm.yaml", f"map: {FLAT.parent}/ogm.yaml")
                       .replace("dem: dem.tif", f"dem: {FLAT.parent}/dem.tif") + text)  # fmt: skip
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "drake_gnc", "plan", str(mission), "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {mission}: {key}:"), r.stderr
    assert not out.exists()
