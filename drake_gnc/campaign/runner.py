"""Monte Carlo campaigns (`drake-gnc campaign`): many flights of one base mission, its keys
varied run by run, flown on dask.distributed (docs/campaigns.md).

- `load_campaign` reads and checks CAMPAIGN.yaml; `draw` gives run r's varied values, a pure
  function of (campaign seed, r, key): the same campaign draws the same runs in any order,
  on any machine, and a resumed campaign draws nothing anew.
- `fly_run` is the task a worker runs: one flight, its `metrics.json` written atomically
  under DIR/runs/<run>/ (the whole flight folder for a failed flight). A worker keeps the
  plans and diagrams it built, per base mission: a diagram flies again in a new Context.
- `run_campaign` drives it: a LocalCluster of worker processes, or a running scheduler;
  only the runs without a `metrics.json` are flown; a worker that dies has its runs flown
  elsewhere (the scheduler reschedules them); then the worst flights are flown again with
  their folders, and `runs.csv` and `campaign.html` are written.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import shutil
import sys
import time
import traceback
import zlib
from pathlib import Path

from drake_gnc.campaign.spec import Prepared, _signature, load_campaign, prepare
from drake_gnc.config import parse_mission
from drake_gnc.errors import ClusterError, InputError
from drake_gnc.outputs.folders import atomic_folder
from drake_gnc.outputs.metrics import outcome_metrics

NO_WORKERS_S = 60.0  # s with no worker and runs waiting before a campaign stops


# ----------------------------------------------------------------------------- the task

_PLANS: dict = {}  # this worker's plans and diagrams, by the mission parts they depend on
_LOOPS: dict = {}
CACHED_LOOPS = 8


def _plan_key(mission):
    """The mission with what the planner does not read reset: obstacles (sensed in flight),
    seed, the air, the sensors, the controller, the re-planner, the verdict."""
    from drake_gnc.config import (
        ControllerConfig,
        ReplannerConfig,
        SensorConfig,
        VerdictConfig,
    )

    return dataclasses.replace(
        mission,
        obstacles=(),
        seed=0,
        wind=None,
        sensors=SensorConfig(),
        controller=ControllerConfig(),
        replanner=ReplannerConfig(),
        verdict=VerdictConfig(),
        vehicle=dataclasses.replace(mission.vehicle, mass_error=0.0, inertia_error=0.0),
    )


def _plan_and_loop(mission):
    from drake_gnc.planning.plan import check_obstacles, plan_mission
    from drake_gnc.sim.diagram import build_closed_loop

    key = _plan_key(mission)
    if key not in _PLANS:
        _PLANS[key] = plan_mission(key)
    plan = dataclasses.replace(_PLANS[key], mission=mission)
    check_obstacles(mission, plan.field)
    loop_key = dataclasses.replace(mission, seed=0)
    if loop_key not in _LOOPS:
        while len(_LOOPS) >= CACHED_LOOPS:
            _LOOPS.pop(next(iter(_LOOPS)))
        _LOOPS[loop_key] = build_closed_loop(plan)
    return plan, _LOOPS[loop_key]


def fly_run(mission_data, mission_path, run_dir, t_final=None, folder=False):
    """One campaign flight; writes `run_dir` atomically (metrics.json, and with `folder` or
    when the flight fails, everything `fly` writes); returns its metrics. A run that fails
    with our bug records it as its failure instead of losing the run."""
    from drake_gnc.outputs.flight_folder import write_flight
    from drake_gnc.sim.mission import simulate_mission

    mission = parse_mission(mission_data, mission_path)
    try:
        plan, loop = _plan_and_loop(mission)
        outcome = simulate_mission(mission, plan, loop, t_final=t_final)
    except Exception as e:  # an InputError was ruled out before; this is ours
        metrics = {
            "mission_completed": False,
            "failure": f"internal error: {type(e).__name__}: {e}",
            "seed": mission.seed,
            "traceback": traceback.format_exc(),
        }
        with atomic_folder(run_dir) as tmp:
            (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        return metrics
    metrics = outcome_metrics(outcome)
    if folder or not metrics["mission_completed"]:
        return write_flight(outcome, run_dir, metrics).metrics
    with atomic_folder(run_dir) as tmp:
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


# --------------------------------------------------------------------------- the driver


def _write_atomic(path: Path, text: str):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class CampaignProgress:
    """One line on stderr: runs done and failed of all, and the time left."""

    def __init__(self, total, stream=sys.stderr):
        self.total, self.stream = total, stream
        self.tty = stream.isatty()
        self.t0 = time.perf_counter()
        self._last = -1e9

    def __call__(self, done, failed, todo_done, todo):
        wall = time.perf_counter() - self.t0
        if not self.tty and todo_done < todo and wall - self._last < 15.0:
            return  # a log file gets a line every 15 s, a terminal one line redrawn
        self._last = wall
        left = wall / todo_done * (todo - todo_done) if todo_done else float("nan")
        frac = done / self.total
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        line = f"[{bar}] runs {done}/{self.total}  failed {failed}  left {left:6.0f} s"
        self.stream.write(("\r" if self.tty else "") + line + ("" if self.tty else "\n"))
        if self.tty and done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def _client(workers, scheduler):
    from distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler, timeout="30s"), None
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=40,
    )
    return Client(cluster), cluster


def run_campaign(path, out, workers=None, scheduler=None, progress=None) -> dict:
    """The whole campaign into `out`; returns its summary (campaign_report.summary)."""
    from drake_gnc.campaign.report import summary, write_campaign_report

    campaign = load_campaign(path)
    prepared = prepare(campaign)
    out = Path(out).resolve()
    sig = _signature(prepared)
    stamp = out / "campaign.json"
    if stamp.exists():
        try:
            same = json.loads(stamp.read_text()) == json.loads(json.dumps(sig))
        except (OSError, ValueError):
            same = False
        if not same:
            raise InputError(out, "(folder)", "holds another campaign's runs: give another --out")
    elif out.exists() and any(out.iterdir()):
        raise InputError(out, "(folder)", "exists and is not a campaign folder")
    (out / "runs").mkdir(parents=True, exist_ok=True)
    _write_atomic(stamp, json.dumps(sig, indent=1) + "\n")
    runs_dir = out / "runs"
    for stale in runs_dir.glob(".*"):  # a run's folder half-written by a worker that died
        shutil.rmtree(stale, ignore_errors=True)

    def done(run):
        return (runs_dir / str(run) / "metrics.json").is_file()

    todo = [r for r in range(campaign.runs) if not done(r)]
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    client = cluster = None
    try:
        fly_wall = 0.0
        if todo:
            client, cluster = _client(workers, scheduler)
            fly_wall = _fly_all(client, prepared, todo, runs_dir, progress)
        metrics = {r: _read(runs_dir, r) for r in range(campaign.runs)}
        worst = _worst(metrics, runs_dir)
        if worst:  # flown again (the same flight: same seed) to write their folders
            if client is None:
                client, cluster = _client(workers, scheduler)
            _fly_all(client, prepared, worst, runs_dir, None, folder=True)
            metrics.update({r: _read(runs_dir, r) for r in worst})
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    wall = time.perf_counter() - t0
    _write_atomic(out / "runs.csv", runs_csv(prepared, metrics))
    s = summary(prepared, metrics, wall, len(todo), fly_wall, workers if not scheduler else None)
    write_campaign_report(out / "campaign.html", prepared, metrics, s)
    return s


def _read(runs_dir, run):
    return json.loads((runs_dir / str(run) / "metrics.json").read_text())


def _worst(metrics, runs_dir):
    """The completed runs with the largest tracking error that have no folder yet."""
    from drake_gnc.campaign.report import WORST as n

    flown = [r for r, m in metrics.items() if m.get("mission_completed")]
    flown.sort(key=lambda r: -(metrics[r].get("max_position_error_m") or 0.0))
    return [r for r in flown[:n] if not (runs_dir / str(r) / "report.html").is_file()]


def _fly_all(client, prepared, runs, runs_dir, progress, folder=False):
    """Fly `runs` on the cluster; returns the wall time from submission to the last."""
    from distributed import wait

    t0 = time.perf_counter()
    c = prepared.campaign
    futures = {
        client.submit(
            fly_run,
            prepared.missions[r],
            str(c.mission_path),
            str(runs_dir / str(r)),
            c.t_final,
            folder,
            key=f"drake-gnc-run-{r}-{zlib.crc32(json.dumps(prepared.values[r]).encode())}"
            + ("-folder" if folder else ""),
            pure=False,
            retries=1,
        ): r
        for r in runs
    }
    already = c.runs - len(runs)
    failed = sum(
        1
        for r in range(c.runs)
        if r not in futures.values()
        and (runs_dir / str(r) / "metrics.json").is_file()
        and not _read(runs_dir, r).get("mission_completed")
    )
    finished, pending, idle_since = 0, set(futures), None
    while pending:
        try:
            done, pending = wait(pending, timeout=5.0, return_when="FIRST_COMPLETED")
        except TimeoutError:  # none ended in the last 5 s
            done = set()
        for future in done:
            m = future.result()
            finished += 1
            failed += 0 if m.get("mission_completed") else 1
            if progress:
                progress(already + finished, failed, finished, len(runs))
        # Runs wait for workers forever: with none for a while, say so and stop (resumable).
        if pending and not client.scheduler_info().get("workers"):
            idle_since = idle_since or time.perf_counter()
            if time.perf_counter() - idle_since > NO_WORKERS_S:
                raise ClusterError(
                    f"no dask worker for {NO_WORKERS_S:.0f} s with {len(pending)} runs to fly; "
                    "the runs done are kept: start workers and run the same command again"
                )
        else:
            idle_since = None
    return time.perf_counter() - t0


def runs_csv(prepared: Prepared, metrics: dict) -> str:
    """runs.csv: `run`, each varied key, each metrics key (lists and mappings as JSON)."""
    keys = list(prepared.campaign.vary)
    mkeys = []
    for r in sorted(metrics):
        for k in metrics[r]:
            if k not in mkeys and k != "traceback":
                mkeys.append(k)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["run", *keys, *mkeys])

    def cell(v):
        if isinstance(v, (list, dict)):
            return json.dumps(v, separators=(",", ":"))
        if v is None:
            return ""
        return repr(v) if isinstance(v, float) else v

    for r in sorted(metrics):
        w.writerow(
            [
                r,
                *(cell(prepared.values[r][k]) for k in keys),
                *(cell(metrics[r].get(k)) for k in mkeys),
            ]
        )
    return buf.getvalue()
