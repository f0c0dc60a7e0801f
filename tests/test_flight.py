"""Issue 6: `drake-gnc fly` end to end, its files, the browser test, atomic output, --seed."""

import json
import re
import shutil
import signal

import numpy as np
import pytest
from html_tables import table_rows
from processes import CHROMIUM, page_after, screenshot, start_fly

from drake_gnc.cli import main
from drake_gnc.outputs.flight_folder import fly

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
BARS_M = {"flat_rectangle": 2.8e-3, "tilted_hexagon": 4.1e-3}
DESIGN_KEYS = {
    "mission_completed",
    "max_position_error_m",
    "rms_position_error_m",
    "max_pointing_error_deg",
    "min_obstacle_clearance_m",
    "max_corridor_excursion_m",
    "coverage_fraction",
    "path_length_m",
    "flight_time_s",
    "sim_wall_time_s",
    "realtime_factor",
    "seed",
}


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    base = tmp_path_factory.mktemp("flights")
    out = {}
    for s in BARS_M:
        assert main(["fly", str(ROOT / "maps" / s / "mission.yaml"), "--out", str(base / s)]) == 0
        out[s] = base / s
    return out


@pytest.mark.parametrize("scenario", sorted(BARS_M))
def test_full_flight_writes_design_files_and_meets_the_bar(flights, scenario):
    d = flights[scenario]
    for name in (
        "waypoints.csv",
        "trajectory.npz",
        "plan.json",
        "log.npz",
        "metrics.json",
        "replay.html",
        "report.html",
        "diagram.dot",
    ):
        assert (d / name).is_file(), name
    m = json.loads((d / "metrics.json").read_text())
    assert DESIGN_KEYS <= set(m)
    assert m["mission_completed"] is True
    assert m["max_position_error_m"] < BARS_M[scenario]
    assert m["max_corridor_excursion_m"] == 0.0
    assert m["min_obstacle_clearance_m"] is None  # the shipped scenarios have no obstacles
    # The hexagon's slanted rim lies beyond swath/2 of any line parallel to the rows that
    # keeps the airframe's 0.435 m + 0.3 m from the edge: 0.87 of it is reached.
    assert m["coverage_fraction"] > {"flat_rectangle": 0.95, "tilted_hexagon": 0.85}[scenario]
    # The safety radius kept from everything, less what the map's cells cannot tell: the
    # plan keeps it from the occupied cells' centres less a centimetre (docs/coverage.md
    # [clearance]); a cell's square reaches half its diagonal nearer; a centimetre of tracking.
    res = float(
        re.search(r"resolution: ([0-9.]+)", (ROOT / "maps" / scenario / "ogm.yaml").read_text())[1]
    )
    assert m["min_airframe_clearance_m"] > 0.3 - res / np.sqrt(2.0) - 0.02
    assert m["min_airframe_clearance_by_kind_m"]["obstacles"] is None
    json.loads((d / "metrics.json").read_text(), parse_constant=pytest.fail)  # strict JSON
    log_rotors = np.load(d / "log.npz")["rotor_thrust"]
    assert log_rotors.shape[1] == 4 and log_rotors.min() > 0 and log_rotors.max() < 30
    assert m["seed"] == 0
    # Every figure from the log: recompute two of them from log.npz.
    log = np.load(d / "log.npz")
    t = log["t"]
    assert np.all(np.diff(t) > 0) and abs(t[1] - t[0] - 0.002) < 1e-9  # controller samples
    w = t > 5.0
    err = np.linalg.norm(log["position"][w] - log["reference_position"][w], axis=1)
    assert m["max_position_error_m"] == pytest.approx(err.max(), rel=1e-12)
    assert m["flight_time_s"] == pytest.approx(t[-1] - t[0])
    assert m["realtime_factor"] == pytest.approx(m["flight_time_s"] / m["sim_wall_time_s"])
    # The replay is the Meshcat static export, under 5 MB for the ~120 s flight.
    assert (d / "replay.html").stat().st_size < 5e6


