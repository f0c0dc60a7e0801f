"""Campaigns on dask.distributed: reproducible draws, every run equal to the same mission
flown alone, resuming, a killed worker, bad campaign files, the page in a browser."""

import csv
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from html_tables import table_rows
from hypothesis import given, settings
from hypothesis import strategies as st
from processes import CHROMIUM, screenshot

from drake_gnc.campaign.report import base_field, wilson_interval
from drake_gnc.campaign.spec import draw, load_campaign, prepare
from drake_gnc.config import parse_mission
from drake_gnc.planning.plan import plan_mission

ROOT = Path(__file__).resolve().parents[1]
FLAT = ROOT / "maps" / "flat_rectangle"
# Wall-clock figures differ between two flights of the same mission; nothing else may.
TIMINGS = {"sim_wall_time_s", "realtime_factor", "report_build_time_s", "replay_bytes"}


def run(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "drake_gnc", *map(str, args)], capture_output=True, text=True, **kw
    )


def _campaign(tmp_path, runs=3, seed=5, vary=None, t_final=None, name="c.yaml"):
    base = tmp_path / "base"
    if not base.exists():
        shutil.copytree(FLAT, base)
    data = {"mission": "base/mission.yaml", "runs": runs, "seed": seed}
    if t_final is not None:
        data["t_final"] = t_final
    data["vary"] = vary or {
        "seed": {"uniform_int": [0, 1000000]},
        "wind.mean": {"polar": [0.0, 4.0]},
        "vehicle.mass_error": {"normal": [0.0, 0.05]},
        "obstacles": {
            "random_cylinders": {"count": [0, 2], "radius": [0.2, 0.4], "height": [1.0, 3.0]}
        },
    }
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _rows(out):
    with open(out / "runs.csv") as f:
        return list(csv.DictReader(f))


def _without_timings(row):
    return {k: v for k, v in row.items() if k not in TIMINGS}


def test_draws_are_reproducible_and_independent_of_the_run_count(tmp_path):
    """Run r's values depend on (campaign seed, r, key) only: the same in a campaign of 4
    runs as in one of 12, again on a second reading; another seed draws others."""
    a = prepare(load_campaign(_campaign(tmp_path, runs=4, name="a.yaml")))
    b = prepare(load_campaign(_campaign(tmp_path, runs=12, name="b.yaml")))
    again = prepare(load_campaign(_campaign(tmp_path, runs=4, name="a.yaml")))
    other = prepare(load_campaign(_campaign(tmp_path, runs=4, seed=6, name="o.yaml")))
    assert a.values == again.values == b.values[:4]
    assert a.values != other.values
    assert len({v["seed"] for v in b.values}) == 12


def test_drawn_values_follow_their_distributions(tmp_path):
    """Bounds and moments of each kind over many draws; random cylinders stand in the free
    space where the vehicle flies, 3 m or more from the start, clear of each other."""
    vary = {
        "seed": {"uniform_int": [3, 7]},
        "wind.mean": {"polar": [1.0, 4.0]},
        "vehicle.mass_error": {"normal": [0.02, 0.05]},
        "wind.gust_std": {"uniform": [0.5, 1.5]},
        "sensors.vector_noise_variance": {"choice": [1e-4, 5e-4]},
        "altitude_agl": [1.8, 2.0, 2.2],
        "obstacles": {
            "random_cylinders": {"count": [1, 3], "radius": [0.2, 0.4], "height": [1.0, 3.0]}
        },
    }
    c = load_campaign(_campaign(tmp_path, runs=1, vary=vary))
    plan = plan_mission(parse_mission(c.base, c.mission_path))
    start = plan.waypoints.position[0, :2]
    n = 400
    vals = [draw(c, r, plan.field, start) for r in range(n)]
    seeds = np.array([v["seed"] for v in vals])
    assert set(seeds) == {3, 4, 5, 6, 7}
    speed = np.array([np.hypot(*v["wind.mean"][:2]) for v in vals])
    assert speed.min() >= 1.0 and speed.max() <= 4.0 and all(v["wind.mean"][2] == 0 for v in vals)
    angles = np.array([np.arctan2(v["wind.mean"][1], v["wind.mean"][0]) for v in vals])
    assert (angles > 0).mean() == pytest.approx(0.5, abs=0.1)
    mass = np.array([v["vehicle.mass_error"] for v in vals])
    assert mass.mean() == pytest.approx(0.02, abs=0.015) and mass.std() == pytest.approx(
        0.05, rel=0.2
    )
    gust = np.array([v["wind.gust_std"] for v in vals])
    assert gust.min() >= 0.5 and gust.max() <= 1.5
    assert {v["sensors.vector_noise_variance"] for v in vals} == {1e-4, 5e-4}
    assert [v["altitude_agl"] for v in vals[:4]] == [1.8, 2.0, 2.2, 1.8]
    counts = [len(v["obstacles"]) for v in vals]
    assert set(counts) == {1, 2, 3}
    for v in vals:
        cyl = v["obstacles"]
        for i, o in enumerate(cyl):
            assert 0.2 <= o["radius"] <= 0.4 and 1.0 <= o["height"] <= 3.0
            assert plan.field.inflated.is_free(np.array([o["x"]]), np.array([o["y"]]))[0]
            assert np.hypot(o["x"] - start[0], o["y"] - start[1]) >= 3.0
            for p in cyl[:i]:
                assert np.hypot(o["x"] - p["x"], o["y"] - p["y"]) >= o["radius"] + p["radius"] + 1.0


