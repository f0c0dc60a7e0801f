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

import copy
import csv
import dataclasses
import io
import json
import math
import os
import shutil
import sys
import time
import traceback
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drake_gnc.config import parse_mission, read_yaml
from drake_gnc.errors import ClusterError, InputError
from drake_gnc.files import atomic_folder

NO_WORKERS_S = 60.0  # s with no worker and runs waiting before a campaign stops
KINDS = ("uniform", "uniform_int", "normal", "choice", "polar", "random_cylinders")


@dataclass(frozen=True)
class Spec:
    """How one mission key varies: a list swept in turn, or a distribution."""

    kind: str  # "sweep" or one of KINDS
    args: object


@dataclass(frozen=True)
class Campaign:
    path: Path
    mission_path: Path
    base: dict  # the base mission's mapping, as read
    runs: int
    seed: int
    t_final: float | None
    vary: dict  # dotted key -> Spec


def _numbers(file, key, v, n=None):
    """A number or a list of numbers (of length n if given), as floats."""
    flat = v if isinstance(v, list) else [v]
    if not flat or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in flat):
        raise InputError(file, key, f"expected a number or a list of numbers, got {v!r}")
    if not all(math.isfinite(x) for x in flat):
        raise InputError(file, key, "expected finite numbers")
    if n is not None and isinstance(v, list) and len(v) != n:
        raise InputError(file, key, f"expected {n} numbers, got {len(v)}")
    return np.array(flat, float) if isinstance(v, list) else float(v)


def _pair(file, key, v):
    if not isinstance(v, list) or len(v) != 2:
        raise InputError(file, key, f"expected [low, high], got {v!r}")
    return v


def _spec(file, key, v):
    where = f"vary.{key}"
    if isinstance(v, list):
        if not v:
            raise InputError(file, where, "an empty list has nothing to sweep")
        return Spec("sweep", v)
    if not isinstance(v, dict) or len(v) != 1:
        raise InputError(
            file, where, f"expected a list of values or one of {', '.join(KINDS)}, got {v!r}"
        )
    ((kind, args),) = v.items()
    where = f"{where}.{kind}"
    if kind not in KINDS:
        raise InputError(file, where, f"unknown distribution; use one of {', '.join(KINDS)}")
    if kind in ("uniform", "normal", "polar"):
        a, b = _pair(file, where, args)
        lo, hi = _numbers(file, where, a), _numbers(file, where, b)
        if np.shape(lo) != np.shape(hi):
            raise InputError(file, where, "the two bounds differ in size")
        if kind == "normal" and np.any(np.asarray(hi) < 0):
            raise InputError(file, where, "the standard deviation must be >= 0")
        if kind != "normal" and np.any(np.asarray(hi) < np.asarray(lo)):
            raise InputError(file, where, "high must be >= low")
        return Spec(kind, (lo, hi))
    if kind == "uniform_int":
        lo, hi = _pair(file, where, args)
        if any(isinstance(x, bool) or not isinstance(x, int) for x in (lo, hi)) or hi < lo:
            raise InputError(file, where, f"expected whole numbers [low, high], got {args!r}")
        return Spec(kind, (lo, hi))
    if kind == "choice":
        if not isinstance(args, list) or not args:
            raise InputError(file, where, "expected a non-empty list")
        return Spec(kind, args)
    if key != "obstacles":
        raise InputError(file, where, "random_cylinders varies `obstacles` only")
    if not isinstance(args, dict):
        raise InputError(file, where, "expected {count, radius, height}")
    out = {}
    for k in ("count", "radius", "height"):
        if k not in args:
            raise InputError(file, f"{where}.{k}", "missing")
        lo, hi = (_numbers(file, f"{where}.{k}", x) for x in _pair(file, f"{where}.{k}", args[k]))
        if not (isinstance(lo, float) and isinstance(hi, float)) or hi < lo:
            raise InputError(file, f"{where}.{k}", "expected [low, high] numbers, low <= high")
        if k == "count" and (lo < 0 or lo != int(lo) or hi != int(hi)):
            raise InputError(file, f"{where}.{k}", "expected whole numbers >= 0")
        if k != "count" and lo <= 0:
            raise InputError(file, f"{where}.{k}", "must be > 0")
        out[k] = (lo, hi)
    for k in args:
        if k not in out:
            raise InputError(file, f"{where}.{k}", "unknown key")
    return Spec(kind, out)


