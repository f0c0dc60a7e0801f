"""`drake-gnc plan`: the files of docs/contracts.md, and bad input as one line with exit code 2."""

import csv
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bad_missions import BAD_VALUES

from drake_gnc.planning.riccati import solve_min_snap
from drake_gnc.planning.trajectory import PiecewiseReference

ROOT = Path(__file__).resolve().parents[1]
FLAT = ROOT / "maps" / "flat_rectangle"


def run(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "drake_gnc", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
    )


@pytest.fixture
def scenario(tmp_path):
    d = tmp_path / "sc"
    shutil.copytree(FLAT, d)
    return d


def test_plan_writes_design_files(tmp_path):
    out = tmp_path / "out"
    r = run("plan", FLAT / "mission.yaml", "--out", out)
    assert r.returncode == 0, r.stderr
    with open(out / "waypoints.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == "t,x,y,z,vx,vy,vz,ax,ay,az,corner,sortie".split(",")
    data = np.array(rows[1:], float)
    assert data[0, 10] == 1 and data[-1, 10] == 1
    assert np.all(data[:, 11] == 1)  # no endurance: one sortie
    npz = np.load(out / "trajectory.npz")
    design = ["t0", "x0", "t_wp", "Y", "S", "Q", "R", "t", "X", "U"]
    assert sorted(npz.files) == sorted([*design, "breaks", "coeffs"])
    assert npz["X"].shape[1] == 12 and npz["U"].shape[1] == 3
    # Samples at the way-points and the intervals' mid-points only (hours of flight stay small).
    knots = (
        np.concatenate([[npz["t0"]], npz["t_wp"]]) if npz["t0"] < npz["t_wp"][0] else npz["t_wp"]
    )
    assert np.array_equal(npz["t"], np.sort(np.r_[knots, 0.5 * (knots[:-1] + knots[1:])]))
    # The exact pieces reproduce the generator solved afresh from the file's own inputs
    # (evaluated through its matrix exponentials, not the pieces) at random times, to 1e-9.
    traj = solve_min_snap(npz["t_wp"], npz["Y"], npz["x0"], npz["S"], npz["Q"], npz["R"],
                          t0=float(npz["t0"]))  # fmt: skip
    pieces = PiecewiseReference(npz["breaks"], npz["coeffs"])
    tt = np.random.default_rng(0).uniform(traj.t0, traj.t_final, 500)
    assert np.abs(pieces.evaluate(tt) - traj.derivatives(tt)).max() < 1e-9
    D = traj.derivatives(npz["t"])
    assert np.abs(npz["X"] - D[:, :12]).max() < 1e-9 and np.abs(npz["U"] - D[:, 12:]).max() < 1e-9
    assert (out / "plan.png").stat().st_size > 1000
    assert (out / "plan.json").exists()


def _bad(scenario, tmp_path, text=None, files=None, key=None):
    if text is not None:
        (scenario / "mission.yaml").write_text(text)
    for name, content in (files or {}).items():
        (scenario / name).write_bytes(content)
    out = tmp_path / "bad_out"
    r = run("plan", scenario / "mission.yaml", "--out", out)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.stderr
    if key:
        assert f": {key}:" in lines[0], lines[0]
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".bad_out")]
    return lines[0]


BASE = "map: ogm.yaml\ndem: dem.tif\n"


def test_missing_mission(tmp_path):
    r = run("plan", tmp_path / "nope.yaml", "--out", tmp_path / "o")
    assert r.returncode == 2 and r.stderr.startswith("error: ")


@pytest.mark.parametrize(
    "text,key",
    [
        *BAD_VALUES,
        # flat_rectangle: a vine row runs along y = 2.5 for x in [2, 18]; the map ends at x 20.
        (BASE + "obstacles: [{x: 9, y: 2.5, radius: 0.2, height: 2}]\n", "obstacles[0]"),
        (BASE + "obstacles: [{x: 35, y: 2, radius: 0.2, height: 2}]\n", "obstacles[0]"),
    ],
)
def test_bad_mission_values(scenario, tmp_path, text, key):
    _bad(scenario, tmp_path, text, key=key)