def test_wilson_interval_against_its_formula():
    # 7 of 10: p = 0.7, z = 1.96: (p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)
    lo, hi = wilson_interval(7, 10)
    assert lo == pytest.approx(0.3968, abs=1e-4) and hi == pytest.approx(0.8922, abs=1e-4)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0


@pytest.fixture(scope="module")
def local_campaign(tmp_path_factory):
    """3 full flights on a LocalCluster of 2 worker processes."""
    tmp = tmp_path_factory.mktemp("campaign")
    path = _campaign(tmp)
    out = tmp / "out"
    r = run("campaign", path, "--out", out, "--workers", 2, timeout=600)
    assert r.returncode == 0, r.stderr
    return tmp, path, out, r


def test_every_run_equals_the_mission_flown_alone(local_campaign):
    """Each row's metrics, timings aside, equal `drake-gnc fly` of that run's mission."""
    tmp, path, out, _ = local_campaign
    prepared = prepare(load_campaign(path))
    rows = _rows(out)
    assert [int(r["run"]) for r in rows] == [0, 1, 2]
    for run_index in (0, 2):
        mission = tmp / "base" / f"run{run_index}.yaml"
        mission.write_text(yaml.safe_dump(prepared.missions[run_index]))
        alone = tmp / f"alone{run_index}"
        r = run("fly", mission, "--out", alone, timeout=600)
        assert r.returncode in (0, 1), r.stderr
        m = json.loads((alone / "metrics.json").read_text())
        ran = json.loads((out / "runs" / str(run_index) / "metrics.json").read_text())
        for k, v in m.items():
            if k not in TIMINGS and k in ran:
                assert ran[k] == v, k
        assert set(m) - TIMINGS <= set(ran) | TIMINGS
    varied = rows[1]
    assert json.loads(varied["wind.mean"]) == prepared.values[1]["wind.mean"]
    assert int(varied["seed"]) == prepared.values[1]["seed"]


def test_campaign_writes_its_page_and_folders(local_campaign):
    tmp, path, out, r = local_campaign
    assert "campaign: " in r.stdout and "campaign.html" in r.stdout
    assert "runs 3/3" in r.stderr  # the progress line
    rows = _rows(out)
    for row in rows:
        folder = out / "runs" / row["run"]
        if row["mission_completed"] == "False":  # a failed flight has its whole folder
            assert (folder / "report.html").is_file() and (folder / "replay.html").is_file()
    # The worst completed flights by tracking error have theirs too.
    done = sorted(
        (r for r in rows if r["mission_completed"] == "True"),
        key=lambda r: -float(r["max_position_error_m"]),
    )
    for row in done[:3]:
        assert (out / "runs" / row["run"] / "report.html").is_file()
    page = (out / "campaign.html").read_text()
    assert "success rate" in page and "95 % CI" in page
    assert "https://" not in page and "http://" not in page
    assert CHROMIUM, "needs Debian's chromium: `make test` installs it (Makefile: sysdeps)"
    img = screenshot(out / "campaign.html", tmp / "campaign.png", "1200,2400")
    r_, g, b = img[..., 0], img[..., 1], img[..., 2]
    blue = (b > 150) & (r_ < 80) & (g > 90) & (g < 150)  # matplotlib's tab:blue
    red = (r_ > 180) & (g < 80) & (b < 80)  # and tab:red: completed and failed runs
    assert blue.sum() + red.sum() > 300, "the campaign's figures did not show"


def _history_table(out):
    return table_rows(out / "campaign.html", "history")


