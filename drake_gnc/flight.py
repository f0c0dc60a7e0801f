"""`drake-gnc fly`: plan, build the whole diagram, simulate, and write the flight's folder.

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
import sys
import time
from pathlib import Path

import numpy as np

from drake_gnc.config import load_mission
from drake_gnc.diagram import build_closed_loop, simulate
from drake_gnc.errors import FlightError
from drake_gnc.files import atomic_folder
from drake_gnc.metrics import flight_metrics, surroundings
from drake_gnc.planning import plan_mission, write_plan
from drake_gnc.replay import write_replay
from drake_gnc.report import write_report
from drake_gnc.verdict import FlightChecks


@dataclasses.dataclass
class FlightResult:
    out: Path
    metrics: dict
    replay_bytes: int
    report_time_s: float


class ProgressBar:
    """One line on stderr: simulated time, real-time factor, time left."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()
        self._last = -1e9

    def __call__(self, t, t_end, wall):
        if not self.tty and t < t_end and t - self._last < 20.0:
            return
        self._last = t
        rtf = t / wall if wall > 0 else float("inf")
        left = (t_end - t) / rtf if rtf > 0 else float("inf")
        frac = t / t_end
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        line = f"[{bar}] t {t:6.1f}/{t_end:.1f} s  RTF {rtf:5.1f}  left {left:5.1f} s"
        self.stream.write(("\r" if self.tty else "") + line + ("" if self.tty else "\n"))
        if self.tty and t >= t_end:
            self.stream.write("\n")
        self.stream.flush()


# The log's map-frame points: the simulation's local frame is shifted back for the file.
POINT_KEYS = ("position", "reference_position", "estimated_position", "filter_position")


def save_log(path, log, frame_origin=(0.0, 0.0, 0.0)):
    """log.npz: the time series at the controller's sample times, positions in the map frame
    (the rotation matrices are left out: `quaternion_wxyz` holds the attitude, `b2`, `b3` its
    axes of interest)."""
    out = {k: np.asarray(v) for k, v in log.items() if k != "attitude"}
    for k in POINT_KEYS:
        if k in out:
            out[k] = out[k] + np.asarray(frame_origin)
    np.savez_compressed(path, **out)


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


@dataclasses.dataclass
class Outcome:
    """A simulated flight, before anything is written."""

    plan: object
    loop: object
    log: dict
    wall_s: float
    failure: str | None
    surroundings: object

    def metrics(self):
        m = self.plan.mission
        return flight_metrics(
            self.plan, self.log, self.wall_s, m.seed, self.failure, self.surroundings
        )


def simulate_mission(mission, plan=None, loop=None, progress=None, t_final=None) -> Outcome:
    """Plan (unless `plan` is given), build (unless `loop` is: a diagram of the same mission
    may fly again, its state is in a new Context) and fly `mission`. Raises InputError on bad
    input; a flight that breaks a rule comes back with its `failure`."""
    plan = plan_mission(mission) if plan is None else plan
    loop = build_closed_loop(plan) if loop is None else loop
    checks = FlightChecks.for_flight(plan, loop.mixer, surroundings(plan))
    failure = None
    try:
        log, wall = simulate(
            loop, seed=mission.seed, t_final=t_final, progress=progress, checks=checks
        )
    except FlightError as e:
        if e.log is None:
            raise
        failure, log, wall = str(e), e.log, e.wall_s
    return Outcome(plan, loop, log, wall, failure, checks.surroundings)


def write_flight(outcome: Outcome, out, metrics=None) -> FlightResult:
    """The flight's folder (DIR of `fly`), written atomically; returns its FlightResult.
    `metrics`: the outcome's, when the caller has computed them already."""
    plan, log = outcome.plan, outcome.log
    metrics = outcome.metrics() if metrics is None else dict(metrics)
    with atomic_folder(out) as tmp:
        write_plan(plan, tmp, log)
        save_log(tmp / "log.npz", log, plan.field.frame_origin)
        t0 = time.perf_counter()
        svg = diagram_picture(outcome.loop.diagram, tmp)
        replay_bytes = write_replay(tmp / "replay.html", plan, log)
        write_report(tmp / "report.html", plan, log, metrics, svg)
        metrics["report_build_time_s"] = time.perf_counter() - t0
        metrics["replay_bytes"] = replay_bytes
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return FlightResult(Path(out), metrics, replay_bytes, metrics["report_build_time_s"])


def fly(mission_path, out, seed=None, progress=None, t_final=None) -> FlightResult:
    """The project's main job (DESIGN.md): MISSION.yaml -> DIR. Raises InputError on bad
    input before anything is written."""
    mission = load_mission(mission_path)
    if seed is not None:
        mission = dataclasses.replace(mission, seed=int(seed))
    return write_flight(simulate_mission(mission, progress=progress, t_final=t_final), out)