def test_missing_map_file(scenario, tmp_path):
    (scenario / "ogm.png").unlink()
    _bad(scenario, tmp_path, key="image")


def test_image_not_an_image(scenario, tmp_path):
    _bad(scenario, tmp_path, files={"ogm.png": b"this is not a png"}, key="image")


def test_map_with_nothing_to_cover(scenario, tmp_path):
    from PIL import Image

    Image.new("L", (50, 40), 0).save(scenario / "ogm.png")
    _bad(scenario, tmp_path, text="map: ogm.yaml\n", key="image")


def test_corridors_that_cannot_be_joined(tmp_path):
    sys.path.insert(0, str(ROOT / "maps"))
    import make_maps

    # The rows end 1.3 m from the field's edge: the airframe and its margin (0.735 m each
    # side) fit in the corridors (1.9 m) but not round the rows' ends.
    rect = [[0.0, 0.0], [20.0, 0.0], [20.0, 10.0], [0.0, 10.0]]
    make_maps.write_scenario("narrow", rect, 0.0, [2.5, 5.0, 7.5], 1.3, (0, 0, 0), root=tmp_path)
    line = _bad(tmp_path / "narrow", tmp_path, key="verdict.min_coverage")
    assert "no way in" in line and "widen the headlands" in line, line


def test_dem_off_map(scenario, tmp_path):
    from drake_gnc.world.dem import write_dem

    write_dem(scenario / "dem.tif", np.zeros((4, 4)), 100.0, 104.0, 1.0)
    line = _bad(scenario, tmp_path, key="extent")
    assert "dem.tif" in line


def test_dem_with_nan(scenario, tmp_path):
    from drake_gnc.world.dem import write_dem

    z = np.zeros((40, 60))
    z[3, 3] = np.nan
    write_dem(scenario / "dem.tif", z, -10.0, 20.0, 1.0)
    _bad(scenario, tmp_path, key="values")


def test_failed_plan_keeps_previous_output(scenario, tmp_path):
    out = tmp_path / "bad_out"
    assert run("plan", scenario / "mission.yaml", "--out", out).returncode == 0
    before = (out / "plan.json").read_text()
    (scenario / "mission.yaml").write_text(BASE + "swath_width: -1\n")
    r = run("plan", scenario / "mission.yaml", "--out", out)
    assert r.returncode == 2
    assert (out / "plan.json").read_text() == before


def test_help_says_what_each_command_reads_and_writes():
    r = run("--help")
    assert r.returncode == 0
    for command, files in (
        ("plan", ("waypoints.csv", "plan.json", "mission.plan")),
        ("fly", ("metrics.json", "report.html", "replay.html", "log.npz")),
        ("campaign", ("runs.csv", "campaign.html", "history.json")),
    ):
        sub = run(command, "--help")
        assert sub.returncode == 0 and "reads" in sub.stdout
        text = " ".join(sub.stdout.split())
        for f in files:
            assert f in text, (command, f)
    assert "Exit codes" in r.stdout


def test_fly_says_its_verdict_last_and_nothing_of_its_libraries(tmp_path):
    """`fly` as a user runs it: the last line is the verdict with the coverage, the tracking
    error and where the outputs are, each as metrics.json has them; no INFO line of Drake's
    or of any other library on either stream."""
    import json

    out = tmp_path / "out"
    r = run("fly", ROOT / "maps/flat_rectangle/mission.yaml", "--out", out)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    last = r.stdout.strip().splitlines()[-1]
    assert last == (
        f"completed; coverage {100 * m['corridor_coverage_fraction']:.1f} % of the flyable "
        f"corridors, max tracking error {1e3 * m['max_position_error_m']:.2f} mm; "
        f"outputs in {out.resolve()} (open report.html)"
    )
    for stream in (r.stdout, r.stderr):
        assert "INFO" not in stream and "Meshcat listening" not in stream
