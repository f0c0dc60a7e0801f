"""CAMPAIGN.yaml and the runs it draws (docs/campaigns.md).

`load_campaign` reads and checks the file; `draw` gives run r's varied values, a pure function
of (campaign seed, r, key): the same campaign draws the same runs in any order, on any
machine, and a resumed campaign draws nothing anew; `prepare` draws and checks every run's
mission before anything is written.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drake_gnc.config import parse_mission, read_yaml
from drake_gnc.errors import InputError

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


@dataclass
class Prepared:
    campaign: Campaign
    values: list  # per run: {key: value}
    missions: list  # per run: the mission's mapping


def prepare(campaign: Campaign) -> Prepared:
    """Draw every run and check every run's mission, before anything is written."""
    from drake_gnc.planning.plan import plan_mission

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
