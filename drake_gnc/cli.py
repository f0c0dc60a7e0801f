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
import logging
import os
import signal
import sys
import tempfile
import traceback
from pathlib import Path

from drake_gnc.errors import ClusterError, FlightError, InputError
from drake_gnc.interrupts import deferred_sigint
from drake_gnc.outputs.folders import atomic_folder


def _compile_notice():
    """One line the first time a version of the package runs: numba compiles its kernels
    (cached on disk after, drake_gnc/__init__.py)."""
    cache = Path(os.environ.get("NUMBA_CACHE_DIR", ""))
    if not cache.is_dir() or not any(cache.rglob("*.nbi")):
        print("compiling kernels (about a minute, once)", file=sys.stderr, flush=True)


def _plan(args):
    with deferred_sigint():  # Ctrl-C inside an extension's initialisation breaks the import
        from drake_gnc.config import load_mission
        from drake_gnc.outputs.exports import export_line, plan_exports
        from drake_gnc.outputs.plan_files import corridor_line, write_plan
        from drake_gnc.planning.plan import plan_mission

    mission = load_mission(args.mission)
    _compile_notice()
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
        from drake_gnc.outputs.flight_folder import fly
        from drake_gnc.outputs.plan_files import corridor_line
        from drake_gnc.outputs.progress import ProgressBar

    # The notice once the mission is read: bad input is said alone. The bar ends before any
    # last line (an interrupt's, an error's).
    bar = ProgressBar()
    try:
        res = fly(args.mission, args.out, args.seed, bar, loaded=_compile_notice)
    finally:
        bar.close()
    print(corridor_line(res.plan))
    if res.exports:
        print(export_line(res.exports))
    m = res.metrics
    print(flight_line(m, Path(args.out).resolve()))
    return 0 if m["mission_completed"] else 1


def flight_line(m, out):
    """The flight's last line: completed or not (why), coverage, tracking error, outputs."""
    verdict = "completed" if m["mission_completed"] else f"not completed: {m['failure']}"
    cov = m.get("corridor_coverage_fraction")
    err = m.get("max_position_error_m")
    facts = [
        "coverage " + ("-" if cov is None else f"{100 * cov:.1f} %") + " of the flyable corridors",
        "max tracking error " + ("-" if err is None else f"{1e3 * err:.2f} mm"),
    ]
    return f"{verdict}; {', '.join(facts)}; outputs in {out} (open report.html)"


def _campaign(args):
    with deferred_sigint():
        from drake_gnc.campaign.runner import run_campaign
        from drake_gnc.campaign.spec import load_campaign
        from drake_gnc.outputs.progress import CampaignProgress

    total = load_campaign(args.campaign).runs
    _compile_notice()  # the workers compile, each in its process, the first time
    bar = CampaignProgress(total)
    try:
        s = run_campaign(args.campaign, args.out, args.workers, args.scheduler, bar)
    finally:
        bar.close()
    lo, hi = s["success_rate_95ci"]
    print(
        f"campaign: {s['completed']}/{s['runs']} completed ({100 * s['success_rate']:.1f} %, "
        f"95 % CI {100 * lo:.1f}-{100 * hi:.1f} %), {s['flown_now']} flown in {s['wall_s']:.0f} s"
    )
    print(f"report: {Path(args.out).resolve() / 'campaign.html'}")
    return 0


PLAN_WRITES = (
    "reads MISSION.yaml and the files it names (map, DEM or field); writes DIR/waypoints.csv, "
    "trajectory.npz, plan.json, plan.png, and for a georeferenced mission mission.plan, "
    "mission.waypoints (and one a sortie) and path.geojson"
)
FLY_WRITES = (
    "reads what `plan` reads; plans as `plan` does, flies the closed loop in Drake, and writes "
    "what `plan` writes plus "
    "DIR/metrics.json, log.npz, replay.html, report.html and diagram.dot/.svg; exit 1 when the "
    "mission is not completed (its folder says why)"
)
CAMPAIGN_WRITES = (
    "reads CAMPAIGN.yaml and its base mission; flies every run on dask.distributed and writes "
    "DIR/campaign.json, runs/<run>/metrics.json (and full folders for the failed and the worst "
    "runs), runs.csv, history.json and campaign.html; the same command on the same DIR resumes"
)
EPILOG = (
    "Exit codes: 0 done, 1 not completed (or a campaign stopped by its cluster), 2 bad input "
    "(one line: error: FILE: KEY: what is wrong), 3 internal error, 130 interrupted. Outputs "
    "are written whole or not at all. docs/contracts.md has every file and key."
)


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="drake-gnc",
        description="Plan, fly and report quadrotor coverage flights over vineyards "
        "(Mokrane et al., Sensors 2022, in Drake).",
        epilog=EPILOG,
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="{plan,fly,campaign}")
    commands = {}
    for name, summary, writes, run, input_name in (
        ("plan", "coverage path, way-points and trajectory", PLAN_WRITES, _plan, "mission"),
        ("fly", "plan and fly one mission", FLY_WRITES, _fly, "mission"),
        ("campaign", "many flights (Monte Carlo)", CAMPAIGN_WRITES, _campaign, "campaign"),
    ):
        c = sub.add_parser(name, help=f"{summary}: {writes}", description=writes, epilog=EPILOG)
        c.add_argument(input_name, type=Path, help=f"{input_name.upper()}.yaml")
        c.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
        c.set_defaults(run=run)
        commands[name] = c
    commands["fly"].add_argument(
        "--seed", type=int, default=None, help="noise seed (default: the mission's)"
    )
    commands["campaign"].add_argument(
        "--workers", type=int, default=None, help="local worker processes (cores)"
    )
    commands["campaign"].add_argument(
        "--scheduler", default=None, metavar="ADDRESS",
        help="a running dask scheduler, e.g. tcp://host:8786 (default: a LocalCluster)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    try:
        # A Ctrl-C held back while Drake loads is raised as the block ends: inside the try.
        with deferred_sigint():
            import pydrake.common  # noqa: F401  (it sets Drake's logger to INFO when imported)
        # Drake's INFO lines (Meshcat's port, for one) are not the user's business.
        logging.getLogger("drake").setLevel(logging.WARNING)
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