def test_resuming_flies_only_what_is_missing(local_campaign):
    """A resume flies only the runs without metrics, and the page keeps every command's
    runs, wall time and throughput (history.json), with the totals; runs.csv has each
    column once."""
    tmp, path, out, _ = local_campaign
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/metrics.json")}
    rows = _rows(out)
    with open(out / "runs.csv") as f:
        header = next(csv.reader(f))
    assert len(header) == len(set(header)) and "seed" in header
    (first,) = json.loads((out / "history.json").read_text())
    assert first["runs"] == [0, 1, 2] and first["flown"] == 3 and first["flights_per_minute"] > 0
    r = run("campaign", path, "--out", out, "--workers", 1, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "0 flown" in r.stdout
    assert {p: p.stat().st_mtime_ns for p in before} == before
    assert [_without_timings(x) for x in _rows(out)] == [_without_timings(x) for x in rows]
    shutil.rmtree(out / "runs" / "1")
    (out / "runs" / ".1.half-written").mkdir()  # as a worker that died writing run 1 leaves
    r = run("campaign", path, "--out", out, "--workers", 1, timeout=600)
    assert r.returncode == 0 and "1 flown" in r.stdout, r.stdout + r.stderr
    assert not list((out / "runs").glob(".*"))
    assert [_without_timings(x) for x in _rows(out)] == [_without_timings(x) for x in rows]
    history = json.loads((out / "history.json").read_text())
    assert history[0] == first and [h["runs"] for h in history] == [[0, 1, 2], [1]]
    table = _history_table(out)
    assert [row[3] for row in table] == ["3", "1", "4"]  # runs flown, then the total
    assert table[0][2] == "LocalCluster of 2 workers" and table[1][2] == "LocalCluster of 1 workers"
    assert float(table[0][4]) == pytest.approx(first["wall_s"], abs=0.05)
    for p, t in before.items():
        if p.parent.name != "1":
            assert p.stat().st_mtime_ns == t


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_killed_worker_loses_no_run(tmp_path):
    """A scheduler and two workers as separate processes; one worker is killed once runs
    have finished on both: its run in flight is flown by the other, the terminal says so,
    every run is in runs.csv once, and no finished run's metrics.json is written again (a
    result pinned on the lost worker would be recomputed, and the worst runs' folders are
    added beside it)."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    logs = [open(tmp_path / f"{name}.log", "w") for name in ("scheduler", "w0", "w1")]
    procs = [
        subprocess.Popen(
            [*dask, "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            env=env,
            stdout=logs[0],
            stderr=subprocess.STDOUT,
        )
    ]
    worker = [
        sys.executable,
        "-m",
        "distributed.cli.dask_worker",
        address,
        "--nthreads",
        "1",
        "--no-nanny",
        "--no-dashboard",
    ]
    try:
        time.sleep(3)
        for k in range(2):
            procs.append(
                subprocess.Popen(
                    [*worker, "--name", f"w{k}"],
                    env=env,
                    stdout=logs[k + 1],
                    stderr=subprocess.STDOUT,
                )
            )
        seeds = [11, 12, 13, 14, 15, 16]
        path = _campaign(tmp_path, runs=len(seeds), vary={"seed": seeds}, t_final=20.0)
        out = tmp_path / "out"
        camp = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "drake_gnc",
                "campaign",
                str(path),
                "--out",
                str(out),
                "--scheduler",
                address,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        # Kill worker 0 once two runs have finished (each worker has flown one, as a rule).
        deadline = time.time() + 300

        def finished():  # the runs' folders, not a run's staging folder (.N.xxxx) renamed away
            return [f for f in (out / "runs").glob("*/metrics.json") if f.parent.name.isdigit()]

        while len(finished()) < 2 and time.time() < deadline:
            time.sleep(0.1)
        procs[1].send_signal(signal.SIGKILL)
        written = {f: (f.stat().st_ino, f.stat().st_mtime_ns) for f in finished()}
        try:
            stdout, stderr = camp.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            camp.kill()
            w1 = (tmp_path / "w1.log").read_text()[-3000:]
            raise AssertionError(f"the campaign hung; the surviving worker's log:\n{w1}") from None
        assert camp.returncode == 0, stderr
        assert "campaign: lost worker tcp://" in stderr
        for f, stamp in written.items():
            assert (f.stat().st_ino, f.stat().st_mtime_ns) == stamp, f"{f} written again"
        assert len(written) >= 2 and any((f.parent / "report.html").is_file() for f in written)
        rows = _rows(out)
        assert sorted(int(r["run"]) for r in rows) == list(range(len(seeds)))
        assert [int(r["seed"]) for r in rows] == seeds
        for r in rows:
            m = json.loads((out / "runs" / r["run"] / "metrics.json").read_text())
            assert m["seed"] == int(r["seed"]) and m["flight_time_s"] == pytest.approx(20.0)
    finally:
        for p in procs:
            p.kill()
            p.wait()
        for f in logs:
            f.close()


@pytest.mark.parametrize(
    "text,key",
    [
        ("runs: 3\n", "mission"),
        ("mission: base/mission.yaml\nruns: 0\n", "runs"),
        ("mission: base/mission.yaml\nruns: 2\ncolour: red\n", "colour"),
        ("mission: base/nope.yaml\nruns: 2\n", "mission"),
        (
            "mission: base/mission.yaml\nruns: 2\nvary: {seed: {poisson: [1]}}\n",
            "vary.seed.poisson",
        ),
        (
            "mission: base/mission.yaml\nruns: 2\nvary: {seed: {uniform_int: [5, 1]}}\n",
            "vary.seed.uniform_int",
        ),
        ("mission: base/mission.yaml\nruns: 2\nvary: {wind.colour: [1, 2]}\n", "vary.wind.colour"),
        (
            "mission: base/mission.yaml\nruns: 2\nvary: {altitude_agl: [2.0, -1.0]}\n",
            "vary.altitude_agl",
        ),
        (
            "mission: base/mission.yaml\nruns: 2\n"
            "vary: {seed: {random_cylinders: {count: [0, 1]}}}\n",
            "vary.seed.random_cylinders",
        ),
        ("mission: base/mission.yaml\nruns: 2\nvary: {seed: []}\n", "vary.seed"),
        ("mission: base/mission.yaml\nruns: 2\nt_final: -3\n", "t_final"),
    ],
)
def test_bad_campaign_files(tmp_path, text, key):
    shutil.copytree(FLAT, tmp_path / "base")
    (tmp_path / "c.yaml").write_text(text)
    out = tmp_path / "out"
    r = run("campaign", tmp_path / "c.yaml", "--out", out, timeout=300)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert f": {key}:" in lines[0], lines[0]
    assert not out.exists()


def test_a_folder_of_another_campaign_is_refused(local_campaign, tmp_path):
    _, _, out, _ = local_campaign
    other = _campaign(tmp_path, runs=2, seed=99)
    r = run("campaign", other, "--out", out, timeout=300)
    assert r.returncode == 2 and "another campaign" in r.stderr, r.stderr


def test_a_cluster_without_workers_stops_the_campaign_instead_of_hanging(tmp_path, monkeypatch):
    """Runs wait for workers forever: with none for NO_WORKERS_S the campaign stops, says
    why, and keeps what it has (here nothing) for the same command to resume."""
    import drake_gnc.campaign.runner as campaign
    from drake_gnc.errors import ClusterError

    port = _free_port()
    scheduler = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "distributed.cli.dask_scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--no-dashboard",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(3)
        monkeypatch.setattr(campaign, "NO_WORKERS_S", 2.0)
        path = _campaign(tmp_path, runs=2, vary={"seed": [1, 2]}, t_final=2.0)
        t0 = time.time()
        with pytest.raises(ClusterError, match="no dask worker"):
            campaign.run_campaign(path, tmp_path / "out", scheduler=f"tcp://127.0.0.1:{port}")
        assert time.time() - t0 < 60
        assert not list((tmp_path / "out" / "runs").glob("*/metrics.json"))
    finally:
        scheduler.kill()
        scheduler.wait()


def _scheduler(port, log):
    return subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
         "--port", str(port), "--no-dashboard"],
        stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip


@pytest.mark.parametrize(
    "address, reason",
    [
        ("bogus", "'bogus' is not an address such as tcp://host:8786"),
        ("tcp://127.0.0.1", "'tcp://127.0.0.1' has no host:port"),
        ("tcp://127.0.0.1:1", "no dask scheduler answers at tcp://127.0.0.1:1 within 5 s"),
        ("tcp://no-such-host.invalid:8786", "no dask scheduler answers at tcp://no-such-host"),
    ],
)
def test_a_bad_scheduler_address_is_bad_input(tmp_path, address, reason):
    """Exit 2 within a few seconds, one line naming the option and why, nothing in --out."""
    path = _campaign(tmp_path, runs=2, vary={"seed": [1, 2]}, t_final=2.0)
    t0 = time.time()
    r = run("campaign", path, "--out", tmp_path / "out", "--scheduler", address)
    assert time.time() - t0 < 30
    assert r.returncode == 2, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"error: (command line): --scheduler: {reason}")
    assert not (tmp_path / "out").exists()


def test_a_lost_scheduler_stops_the_campaign_and_the_same_command_resumes(tmp_path):
    """The scheduler is killed mid-campaign: exit 1, one line saying so with the runs kept
    and the command to run again; that command, with a new scheduler and worker, flies only
    the runs missing and completes the campaign."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    worker = [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
              "--no-nanny", "--no-dashboard"]  # fmt: skip
    seeds = [21, 22, 23, 24]
    path = _campaign(tmp_path, runs=len(seeds), vary={"seed": seeds}, t_final=15.0)
    out = tmp_path / "out"
    with open(tmp_path / "cluster.log", "w") as log:
        procs = [_scheduler(port, log)]
        try:
            time.sleep(3)
            procs.append(subprocess.Popen(worker, env=env, stdout=log, stderr=subprocess.STDOUT))
            camp = subprocess.Popen(
                [sys.executable, "-m", "drake_gnc", "campaign", str(path), "--out", str(out),
                 "--scheduler", address],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
            )  # fmt: skip
            deadline = time.time() + 300
            while not list((out / "runs").glob("*/metrics.json")) and time.time() < deadline:
                time.sleep(0.1)
            for p in procs[::-1]:  # the worker too: nothing may finish after the stop
                p.kill()
                p.wait()
            _, stderr = camp.communicate(timeout=180)
            assert camp.returncode == 1, stderr
            line = stderr.strip().splitlines()[-1]
            assert line.startswith("campaign: stopped: lost the dask scheduler"), line
            done = len(list((out / "runs").glob("*/metrics.json")))
            assert f"{done} of {len(seeds)} runs are done and kept" in line
            command = line.split("run `")[1].split("`")[0]
            assert (
                command == f"drake-gnc campaign {path} --out {out.resolve()} --scheduler {address}"
            )
            for p in procs:
                p.kill()
                p.wait()
            procs = [_scheduler(port, log)]
            time.sleep(3)
            procs.append(subprocess.Popen(worker, env=env, stdout=log, stderr=subprocess.STDOUT))
            r = run(*command.split()[1:], env=env)
            assert r.returncode == 0, r.stderr
            assert f"{len(seeds) - done} flown" in r.stdout
            assert [int(row["seed"]) for row in _rows(out)] == seeds
        finally:
            for p in procs:
                p.kill()
                p.wait()