def test_report_and_replay_contents(flights):
    d = flights["flat_rectangle"]
    report = (d / "report.html").read_text()
    figs = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,', report)
    for fig in ("Fig. 9", "Fig. 10", "Fig. 11", "Fig. 12", "Fig. 13", "Figs. 14-15"):
        assert any(fig in f for f in figs), fig
    assert any("16-18" in f for f in figs) and any("20-21" in f for f in figs)
    assert 'href="replay.html"' in report
    assert "http://" not in report.replace("http://www.w3.org/", "")
    assert "https://" not in report
    if shutil.which("dot"):
        assert "<svg" in report and (d / "diagram.svg").is_file()
    dot = (d / "diagram.dot").read_text()
    for system in ("controller", "imu", "reference", "plant", "propellers", "rotor_limits"):
        assert system in dot, system
    replay = (d / "replay.html").read_text()
    # Self-contained: nothing the page loads comes from the network.
    assert not re.search(r"<(script|link|img|iframe)[^>]+(src|href)=[\"']?https?:", replay)


def test_browser_renders_replay_and_report(flights, tmp_path):
    assert CHROMIUM, "needs Debian's chromium: `make test` installs it (Makefile: sysdeps)"
    d = flights["flat_rectangle"]
    img = screenshot(d / "replay.html", tmp_path / "replay.png")
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    terrain = (g > r + 15) & (g > b + 25)  # the terrain's green, lit
    assert terrain.mean() > 0.05, "the 3D scene did not render"
    assert img.std() > 10
    img = screenshot(d / "report.html", tmp_path / "report.png", "1000,2600")
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    blue = (b > 150) & (r < 80) & (g > 90) & (g < 150)  # matplotlib's tab:blue lines
    assert blue.sum() > 200, "the report's figures did not show"


def test_interrupted_flight_leaves_no_output(tmp_path):
    out = tmp_path / "run"

    def interrupt(t, t_end, wall):
        if t >= 2.0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fly(ROOT / "maps" / "flat_rectangle" / "mission.yaml", out, progress=interrupt)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_sigint_from_the_shell_leaves_no_output(tmp_path):
    out = tmp_path / "run"
    proc = start_fly(ROOT / "maps/flat_rectangle/mission.yaml", out)
    seen = ""
    while "RTF" not in seen:  # into the simulation: its progress bar is showing
        c = proc.stderr.read(1)
        assert c, f"the flight ended before it was interrupted: {seen}"
        seen += c
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    err = seen + err
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_seed_changes_the_noise_and_nothing_else(tmp_path):
    mission = ROOT / "maps" / "flat_rectangle" / "mission.yaml"
    a = fly(mission, tmp_path / "a", seed=0, t_final=3.0)
    b = fly(mission, tmp_path / "b", seed=5, t_final=3.0)
    assert (a.out / "waypoints.csv").read_bytes() == (b.out / "waypoints.csv").read_bytes()

    def untimed(path):
        plan = json.loads(path.read_text())
        del plan["coverage"]["planning_time_s"], plan["trajectory"]["solve_time_s"]
        return plan

    assert untimed(a.out / "plan.json") == untimed(b.out / "plan.json")
    ta, tb = np.load(a.out / "trajectory.npz"), np.load(b.out / "trajectory.npz")
    for k in ta.files:
        np.testing.assert_array_equal(ta[k], tb[k])
    la, lb = np.load(a.out / "log.npz"), np.load(b.out / "log.npz")
    np.testing.assert_array_equal(la["reference_position"], lb["reference_position"])
    assert np.abs(la["measured_b1"] - lb["measured_b1"]).max() > 1e-3
    assert a.metrics["seed"] == 0 and b.metrics["seed"] == 5


def test_log_rate_thins_the_log_and_not_the_metrics(flights, tmp_path):
    """`log: {rate: 50}` stores every 10th controller sample (500 Hz) and the last: log.npz
    at least five times smaller, its rows the full log's rows at those times; the metrics are
    the full-rate flight's (they are computed before storing), timings aside."""
    full = flights["flat_rectangle"]
    mission = tmp_path / "m"
    shutil.copytree(ROOT / "maps" / "flat_rectangle", mission)
    with open(mission / "mission.yaml", "a") as f:
        f.write("log: {rate: 50}\n")
    out = tmp_path / "out"
    fly(mission / "mission.yaml", out)
    a, b = np.load(full / "log.npz"), np.load(out / "log.npz")
    assert (full / "log.npz").stat().st_size >= 5 * (out / "log.npz").stat().st_size
    n = len(a["t"])
    want = np.append(np.arange(0, n, 10), [] if (n - 1) % 10 == 0 else [n - 1]).astype(int)
    np.testing.assert_array_equal(b["t"], a["t"][want])
    np.testing.assert_allclose(np.diff(b["t"][:-1]), 0.02, atol=1e-9)
    for key in a.files:
        np.testing.assert_array_equal(b[key], a[key][want], err_msg=key)
    stamps = np.array([ns for ns, _ in _mcap(out / "log.mcap")[0]["/pose"]]) * 1e-9
    np.testing.assert_allclose(stamps, b["t"], atol=1e-9)  # log.mcap at the same rate
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (full, out))
    timings = {"sim_wall_time_s", "realtime_factor", "report_build_time_s", "replay_bytes"}
    assert {k: v for k, v in ma.items() if k not in timings} == {
        k: v for k, v in mb.items() if k not in timings
    }


