"""Monte Carlo campaigns (`drake-gnc campaign`): many flights of one base mission, its keys
varied run by run, flown on dask.distributed (docs/campaigns.md).

- `load_campaign` reads and checks CAMPAIGN.yaml; `draw` gives run r's varied values, a pure
  function of (campaign seed, r, key): the same campaign draws the same runs in any order,
  on any machine, and a resumed campaign draws nothing anew.
- `fly_run` is the task a worker runs: one flight, its `metrics.json` written atomically
  under DIR/runs/<run>/ (the whole flight folder for a failed flight). A worker keeps the
  plans and diagrams it built, per base mission: a diagram flies again in a new Context.
- `run_campaign` drives it: a LocalCluster of worker processes, or a running scheduler;
  only the runs without a `metrics.json` are flown; a worker that dies has its runs in
  flight flown elsewhere, and a lost scheduler stops the campaign for the same command to
  resume (docs/campaigns.md has every fault); then the worst flights are flown again to add
  their folders, and `runs.csv`, `history.json` and `campaign.html` are written.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import os
import shutil
import sys
import time
import traceback
import zlib
from pathlib import Path

from tqdm import tqdm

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
    """One campaign flight; writes `run_dir` atomically (metrics.json, and when the flight
    fails, everything `fly` writes); returns its metrics. With `folder`, a run already flown
    gets the rest of its flight folder beside its metrics.json, which is never written twice.
    A run whose files are there already is not flown again (a task the scheduler runs a
    second time). A run that fails with our bug records it as its failure instead of losing
    the run."""
    from drake_gnc.outputs.flight_folder import write_flight
    from drake_gnc.sim.mission import simulate_mission

    logging.getLogger("drake").setLevel(logging.WARNING)  # no Meshcat port a folder written
    run_dir = Path(run_dir)
    done = run_dir / ("report.html" if folder else "metrics.json")
    if done.is_file():
        return json.loads((run_dir / "metrics.json").read_text())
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
    if folder and (run_dir / "metrics.json").is_file():
        _add_folder(outcome, run_dir, metrics)
        return json.loads((run_dir / "metrics.json").read_text())
    if folder or not metrics["mission_completed"]:
        return write_flight(outcome, run_dir, metrics).metrics
    with atomic_folder(run_dir) as tmp:
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


def _add_folder(outcome, run_dir, metrics):
    """The flight folder's files but metrics.json into `run_dir`, each by an atomic rename and
    the report last: its presence says the folder is whole."""
    from drake_gnc.outputs.flight_folder import write_flight

    staged = run_dir.with_name(f".{run_dir.name}.folder")  # hidden: swept as stale on resume
    shutil.rmtree(staged, ignore_errors=True)
    write_flight(outcome, staged, metrics)
    for f in sorted(staged.iterdir(), key=lambda f: f.name == "report.html"):
        if f.name != "metrics.json":
            os.replace(f, run_dir / f.name)
    shutil.rmtree(staged)


# --------------------------------------------------------------------------- the driver


def _write_atomic(path: Path, text: str):
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# s to reach a given scheduler before the address is bad input (dask's default is 30 s).
SCHEDULER_CONNECT_S = 5.0


def _connect(scheduler):
    """A client of the running scheduler at `scheduler`; InputError (exit 2) for an address
    that is malformed or that does not answer within SCHEDULER_CONNECT_S."""
    from distributed import Client
    from distributed.comm import parse_address

    where = ("(command line)", "--scheduler")
    try:
        scheme, loc = parse_address(scheduler, strict=True)
    except (ValueError, TypeError):
        raise InputError(
            *where, f"{scheduler!r} is not an address such as tcp://host:8786"
        ) from None
    host, _, port = loc.rpartition(":")
    if scheme in ("tcp", "tls") and not (host and port.isdigit()):
        raise InputError(*where, f"{scheduler!r} has no host:port") from None
    try:
        return Client(scheduler, timeout=f"{SCHEDULER_CONNECT_S}s")
    except (OSError, TimeoutError) as e:
        reason = " ".join(str(e).split()) or type(e).__name__
        raise InputError(
            *where,
            f"no dask scheduler answers at {scheduler} within {SCHEDULER_CONNECT_S:.0f} s "
            f"({reason})",
        ) from None


def _local_cluster(workers):
    from distributed import Client, LocalCluster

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
    if workers is not None and workers < 1:
        raise InputError("(command line)", "--workers", f"must be >= 1, got {workers}")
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
    client = cluster = None
    if scheduler:  # a bad address is refused before anything is written
        client = _connect(scheduler)
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
        _write_atomic(stamp, json.dumps(sig, indent=1) + "\n")
        runs_dir = out / "runs"
        for stale in runs_dir.glob(".*"):  # a run's folder half-written by a worker that died
            shutil.rmtree(stale, ignore_errors=True)

        todo = [r for r in range(campaign.runs) if not _done(runs_dir, r)]
        workers = workers or os.cpu_count() or 1
        t0 = time.perf_counter()
        resume = f"drake-gnc campaign {Path(path).resolve()} --out {out}" + (
            f" --scheduler {scheduler}" if scheduler else ""
        )
        fly_wall = 0.0
        if todo:
            if client is None:
                client, cluster = _local_cluster(workers)
            fly_wall = _fly_all(client, prepared, todo, runs_dir, progress, resume)
        metrics = {r: _read(runs_dir, r) for r in range(campaign.runs)}
        worst = _worst(metrics, runs_dir)
        if worst:  # flown again (the same flight: same seed) to write their folders
            if client is None:
                client, cluster = _local_cluster(workers)
            _fly_all(client, prepared, worst, runs_dir, None, resume, folder=True)
            metrics.update({r: _read(runs_dir, r) for r in worst})
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    wall = time.perf_counter() - t0
    _write_atomic(out / "runs.csv", runs_csv(prepared, metrics))
    s = summary(prepared, metrics, wall, len(todo), fly_wall, workers if not scheduler else None)
    history = _history(out, todo, s, scheduler)
    write_campaign_report(out / "campaign.html", prepared, metrics, s, history)
    return s


def _history(out, flown, s, scheduler):
    """history.json: one entry a command that flew runs (when, the runs, its wall and flying
    time, the cluster and its throughput), this command's added; returns the entries."""
    path = out / "history.json"
    try:
        entries = json.loads(path.read_text()) if path.is_file() else []
    except (OSError, ValueError):
        entries = []  # a history cut short by a crash: the runs themselves are on disk
    if flown:
        entries.append(
            {
                "ended_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "runs": list(flown),
                "flown": len(flown),
                "wall_s": s["wall_s"],
                "flying_wall_s": s["flying_wall_s"],
                "cluster": scheduler or f"LocalCluster of {s.get('workers')} workers",
                "flights_per_minute": s.get("flights_per_minute"),
                "flights_per_core_hour": s.get("flights_per_core_hour"),
            }
        )
        _write_atomic(path, json.dumps(entries, indent=1) + "\n")
    return entries


