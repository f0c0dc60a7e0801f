"""`drake-gnc fly`: plan, simulate, and write the flight's folder.

DIR gets what `plan` writes, plus `log.npz`, `metrics.json`, `replay.html`, `report.html`
and the diagram's picture (`diagram.dot`, and `diagram.svg` where Graphviz's `dot` is
installed). Everything is built in a temporary folder and renamed into place: an
interrupted or failed run leaves no half-written DIR. A flight that ends early (a crash, a
blocked corridor, numerical trouble) still writes its report, saying why and where.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import time
from pathlib import Path

from drake_gnc.config import load_mission
from drake_gnc.interrupts import deferred_sigint
from drake_gnc.outputs.exports import plan_exports
from drake_gnc.outputs.folders import atomic_folder
from drake_gnc.outputs.mcap_log import write_mcap
from drake_gnc.outputs.metrics import outcome_metrics
from drake_gnc.outputs.plan_files import write_plan
from drake_gnc.outputs.replay import write_replay
from drake_gnc.outputs.report import write_report
from drake_gnc.planning.plan import plan_mission
from drake_gnc.sim.flight_log import StreamedLog, length, save_log, stored_rows
from drake_gnc.sim.mission import Outcome, simulate_mission


@dataclasses.dataclass
class FlightResult:
    out: Path
    metrics: dict
    replay_bytes: int
    report_time_s: float
    plan: object = None  # planning.plan.Plan
    exports: list = dataclasses.field(default_factory=list)  # exports.AutopilotMission


def diagram_picture(diagram, folder):
    """diagram.dot always; diagram.svg when Graphviz's dot is on PATH. Returns the SVG."""
    dot = diagram.GetGraphvizString(max_depth=1)
    (folder / "diagram.dot").write_text(dot)
    exe = shutil.which("dot")
    if exe is None:
        return None
    svg = subprocess.run([exe, "-Tsvg"], input=dot, capture_output=True, text=True, check=True)
    (folder / "diagram.svg").write_text(svg.stdout)
    return svg.stdout[svg.stdout.find("<svg") :]


def _write_folder(outcome: Outcome, tmp: Path, metrics=None, missions=None):
    """The flight's files into the (temporary) folder `tmp`; returns (metrics, replay's
    size in bytes). A Ctrl-C is taken between the files: one inside matplotlib's or Meshcat's
    finalizers (weakref callbacks) would be printed and ignored, and the run go on."""
    plan, log = outcome.plan, outcome.log
    with deferred_sigint() as interrupted:
        metrics = outcome_metrics(outcome) if metrics is None else dict(metrics)
        interrupted()
        write_plan(plan, tmp, log, missions)
        rows = stored_rows(length(log), outcome.loop.period, plan.mission.log.rate_hz)
        save_log(tmp / "log.npz", log, plan.field.frame_origin, rows)
        interrupted()
        write_mcap(tmp / "log.mcap", log, rows, plan.field.frame_origin, metrics, plan.obstacles())
        interrupted()
        t0 = time.perf_counter()
        svg = diagram_picture(outcome.loop.diagram, tmp)
        replay_bytes = write_replay(tmp / "replay.html", plan, log, metrics=metrics)
        interrupted()
        write_report(tmp / "report.html", plan, log, metrics, svg)
        metrics["report_build_time_s"] = time.perf_counter() - t0
        metrics["replay_bytes"] = replay_bytes
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics, replay_bytes


def write_flight(outcome: Outcome, out, metrics=None) -> FlightResult:
    """The flight's folder (DIR of `fly`), written atomically; returns its FlightResult.
    `metrics`: the outcome's, when the caller has computed them already."""
    with atomic_folder(out) as tmp:
        metrics, replay_bytes = _write_folder(outcome, tmp, metrics)
    return FlightResult(
        Path(out), metrics, replay_bytes, metrics["report_build_time_s"], outcome.plan
    )


def fly(mission_path, out, seed=None, progress=None, t_final=None, loaded=None) -> FlightResult:
    """The project's main job (docs/contracts.md): MISSION.yaml -> DIR. Raises InputError on bad
    input before anything is written. The log streams to disk inside the temporary folder as
    the flight goes (StreamedLog): memory stays bounded however long the flight. `loaded()`
    is called once the mission has been read and checked, before the planning."""
    mission = load_mission(mission_path)
    if seed is not None:
        mission = dataclasses.replace(mission, seed=int(seed))
    if loaded is not None:
        loaded()
    with deferred_sigint():  # numba compiles the planner where it first calls it (interrupts)
        plan = plan_mission(mission)
    missions = plan_exports(plan)  # refused now (export.max_items), not after the flight
    with atomic_folder(out) as tmp:
        raw = tmp / "log.stream"
        outcome = simulate_mission(
            mission, plan, progress=progress, t_final=t_final, sink=StreamedLog(raw)
        )
        metrics, replay_bytes = _write_folder(outcome, tmp, missions=missions)
        outcome.log = None
        shutil.rmtree(raw)
    return FlightResult(
        Path(out), metrics, replay_bytes, metrics["report_build_time_s"], plan, missions
    )