def test_the_missions_own_tracking_limit_is_the_verdicts(flights, tmp_path):
    """verdict.max_position_error is the limit the flight is judged by, at its threshold: E is
    the largest |position - reference| after the 5 s transient in the default flight's log;
    the same flight with the limit at 0.8 E is not completed, naming the key, and at 1.25 E
    it is."""
    log = np.load(flights["flat_rectangle"] / "log.npz")
    late = log["t"] > 5.0
    err = float(np.linalg.norm(log["position"] - log["reference_position"], axis=1)[late].max())
    results = {}
    for factor in (0.8, 1.25):
        mission = tmp_path / f"m{factor}"
        shutil.copytree(ROOT / "maps" / "flat_rectangle", mission)
        with open(mission / "mission.yaml", "a") as f:
            f.write(f"verdict: {{max_position_error: {factor * err!r}}}\n")
        results[factor] = fly(mission / "mission.yaml", tmp_path / f"out{factor}").metrics
    assert results[1.25]["mission_completed"] is True, results[1.25]["failure"]
    assert results[0.8]["mission_completed"] is False
    assert "(verdict.max_position_error)" in results[0.8]["failure"]
    assert f"{0.8 * err:g} m" in results[0.8]["failure"]
    # The report's rule table says which rule and by how much.
    for factor, want in ((0.8, "NO"), (1.25, "yes")):
        rules = table_rows(tmp_path / f"out{factor}" / "report.html", "rules")
        (row,) = [r for r in rules if r[0].startswith("tracking error")]
        assert row[1] == f"<= {1e3 * factor * err:g} mm" and row[3] == want
    assert {r[3] for r in table_rows(tmp_path / "out1.25" / "report.html", "rules")} <= {
        "yes",
        "n/a",
    }