def _done(runs_dir, run):
    """Whether run `run` has been flown (its metrics.json is on disk)."""
    return (runs_dir / str(run) / "metrics.json").is_file()


def _read(runs_dir, run):
    return json.loads((runs_dir / str(run) / "metrics.json").read_text())


def _worst(metrics, runs_dir):
    """The completed runs with the largest tracking error that have no folder yet."""
    from drake_gnc.campaign.report import WORST as n

    flown = [r for r, m in metrics.items() if m.get("mission_completed")]
    flown.sort(key=lambda r: -(metrics[r].get("max_position_error_m") or 0.0))
    return [r for r in flown[:n] if not (runs_dir / str(r) / "report.html").is_file()]


def _submit(client, prepared, runs, runs_dir, folder):
    """One future a run, keyed by the run and a digest of its values: {future: run}."""
    c = prepared.campaign
    return {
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


def _result(future, run, stop):
    """The metrics a finished future carries, or the cluster fault it stands for (`stop`)."""
    from concurrent.futures import CancelledError

    from distributed import KilledWorker

    try:
        return future.result()
    except KilledWorker:
        raise stop(f"run {run} killed every worker that flew it") from None
    except (CancelledError, OSError):
        raise stop("lost the dask scheduler") from None
    except Exception as e:  # fly_run records its own errors: this is the worker's
        what = " ".join(f"{type(e).__name__}: {e}".split())
        raise stop(
            f"a worker could not run run {run} ({what}): is the same drake_gnc installed on "
            "every worker?"
        ) from None


def _workers_now(client, before):
    """The scheduler's workers now; each one lost since `before` is announced."""
    now = set(client.scheduler_info().get("workers", {}))
    for gone in sorted(before - now):
        # tqdm's write: on a line of its own, the progress bar drawn again below it.
        tqdm.write(f"campaign: lost worker {gone}; its runs are flown again elsewhere",
                   file=sys.stderr)  # fmt: skip
    return now


def _fly_all(client, prepared, runs, runs_dir, progress, resume, folder=False):
    """Fly `runs` on the cluster; returns the wall time from submission to the last. Each
    result is released as it arrives: nothing finished stays pinned on a worker, so a worker
    lost later re-flies only the runs it was flying. Losing the scheduler, or every worker
    for NO_WORKERS_S, stops the campaign (ClusterError): the runs done are on disk."""
    from concurrent.futures import CancelledError

    from distributed import wait

    t0 = time.perf_counter()
    c = prepared.campaign
    futures = _submit(client, prepared, runs, runs_dir, folder)
    already = c.runs - len(runs)
    failed = sum(
        1
        for r in set(range(c.runs)) - set(runs)
        if _done(runs_dir, r) and not _read(runs_dir, r).get("mission_completed")
    )

    def stop(what):
        done = sum(_done(runs_dir, r) for r in range(c.runs))
        return ClusterError(
            f"{what}; {done} of {c.runs} runs are done and kept: run `{resume}` again to fly "
            "the rest"
        )

    finished, idle_since = 0, None
    workers = set(client.scheduler_info().get("workers", {}))
    while futures:
        try:
            done, _ = wait(list(futures), timeout=5.0, return_when="FIRST_COMPLETED")
        except TimeoutError:  # none ended in the last 5 s
            done = set()
        except CancelledError:  # the client cancels them all when the scheduler is lost
            raise stop("lost the dask scheduler") from None
        for future in done:
            m = _result(future, futures[future], stop)
            future.release()
            del futures[future]
            finished += 1
            failed += 0 if m.get("mission_completed") else 1
            if progress:
                progress(already + finished, failed, finished, len(runs))
        if client.status not in ("running", "connecting", "newly-created"):
            raise stop(f"lost the dask scheduler (client {client.status})")
        workers = _workers_now(client, workers)
        # Runs wait for workers forever: with none for a while, say so and stop (resumable).
        if futures and not workers:
            idle_since = idle_since or time.perf_counter()
            if time.perf_counter() - idle_since > NO_WORKERS_S:
                raise stop(
                    f"no dask worker for {NO_WORKERS_S:.0f} s with {len(futures)} runs to fly"
                )
        else:
            idle_since = None
    return time.perf_counter() - t0


def runs_csv(prepared: Prepared, metrics: dict) -> str:
    """runs.csv: `run`, each varied key, each other metrics key (lists and mappings as JSON);
    each column once."""
    keys = list(prepared.campaign.vary)
    mkeys = []  # a metric named as a varied key (`seed`) is that key's column
    for r in sorted(metrics):
        for k in metrics[r]:
            if k not in mkeys and k not in keys and k != "traceback":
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
