"""Command line: `drake-gnc plan MISSION.yaml --out DIR`, `drake-gnc fly MISSION.yaml --out DIR
[--seed N]`, `drake-gnc campaign CAMPAIGN.yaml --out DIR [--workers N] [--scheduler ADDRESS]`.

Exit codes (docs/contracts.md): 0 done; 1 a flight that did not complete its mission (its folder is
written, with the reason); 2 bad input, one line `error: FILE: KEY: what is wrong`; 3 an
internal error, one line `internal error: ...` with the traceback in `DIR.error.log`; 130
interrupted. Outputs are built in a temporary folder beside DIR and renamed into place, so DIR
is never half-written.
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import traceback
from pathlib import Path

from drake_gnc.errors import ClusterError, FlightError, InputError
from drake_gnc.interrupts import deferred_sigint
from drake_gnc.outputs.folders import atomic_folder


def _plan(args):
    with deferred_sigint():  # Ctrl-C inside an extension's initialisation breaks the import
        from drake_gnc.config import load_mission
        from drake_gnc.outputs.exports import export_line, plan_exports
        from drake_gnc.outputs.plan_files import corridor_line, write_plan
        from drake_gnc.planning.plan import plan_mission

    mission = load_mission(args.mission)
    with deferred_sigint():  # numba compiles the planner where it first calls it (interrupts)
        plan = plan_mission(mission)
    missions = plan_exports(plan)
    with atomic_folder(args.out) as tmp:
        write_plan(plan, tmp, missions=missions)
    print(corridor_line(plan))
    if missions:
        print(export_line(missions))
    print(f"plan written to {Path(args.out) / 'plan.json'}")
    return 0


def _fly(args):
    with deferred_sigint():
        from drake_gnc.outputs.exports import export_line
        from drake_gnc.outputs.flight_folder import ProgressBar, fly
        from drake_gnc.outputs.plan_files import corridor_line

    res = fly(args.mission, args.out, seed=args.seed, progress=ProgressBar())
    print(corridor_line(res.plan))
    if res.exports:
        print(export_line(res.exports))
    m = res.metrics
    report = Path(args.out).resolve() / "report.html"
    if not m["mission_completed"]:
        print(f"flight: mission not completed: {m['failure']}", file=sys.stderr)
        print(f"report: {report}")
        return 1
    print(
        f"flight: max error {1e3 * m['max_position_error_m']:.2f} mm, "
        f"RTF {m['realtime_factor']:.1f}, replay {res.replay_bytes / 1e6:.1f} MB"
    )
    print(f"report: {report}")
    return 0


def _campaign(args):
    with deferred_sigint():
        from drake_gnc.campaign.runner import CampaignProgress, run_campaign
        from drake_gnc.campaign.spec import load_campaign

    total = load_campaign(args.campaign).runs
    s = run_campaign(args.campaign, args.out, args.workers, args.scheduler, CampaignProgress(total))
    lo, hi = s["success_rate_95ci"]
    print(
        f"campaign: {s['completed']}/{s['runs']} completed ({100 * s['success_rate']:.1f} %, "
        f"95 % CI {100 * lo:.1f}-{100 * hi:.1f} %), {s['flown_now']} flown in {s['wall_s']:.0f} s"
    )
    print(f"report: {Path(args.out).resolve() / 'campaign.html'}")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(prog="drake-gnc", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("plan", help="coverage path, way-points and trajectory")
    p.add_argument("mission", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(run=_plan)
    f = sub.add_parser("fly", help="plan, simulate the closed loop, write the report")
    f.add_argument("mission", type=Path)
    f.add_argument("--out", type=Path, required=True)
    f.add_argument("--seed", type=int, default=None, help="noise seed (default: the mission's)")
    f.set_defaults(run=_fly)
    c = sub.add_parser("campaign", help="many flights on dask.distributed (Monte Carlo)")
    c.add_argument("campaign", type=Path)
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--workers", type=int, default=None, help="local worker processes (cores)")
    c.add_argument("--scheduler", default=None, help="address of a running dask scheduler")
    c.set_defaults(run=_campaign)
    args = ap.parse_args(argv)
    try:
        return args.run(args)
    except InputError as e:
        print(f"error: {e.file}: {e.key}: {e.message}", file=sys.stderr)
        return 2
    except FlightError as e:
        print(f"flight: {e}; no output written", file=sys.stderr)
        return 1
    except ClusterError as e:
        print(f"campaign: stopped: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted; no output written", file=sys.stderr)
        return 130
    except Exception as e:  # our bug, not the user's: one line here, the traceback in a file
        log = internal_error_log(args.out)
        what = " ".join(f"{type(e).__name__}: {e}".split())
        print(f"internal error: {what} (traceback in {log}); no output written", file=sys.stderr)
        return 3


def console_main():
    """`drake-gnc` and `python -m drake_gnc`: `main`, then exit with its code. Once it has
    returned the output is written (or was never begun), so a Ctrl-C while the interpreter
    shuts down is ignored: it would kill the process by SIGINT and hide the exit code."""
    code = main()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    return code


def internal_error_log(out: Path) -> Path:
    """Write the traceback being handled to `DIR.error.log` beside DIR; returns its path."""
    log = Path(out).resolve().with_name(Path(out).name + ".error.log")
    try:
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(traceback.format_exc())
    except OSError:
        log = Path(tempfile.mkstemp(prefix="drake_gnc.", suffix=".error.log")[1])
        log.write_text(traceback.format_exc())
    return log