def _mcap(path):
    """Every message of an MCAP file by topic, read with the `mcap` library's reader (not our
    writer), with the channels' schemas."""
    from mcap.reader import make_reader

    topics, schemas = {}, {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            schemas[channel.topic] = (schema.name, schema.encoding, json.loads(schema.data))
            assert channel.message_encoding == "json"
            topics.setdefault(channel.topic, []).append(
                (message.log_time, json.loads(message.data))
            )
    return topics, schemas


def test_log_mcap_holds_the_flight_for_foxglove(flights):
    """log.mcap: at least five channels with JSON Schemas whose fields give their units; the
    pose in Foxglove's PoseInFrame layout at every stored sample (>= 10 Hz) over the whole
    flight, equal to log.npz; the tracking error |position - reference| of log.npz; the
    verdict of metrics.json at the end."""
    d = flights["flat_rectangle"]
    topics, schemas = _mcap(d / "log.mcap")
    log = np.load(d / "log.npz")
    m = json.loads((d / "metrics.json").read_text())
    assert len(topics) >= 5
    for need in ("/pose", "/velocity", "/reference", "/tracking_error", "/rotors", "/imu"):
        assert need in topics, need
    assert schemas["/pose"][0] == "foxglove.PoseInFrame"
    for topic, (_, encoding, schema) in schemas.items():
        assert encoding == "jsonschema"
        described = [
            p for k, p in schema["properties"].items() if k not in ("timestamp", "frame_id", "pose")
        ]
        assert all("description" in p for p in described), topic
    pose = topics["/pose"]
    t = np.array([ns for ns, _ in pose]) * 1e-9
    np.testing.assert_allclose(t, log["t"], atol=1e-9)
    assert np.diff(t).max() <= 0.1 and t[-1] == pytest.approx(m["flight_time_s"], abs=1e-6)
    xyz = np.array([[msg["pose"]["position"][a] for a in "xyz"] for _, msg in pose])
    np.testing.assert_allclose(xyz, log["position"], rtol=0, atol=1e-6)
    wxyz = np.array([[msg["pose"]["orientation"][a] for a in "wxyz"] for _, msg in pose])
    np.testing.assert_allclose(wxyz, log["quaternion_wxyz"], rtol=0, atol=1e-9)
    assert {msg["frame_id"] for _, msg in pose} == {"map"}
    err = np.array([msg["error"] for _, msg in topics["/tracking_error"]])
    want = np.linalg.norm(log["position"] - log["reference_position"], axis=1)
    np.testing.assert_allclose(err, want, rtol=1e-9, atol=1e-12)
    rotors = np.array([msg["thrust"] for _, msg in topics["/rotors"]])
    np.testing.assert_allclose(rotors, log["rotor_thrust"], rtol=1e-9)
    (end,) = topics["/verdict"]
    assert (
        end[1]["mission_completed"] == m["mission_completed"] and end[1]["failure"] == m["failure"]
    )
    assert end[0] == pose[-1][0]


def test_the_replay_is_titled_by_its_verdict_and_has_a_legend(flights):
    """replay.html's title names the mission and its verdict (metrics.json's), and a legend
    over the scene names every colour the scene uses: on these fields (30 m and 44 m across)
    the vehicle itself is larger than a marker would be, and no lidar flies."""
    for name, d in flights.items():
        page = (d / "replay.html").read_text()
        m = json.loads((d / "metrics.json").read_text())
        verdict = "completed" if m["mission_completed"] else "not completed"
        assert f"<title>drake_gnc replay: {name}, {verdict}" in page
        legend = page.split('<div id="legend"')[1].split('<div id="readout"')[0]
        for label in ("terrain", "vine rows", "obstacles", "way-points", "planned", "flown",
                      "pointing"):  # fmt: skip
            assert label in legend, label
        assert "marker" not in legend and "lidar" not in legend
        assert legend.count("background:rgb(") == 7


def test_the_replays_readout_follows_the_animation(flights, tmp_path):
    """After 3 s of the page's time the readout under the legend shows the frame then
    playing: its time about 3 s in, and the speed and tracking error log.npz has then."""
    assert CHROMIUM, "needs Debian's chromium: `make test` installs it (Makefile: sysdeps)"
    d = flights["flat_rectangle"]
    dom = page_after(d / "replay.html", 3.0, tmp_path / "profile")
    text = re.search(r'<div id="readout"[^>]*>([^<]*)<', dom).group(1)
    got = re.fullmatch(r"t (\S+) s\s+speed (\S+) m/s\s+tracking error (\S+) mm", text.strip())
    t, speed, err = (float(v) for v in got.groups())
    assert 2.0 <= t <= 3.5, text  # the page's own start takes some of the 3 s
    log = np.load(d / "log.npz")
    i = int(np.argmin(np.abs(log["t"] - t)))  # the readout's sample, 10 a second, shown to 0.1 s
    near = np.abs(log["t"] - log["t"][i]) <= 0.051
    speeds = np.linalg.norm(log["velocity"][near], axis=1)
    errors = 1e3 * np.linalg.norm(log["position"][near] - log["reference_position"][near], axis=1)
    assert speeds.min() - 0.006 <= speed <= speeds.max() + 0.006
    assert errors.min() - 0.06 <= err <= errors.max() + 0.06


def test_coverage_is_of_the_flown_path(tmp_path):
    """A flight stopped at 60 s of its 116 s: its corridor coverage is the share of the
    corridors' centre lines (plan.json) that the flown positions (log.npz) passed within half
    the corridor's width of, measured here by brute force every centimetre; not the plan's."""
    from scipy.spatial import cKDTree

    out = tmp_path / "out"
    res = fly(ROOT / "maps/flat_rectangle/mission.yaml", out, t_final=60.0)
    m = res.metrics
    assert m["mission_completed"] is False  # it ended before the mission's end
    corridors = [
        c for c in json.loads((out / "plan.json").read_text())["corridors"] if c["flyable"]
    ]
    flown = cKDTree(np.load(out / "log.npz")["position"][:, :2])
    covered = total = 0.0
    for c in corridors:
        line = np.array(c["centre_line"])
        for a, b in zip(line[:-1], line[1:], strict=True):
            n = max(2, int(np.linalg.norm(b - a) / 0.01))
            pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
            near = flown.query(pts)[0] <= c["width_m"] / 2
            covered += near.sum()
            total += n
    share = covered / total
    assert 0.2 < share < 0.8  # the test means something: part of the field was flown
    assert m["corridor_coverage_fraction"] == pytest.approx(share, abs=0.02)
