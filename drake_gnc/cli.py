"""Command line: `drake-gnc plan MISSION.yaml --out DIR`.

Bad input exits 2 with one line `error: FILE: KEY: what is wrong`; outputs are built in a
temporary folder beside DIR and renamed into place, so DIR is never half-written.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

from drake_gnc.errors import InputError


@contextmanager
def atomic_folder(target: Path):
    """Yield a temporary folder; on success it replaces `target`, on any failure it is removed."""
    target = Path(target).resolve()
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old.{os.getpid()}")
        target.rename(old)
    tmp.rename(target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _plan(args):
    from drake_gnc.config import load_mission
    from drake_gnc.planning import plan_mission, write_plan

    mission = load_mission(args.mission)
    plan = plan_mission(mission)
    with atomic_folder(args.out) as tmp:
        write_plan(plan, tmp)
    print(f"plan written to {Path(args.out) / 'plan.json'}")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(prog="drake-gnc", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plan", help="coverage path, way-points and trajectory")
    p.add_argument("mission", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(run=_plan)
    args = ap.parse_args(argv)
    try:
        return args.run(args)
    except InputError as e:
        print(f"error: {e.file}: {e.key}: {e.message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; no output written", file=sys.stderr)
        return 130