REPLAY_ON_A_THREAD = """
import gc, sys, threading
from pathlib import Path
from drake_gnc.config import load_mission
from drake_gnc.sim.mission import simulate_mission
from drake_gnc.outputs.replay import write_replay

out = simulate_mission(load_mission(sys.argv[1]), t_final=1.0)
t = threading.Thread(target=write_replay, args=(Path(sys.argv[2]), out.plan, out.log))
t.start()
t.join()
gc.collect()  # on another thread than the replay's Meshcat was made on
print("alive")
"""


def test_a_replay_written_on_a_workers_thread_does_not_end_the_process(tmp_path):
    """A dask worker runs its tasks on a thread of its own; Drake ends the process if a
    Meshcat is destroyed on another thread than its maker's, which the garbage collector
    did (the first campaign on a clean clone lost both its workers so)."""
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            REPLAY_ON_A_THREAD,
            str(FLAT / "mission.yaml"),
            str(tmp_path / "replay.html"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0 and "alive" in r.stdout, r.stderr[-2000:]
    assert (tmp_path / "replay.html").stat().st_size > 1e6


def test_the_page_counts_the_flights_by_outcome():
    """Completed flights with and without stretches left out, and each kind of failure (the
    verdict's by its rule, the re-planner's by what it says), counted once each, the most
    frequent failure first."""
    from drake_gnc.campaign.report import outcomes
    from drake_gnc.sim.verdict import battery_failure, mission_failure

    coverage = mission_failure(None, (1.0, 0.0, 0), 0.0, 10.0, 10.0, 0.5, 0.95, "corridor 1")
    metrics = {
        0: {"mission_completed": True, "coverage_lost": []},
        1: {"mission_completed": True, "coverage_lost": [{"length_m": 2.0}]},
        2: {"mission_completed": False, "failure": coverage},
        3: {"mission_completed": False, "failure": battery_failure(1, 100.0, 50.0)},
        4: {"mission_completed": False, "failure": coverage},
        5: {
            "mission_completed": False,
            "failure": "obstacle 0 at (1.00, 2.00) m blocks the way (why), and no route round "
            "it or back reaches the rest of the coverage path, which it cuts off; ...",
        },
        6: {"mission_completed": True},
        7: {"mission_completed": False, "failure": "ended 11.399 m from the last way-point"},
        8: {"mission_completed": False, "failure": "ended 0.151 m from the last way-point"},
        9: {"mission_completed": False, "failure": coverage, "infeasible": "the start ..."},
        10: {"mission_completed": True, "infeasible": None},
    }
    rows = outcomes(metrics)
    assert rows[0] == ("completed, the whole path", [0, 6, 10])
    assert rows[1] == ("completed, stretches left out (coverage_lost)", [1])
    assert rows[2] == ("failed, infeasible by construction (the draw)", [9])
    assert rows[3] == ("coverage", [2, 4])  # two each: then by name; 9 is not a real one
    assert rows[4] == ("ended # m from the last way-point", [7, 8])
    assert {k: v for k, v in rows[5:]} == {
        "battery": [3],
        "blocked: no route reaches the rest": [5],
    }
    assert sum(len(v) for _, v in rows) == len(metrics)


def test_the_success_interval_is_the_completed_flights():
    """The page's 95 % interval is Wilson's for the completed flights (3 of 10 here, by the
    formula written out), not for the failed ones: it holds 0.3, not 0.7."""
    from drake_gnc.campaign.report import summary

    metrics = {r: {"mission_completed": r < 3, "max_position_error_m": 0.001} for r in range(10)}
    s = summary(None, metrics, 1.0, 10, 1.0, 2)
    n, p, z = 10, 0.3, 1.959963984540054
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert s["success_rate"] == 0.3
    np.testing.assert_allclose(s["success_rate_95ci"], [centre - half, centre + half], atol=1e-12)
    assert s["success_rate_95ci"][0] < 0.3 < s["success_rate_95ci"][1] < 0.7
    # Two of the failures infeasible by construction: the feasible runs' rate is 3 of 8.
    for r in (8, 9):
        metrics[r]["infeasible"] = "the start is within a post's barrier"
    s = summary(None, metrics, 1.0, 10, 1.0, 2)
    assert s["success_rate"] == 0.3 and s["infeasible"] == 2
    assert s["feasible_success_rate"] == 3 / 8
    assert s["feasible_success_rate_95ci"] == wilson_interval(3, 8)
    metrics = {r: {"mission_completed": False, "infeasible": "why"} for r in range(3)}
    s = summary(None, metrics, 1.0, 3, 1.0, 2)
    assert s["feasible_success_rate"] is None and s["feasible_success_rate_95ci"] is None


@settings(max_examples=80, deadline=None)
@given(st.lists(st.one_of(st.floats(-5, 5), st.just(float("nan"))), min_size=1, max_size=40))
def test_each_cdf_reaches_one_and_counts_its_own_runs(values):
    """The page's CDFs: over a group's finite values F(x) is the share at or below x (counted
    here directly), so each group's curve ends at 1 whatever the other group's size."""
    from drake_gnc.campaign.report import empirical_cdf

    x, f = empirical_cdf(values)
    finite = [v for v in values if not math.isnan(v)]
    assert len(x) == len(finite)
    if finite:
        assert f[-1] == 1.0 and np.all(np.diff(f) > 0)
        for k in range(len(x)):
            if k == len(x) - 1 or x[k + 1] > x[k]:  # the last of equal values
                assert f[k] == sum(v <= x[k] for v in finite) / len(finite)


def test_the_page_lists_constant_keys_once_and_counts_its_percentiles(tmp_path):
    """A key varied over one value is a condition of the campaign: listed once, with no
    figure against it; the error percentiles say over how many runs they are."""
    from drake_gnc.campaign.report import summary, write_campaign_report

    vary = {"seed": {"uniform_int": [0, 1000]}, "controller.k_i": [40.0]}
    prepared = prepare(load_campaign(_campaign(tmp_path, runs=6, vary=vary)))
    metrics = {r: {"mission_completed": r != 2, "max_position_error_m": 0.001 * (r + 1)}
               for r in range(6)}  # fmt: skip
    metrics[5]["max_position_error_m"] = None  # a run that never got going
    s = summary(prepared, metrics, 1.0, 6, 1.0, 2)
    write_campaign_report(tmp_path / "c.html", prepared, metrics, s, [])
    page = (tmp_path / "c.html").read_text()
    constant = page.split('<ul id="constant">')[1].split("</ul>")[0]
    assert "controller.k_i" in constant and "40.0" in constant and "seed" not in constant
    assert "Against controller.k_i" not in page and "Against seed" in page
    rows = dict((r[0], r[1]) for r in table_rows(tmp_path / "c.html", "summary"))
    assert rows["max tracking error p50 (mm, n = 5 runs)"] == "3.00"


def test_the_page_sets_the_infeasible_failures_apart_and_maps_where_flights_failed(tmp_path):
    """Of two failed runs, the one whose draw no flight could complete (metrics'
    `infeasible`) is listed apart with its reason, the other among the real failures; the
    summary gives the feasible runs' success rate; the failure map marks each failed run's
    end over the field: the two markers' colours are in the map's picture."""
    from PIL import Image

    from drake_gnc.campaign.report import failure_map, summary, write_campaign_report

    prepared = prepare(load_campaign(_campaign(tmp_path, runs=4)))
    metrics = {r: {"mission_completed": True, "max_position_error_m": 0.001,
                   "end_position": [20.0, 10.0, 2.0]} for r in range(4)}  # fmt: skip
    metrics[1].update(mission_completed=False, failure="ended 3.000 m from the last way-point",
                      end_position=[10.0, 3.0, 2.0])  # fmt: skip
    why = "the start (0.85, -1.38) is within obstacle 0's barrier"
    metrics[3].update(mission_completed=False, failure="battery: ...", infeasible=why,
                      end_position=[5.0, 5.0, 2.0])  # fmt: skip
    s = summary(prepared, metrics, 1.0, 4, 1.0, 2)
    write_campaign_report(tmp_path / "c.html", prepared, metrics, s, [])
    real = table_rows(tmp_path / "c.html", "failures")
    apart = table_rows(tmp_path / "c.html", "infeasible")
    assert [r[0] for r in real] == ["1"] and [r[0] for r in apart] == ["3"]
    assert "within obstacle 0's barrier" in apart[0][1]
    rows = dict((r[0], r[1]) for r in table_rows(tmp_path / "c.html", "summary"))
    assert rows["success rate of the feasible runs"].startswith("66.7 %")
    assert rows["failed, infeasible by construction (the draw)"] == "1"
    png = tmp_path / "map.png"
    png.write_bytes(__import__("base64").b64decode(failure_map(base_field(prepared), prepared,
                                                               metrics)))  # fmt: skip
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    for colour in ((31, 119, 180), (255, 127, 14)):  # tab:blue, tab:orange: the two kinds
        assert (np.abs(img - colour).sum(axis=2) < 30).sum() > 20, colour


def test_the_campaigns_figures_are_those_of_its_runs():
    """summary's figures by hand: six runs with max tracking errors 1-6 mm and one without
    (not counted): the percentiles by linear interpolation between the sorted errors (p50
    3.5, p90 5.5, p99 5.95, p100 6 mm); the simulated time the sum of the flights' (one
    unknown: 0); 7 flights flown in 35 s on 2 workers: 12 a minute, 360 a core-hour; nothing
    flown in this command or no worker count: no throughput. No runs' interval is [0, 1]."""
    from drake_gnc.campaign.report import summary

    metrics = {
        r: {"mission_completed": True, "max_position_error_m": 1e-3 * (r + 1),
            "flight_time_s": 10.0}
        for r in range(6)
    }  # fmt: skip
    metrics[6] = {"mission_completed": False, "max_position_error_m": None, "flight_time_s": None}
    s = summary(None, metrics, 40.0, 7, 35.0, 2)
    pct = s["max_position_error_mm_percentiles"]
    assert pct == pytest.approx({"p50": 3.5, "p90": 5.5, "p99": 5.95, "p100": 6.0}, abs=1e-9)
    assert s["simulated_s"] == 60.0 and s["runs"] == 7 and s["completed"] == 6
    assert s["flights_per_minute"] == pytest.approx(12.0)
    assert s["flights_per_core_hour"] == pytest.approx(360.0)
    assert s["workers"] == 2 and s["wall_s"] == 40.0 and s["flying_wall_s"] == 35.0
    resumed = summary(None, metrics, 1.0, 0, 0.0, 2)
    assert "flights_per_minute" not in resumed and "flights_per_core_hour" not in resumed
    # Nothing flown with time spent (a resume that found all done), and a quick command.
    assert "flights_per_minute" not in summary(None, metrics, 40.0, 0, 35.0, 2)
    assert summary(None, metrics, 1.0, 7, 0.5, 2)["flights_per_minute"] == pytest.approx(840.0)
    on_a_scheduler = summary(None, metrics, 40.0, 7, 35.0, None)
    assert "workers" not in on_a_scheduler and "flights_per_core_hour" not in on_a_scheduler
    assert on_a_scheduler["flights_per_minute"] == pytest.approx(12.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_a_failures_kind_is_its_head_without_its_numbers():
    """The outcome table's kinds: the message before its first colon, numbers as '#', at most
    40 characters of it (a head of exactly 40 is kept whole); the re-planner's own endings by
    their words wherever they stand; a completed flight has none."""
    from drake_gnc.campaign.report import failure_kind

    assert failure_kind(None) is None
    assert (
        failure_kind("ended 10.310 m from the last way-point")
        == "ended # m from the last way-point"
    )
    assert failure_kind("collision: the airframe touched a row at t = 3 s") == "collision"
    forty = "a" * 38 + " 7"  # 40 characters, no colon
    assert failure_kind(forty) == "a" * 38 + " #"
    assert failure_kind(forty + "b: more") == "a" * 38 + " #"  # 41 before the colon: 40 kept
    assert (
        failure_kind("x: obstacle 2 at (1, 2) m blocks the corridor: y")
        == "blocked in its corridor"
    )
    assert (
        failure_kind("flight: every re-plan failed: 6 searches") == "blocked: every re-plan failed"
    )


def test_the_figures_show_each_groups_distribution_and_each_varied_key():
    """figure_series by hand for four runs (two completed): each CDF panel holds its group's
    finite values in the figure's unit, sorted, with the shares 1/n ... 1 (a run with no
    figure left out); a varied vector is drawn by its magnitude, a list of posts by its
    count, a key that took one value is not drawn against."""
    from types import SimpleNamespace

    from drake_gnc.campaign.report import FIGURES, figure_series

    metrics = {
        0: {"mission_completed": True, "max_position_error_m": 0.004, "realtime_factor": 20.0,
            "min_airframe_clearance_m": 0.3},
        1: {"mission_completed": False, "max_position_error_m": 0.010, "realtime_factor": 9.0,
            "min_airframe_clearance_m": -0.1},
        2: {"mission_completed": True, "max_position_error_m": 0.002, "realtime_factor": None,
            "min_airframe_clearance_m": 0.5},
        3: {"mission_completed": False, "max_position_error_m": None, "realtime_factor": 7.0,
            "min_airframe_clearance_m": 0.2},
    }  # fmt: skip
    values = [
        {"wind.mean": [3.0, 4.0, 0.0], "obstacles": [], "controller.k_i": 40.0,
         "sensors.model": "paper", "flag": True},
        {"wind.mean": [0.0, 1.0, 0.0], "obstacles": [{"x": 1}, {"x": 2}], "controller.k_i": 40.0,
         "sensors.model": "realistic", "flag": False},
        {"wind.mean": [0.0, 0.0, 2.0], "obstacles": [{"x": 1}], "controller.k_i": 40.0,
         "sensors.model": "paper", "flag": False},
        {"wind.mean": [1.0, 0.0, 0.0], "obstacles": [], "controller.k_i": 40.0,
         "sensors.model": "paper", "flag": True},
    ]  # fmt: skip
    prepared = SimpleNamespace(campaign=SimpleNamespace(vary=list(values[0])), values=values)
    series = figure_series(prepared, metrics)
    assert [title for title, _ in series] == [
        "Distributions", "Against wind.mean", "Against obstacles", "Against sensors.model",
        "Against flag"]  # fmt: skip
    model_err, _ = series[3][1]  # a choice: its place among the sorted values drawn
    assert model_err["xlabel"] == "sensors.model"
    np.testing.assert_allclose(model_err["completed"][0], [0.0, 0.0])  # "paper" twice
    np.testing.assert_allclose(model_err["failed"][0], [1.0, 0.0])  # "realistic", "paper"
    flag_err, _ = series[4][1]
    np.testing.assert_allclose(flag_err["completed"][0], [1.0, 0.0])
    cdfs = dict(zip([f[0] for f in FIGURES], series[0][1], strict=True))
    err = cdfs["max_position_error_m"]
    assert err["xlabel"] == "max tracking error (mm)"
    np.testing.assert_allclose(err["completed"][0], [2.0, 4.0])  # mm, sorted
    np.testing.assert_allclose(err["completed"][1], [0.5, 1.0])
    np.testing.assert_allclose(err["failed"][0], [10.0])  # run 3 has none
    np.testing.assert_allclose(err["failed"][1], [1.0])
    rtf = cdfs["realtime_factor"]
    np.testing.assert_allclose(rtf["completed"][0], [20.0])
    np.testing.assert_allclose(rtf["failed"][0], [7.0, 9.0])
    np.testing.assert_allclose(rtf["failed"][1], [0.5, 1.0])
    wind_err, wind_clear = series[1][1]
    assert wind_err["xlabel"] == "wind.mean (magnitude)"
    assert wind_err["ylabel"] == "max tracking error (mm)"
    np.testing.assert_allclose(wind_err["completed"][0], [5.0, 2.0])  # runs 0 and 2
    np.testing.assert_allclose(wind_err["completed"][1], [4.0, 2.0])
    np.testing.assert_allclose(wind_err["failed"][0], [1.0, 1.0])  # runs 1 and 3
    np.testing.assert_allclose(wind_clear["failed"][1], [-0.1, 0.2])
    posts_err, _ = series[2][1]
    assert posts_err["xlabel"] == "obstacles (count)"
    np.testing.assert_allclose(posts_err["completed"][0], [0.0, 1.0])
    np.testing.assert_allclose(posts_err["failed"][0], [2.0, 0.0])


def test_the_failure_map_shows_where_each_failed_run_ended_with_its_posts():
    """failure_layers by hand: the failed runs grouped by kind (the infeasible one hollow),
    each run's end and its posts moved into the map's local frame (the field's origin taken
    off), the completed runs' stretches left out, and no group for the completed runs."""
    from types import SimpleNamespace

    from drake_gnc.campaign.report import failure_layers

    field = SimpleNamespace(frame_origin=np.array([100.0, 200.0, 0.0]))
    metrics = {
        0: {"mission_completed": True,
            "coverage_lost": [{"from": [101.0, 202.0], "to": [104.0, 202.0]}]},
        1: {"mission_completed": False, "failure": "ended 3.000 m from the last way-point",
            "end_position": [110.0, 203.0, 2.0]},
        2: {"mission_completed": False, "failure": "battery: ...", "infeasible": "the start",
            "end_position": [105.0, 205.0, 2.0]},
        3: {"mission_completed": False, "failure": "ended 1.000 m from the last way-point",
            "end_position": None},
    }  # fmt: skip
    missions = {
        0: {"obstacles": [{"x": 150.0, "y": 250.0, "radius": 0.2, "height": 2.0}]},
        1: {"obstacles": [{"x": 111.0, "y": 204.0, "radius": 0.3, "height": 3.0}]},
        2: {},
        3: {"obstacles": [{"x": 112.0, "y": 206.0, "radius": 0.25, "height": 1.0}]},
    }
    layers = failure_layers(field, SimpleNamespace(missions=missions), metrics)
    assert layers["lost"] == [((1.0, 2.0), (4.0, 2.0))]
    groups = {g["kind"]: g for g in layers["groups"]}
    assert set(groups) == {"failed, infeasible by construction (the draw)",
                           "ended # m from the last way-point"}  # fmt: skip
    ended = groups["ended # m from the last way-point"]
    assert ended["runs"] == [1, 3] and not ended["hollow"]
    assert ended["ends"] == [(1, (10.0, 3.0))]  # run 3 has no end
    assert ended["posts"] == [(11.0, 4.0, 0.3), (12.0, 6.0, 0.25)]
    infeasible = groups["failed, infeasible by construction (the draw)"]
    assert infeasible["hollow"] and infeasible["ends"] == [(2, (5.0, 5.0))]
    assert infeasible["posts"] == []


def test_the_pages_tables_say_what_the_runs_and_the_commands_did(tmp_path):
    """campaign.html's tables read back by the standard library's parser, against figures
    worked out here: 45 runs, 41 failing one way (the outcome lists the first 40 and says
    more follow), each failed run's reason, the three worst completed runs by tracking error
    in mm, the success rate with its Wilson interval by the formula, and the history of two
    commands (one resumed, with no throughput) with their totals."""
    from drake_gnc.campaign.report import summary, write_campaign_report

    prepared = prepare(load_campaign(_campaign(tmp_path, runs=45)))
    metrics = {r: {"mission_completed": False, "end_position": [5.0, 5.0, 2.0],
                   "failure": f"ended {r}.000 m from the last way-point"}
               for r in range(41)}  # fmt: skip
    for r, err in zip(range(41, 45), (0.001, 0.004, 0.002, 0.003), strict=True):
        metrics[r] = {"mission_completed": True, "max_position_error_m": err,
                      "corridor_coverage_fraction": 0.9 + 0.01 * r - 0.41}  # fmt: skip
    s = summary(prepared, metrics, 100.0, 45, 90.0, 2)
    history = [
        {"ended_utc": "2026-12-22T06:00:00", "cluster": "LocalCluster(2)", "flown": 30,
         "wall_s": 70.0, "flying_wall_s": 60.0, "flights_per_minute": 30.0,
         "flights_per_core_hour": 900.0},
        {"ended_utc": "2026-12-22T07:00:00", "cluster": "tcp://h:8786", "flown": 15,
         "wall_s": 30.25, "flying_wall_s": 30.0, "flights_per_minute": None,
         "flights_per_core_hour": None},
    ]  # fmt: skip
    page = tmp_path / "c.html"
    write_campaign_report(page, prepared, metrics, s, history, field=base_field(prepared))
    (ended,) = [r for r in table_rows(page, "outcomes") if r[0].startswith("ended")]
    assert ended[1] == "41"
    assert ended[2] == ", ".join(str(r) for r in range(40)) + " ..."
    failures = {r[0]: r[1] for r in table_rows(page, "failures")}
    assert failures["7"] == "ended 7.000 m from the last way-point" and len(failures) == 41
    worst = [(r[0], r[1]) for r in table_rows(page, "worst")]
    assert worst == [("42", "4.00"), ("44", "3.00"), ("43", "2.00")]
    z, n, p = 1.959963984540054, 45, 4 / 45
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    rows = dict((r[0], r[1]) for r in table_rows(page, "summary"))
    assert rows["success rate"] == (
        f"{100 * p:.1f} % (95 % CI {100 * (centre - half):.1f}-{100 * (centre + half):.1f} %)"
    )
    assert rows["success rate of the feasible runs"] == rows["success rate"]  # none infeasible
    # Runs 41-44 covered 0.90-0.93 of their corridors; the failed ones are not counted.
    assert "least corridor coverage of a completed flight: 0.900." in page.read_text()
    assert table_rows(page, "history") == [
        ["1", "2026-12-22T06:00:00", "LocalCluster(2)", "30", "70.0", "60.0", "30.00", "900"],
        ["2", "2026-12-22T07:00:00", "tcp://h:8786", "15", "30.2", "30.0", "-", "-"],
        ["all", "", "", "45", "100.2", "90.0", f"{60.0 * 45 / 90.0:.2f}", ""],
    ]