def load_campaign(path) -> Campaign:
    """Read and check CAMPAIGN.yaml; the base mission is relative to it."""
    path = Path(path).resolve()
    data = read_yaml(path)
    for k in data:
        if k not in ("mission", "runs", "seed", "t_final", "vary"):
            raise InputError(path, k, "unknown key")
    mission = data.get("mission")
    if not isinstance(mission, str) or not mission:
        raise InputError(path, "mission", "missing (path of the base mission.yaml)")
    mission_path = (path.parent / mission).resolve()
    runs = data.get("runs")
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise InputError(path, "runs", f"expected a whole number >= 1, got {runs!r}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(path, "seed", f"expected a whole number >= 0, got {seed!r}")
    t_final = data.get("t_final")
    if t_final is not None:
        t_final = _numbers(path, "t_final", t_final)
        if not isinstance(t_final, float) or t_final <= 0:
            raise InputError(path, "t_final", "expected a number of seconds > 0")
    vary = data.get("vary") or {}
    if not isinstance(vary, dict):
        raise InputError(path, "vary", "expected a mapping of mission keys")
    specs = {}
    for key, v in vary.items():
        if not isinstance(key, str) or not key or any(not p for p in key.split(".")):
            raise InputError(path, f"vary.{key}", "expected a dotted mission key")
        specs[key] = _spec(path, key, v)
    base = read_yaml(mission_path) if mission_path.is_file() else None
    if base is None:
        raise InputError(path, "mission", f"file not found: {mission_path}")
    return Campaign(path, mission_path, base, runs, seed, t_final, specs)


def _rng(campaign, run, key):
    return np.random.default_rng([campaign.seed, run, zlib.crc32(key.encode())])


def _plain(v):
    """numpy values as YAML/JSON-ready Python values."""
    if isinstance(v, np.ndarray):
        return [_plain(x) for x in v.tolist()]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def random_cylinders(rng, spec, field, start_xy, keep_away_m=3.0):
    """Cylinders (map frame) in the corridors: centres drawn uniformly over the cells where
    the vehicle's centre may go, at least `keep_away_m` from the start and clear of each
    other by a metre."""
    n = int(rng.integers(int(spec["count"][0]), int(spec["count"][1]) + 1))
    cells = np.argwhere(field.inflated.free)
    placed = []
    for _ in range(200 * max(n, 1)):
        if len(placed) == n:
            break
        i, j = cells[rng.integers(len(cells))]
        x, y = field.grid.cell_centres(i, j)
        r = float(rng.uniform(*spec["radius"]))
        h = float(rng.uniform(*spec["height"]))
        if math.hypot(x - start_xy[0], y - start_xy[1]) < keep_away_m:
            continue
        if any(math.hypot(x - c[0], y - c[1]) < r + c[2] + 1.0 for c in placed):
            continue
        placed.append((float(x), float(y), r, h))
    ox, oy, _ = field.frame_origin
    return [
        {
            "x": round(float(x + ox), 6),
            "y": round(float(y + oy), 6),
            "radius": round(r, 6),
            "height": round(h, 6),
        }
        for x, y, r, h in placed
    ]


def draw(campaign: Campaign, run: int, field=None, start_xy=None) -> dict:
    """Run `run`'s varied values, by key (a pure function of the campaign's seed, the run and
    the key). `field` and `start_xy` (local frame) place random cylinders."""
    values = {}
    for key, spec in campaign.vary.items():
        rng = _rng(campaign, run, key)
        if spec.kind == "sweep":
            v = spec.args[run % len(spec.args)]
        elif spec.kind == "uniform":
            v = rng.uniform(*spec.args)
        elif spec.kind == "normal":
            v = rng.normal(*spec.args)
        elif spec.kind == "uniform_int":
            v = int(rng.integers(spec.args[0], spec.args[1] + 1))
        elif spec.kind == "choice":
            v = spec.args[int(rng.integers(len(spec.args)))]
        elif spec.kind == "polar":
            r = rng.uniform(float(np.min(spec.args[0])), float(np.max(spec.args[1])))
            a = rng.uniform(0.0, 2.0 * math.pi)
            v = [r * math.cos(a), r * math.sin(a), 0.0]
        else:
            v = random_cylinders(rng, spec.args, field, start_xy)
        values[key] = _plain(v)
    return values


def with_values(base: dict, values: dict) -> dict:
    """The base mission's mapping with each dotted key set to its value."""
    data = copy.deepcopy(base)
    for key, v in values.items():
        *sections, last = key.split(".")
        node = data
        for p in sections:
            child = node.get(p)
            if child is None:
                child = node[p] = {}
            if not isinstance(child, dict):
                raise InputError(key, p, "is not a section of the mission")
            node = child
        node[last] = v
    return data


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
    from drake_gnc.diagram import build_closed_loop
    from drake_gnc.planning import check_obstacles, plan_mission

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
    from drake_gnc.flight import simulate_mission, write_flight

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
    metrics = outcome.metrics()
    if folder or not metrics["mission_completed"]:
        return write_flight(outcome, run_dir, metrics).metrics
    with atomic_folder(run_dir) as tmp:
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


# --------------------------------------------------------------------------- the driver


@dataclass
class Prepared:
    campaign: Campaign
    values: list  # per run: {key: value}
    missions: list  # per run: the mission's mapping


def prepare(campaign: Campaign) -> Prepared:
    """Draw every run and check every run's mission, before anything is written."""
    from drake_gnc.planning import plan_mission

    base = parse_mission(campaign.base, campaign.mission_path)
    field = start = None
    if "obstacles" in campaign.vary and campaign.vary["obstacles"].kind == "random_cylinders":
        plan = plan_mission(dataclasses.replace(base, obstacles=()))
        field, start = plan.field, plan.waypoints.position[0, :2]
    values, missions = [], []
    for run in range(campaign.runs):
        v = draw(campaign, run, field, start)
        try:
            data = with_values(campaign.base, v)
            parse_mission(data, campaign.mission_path)
        except InputError as e:
            key = next((k for k in v if e.key.startswith(k) or k.startswith(e.key)), None)
            where = f"vary.{key}" if key else "mission"
            raise InputError(campaign.path, where, f"run {run}: {e.key}: {e.message}") from None
        values.append(v)
        missions.append(data)
    return Prepared(campaign, values, missions)


def _signature(p: Prepared):
    return {
        "campaign": str(p.campaign.path),
        "mission": str(p.campaign.mission_path),
        "seed": p.campaign.seed,
        "t_final": p.campaign.t_final,
        "runs": [{"run": r, **v} for r, v in enumerate(p.values)],
    }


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
    from drake_gnc.campaign_report import summary, write_campaign_report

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
    from drake_gnc.campaign_report import WORST as n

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
