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
from pydrake.math import RotationMatrix

from drake_gnc.config import load_mission
from drake_gnc.diagram import Flight, build_closed_loop
from drake_gnc.errors import FlightError
from drake_gnc.files import atomic_folder
from drake_gnc.flight_log import MemoryLog, StreamedLog, length, read_rows, save_log
from drake_gnc.interrupts import deferred_sigint
from drake_gnc.metrics import flight_metrics, surroundings
from drake_gnc.planning import plan_mission, write_plan
from drake_gnc.replay import write_replay
from drake_gnc.report import write_report
from drake_gnc.verdict import TRANSIENT_S, FlightChecks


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
        # Not a terminal (a log file): a line every 20 s of flight, at most about 40 a flight.
        if not self.tty and t < t_end and t - self._last < max(20.0, t_end / 40.0):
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


def simulate_mission(mission, plan=None, loop=None, progress=None, t_final=None,
                     sink=None) -> Outcome:  # fmt: skip
    """Plan (unless `plan` is given), build (unless `loop` is: a diagram of the same mission
    may fly again, its state is in a new Context) and fly `mission`, every sortie from its
    take-off (docs/sorties.md), the log into `sink` (default: memory). Raises InputError on
    bad input; a flight that breaks a rule comes back with its `failure`."""
    plan = plan_mission(mission) if plan is None else plan
    loop = build_closed_loop(plan) if loop is None else loop
    checks = FlightChecks.for_flight(plan, loop.mixer, surroundings(plan))
    sink = MemoryLog() if sink is None else sink
    failure, wall, log = None, 0.0, {}
    flown_before = 0.0
    total = sum(s.flight_time_s for s in plan.sorties)
    for s in plan.sorties:
        if t_final is not None and s.t_takeoff_s >= t_final:
            break
        pad = plan.waypoints.position[np.searchsorted(plan.waypoints.t, s.t_takeoff_s)]
        rotation = facing(loop, pad) if mission.sorties else None  # the paper's: I (Eq. 45)
        flight = Flight(loop, mission.seed, rotation, pad, start_time_s=s.t_takeoff_s)
        end = t_final if t_final is not None and t_final < s.t_landing_s else None
        try:
            log, w = flight.run(end, _sortie_progress(progress, s, flown_before, total, wall),
                                replace_transient(checks, s), sink,
                                s.t_landing_s, s.index)  # fmt: skip
        except FlightError as e:
            if e.log is None:
                raise
            failure, log, w = str(e), e.log, e.wall_s
        wall += w
        n = length(log) if log else 0
        flown = float(read_rows(log, "t", n - 1, n)[0]) - s.t_takeoff_s if n else 0.0
        flown_before += flown
        if failure is None and mission.endurance_s is not None and flown > mission.endurance_s:
            failure = (
                f"battery: sortie {s.index} flew {flown:.1f} s, more than the endurance "
                f"{mission.endurance_s:g} s"
            )
        if failure is not None:
            break
    return Outcome(plan, loop, log, wall, failure, checks.surroundings)


def _sortie_progress(progress, sortie, flown_before, total_s, wall_before):
    """The progress bar over all sorties, fed by one sortie's flight."""
    if progress is None:
        return None

    def report(t, t_end, wall):
        progress(
            flown_before + t - sortie.t_takeoff_s,
            total_s + t_end - sortie.t_landing_s,
            wall_before + wall,
        )

    return report


def replace_transient(checks, sortie):
    """The checks of one sortie: its accuracy window opens TRANSIENT_S after its take-off."""
    return dataclasses.replace(checks, transient_s=sortie.t_takeoff_s + TRANSIENT_S)


def facing(loop, position):
    """The attitude of a vehicle set down on the pad at `position`: level, b2 along the
    heading the controller's pointing objective asks for there (Sec. 3.4), so a sortie starts
    with no yaw to make up."""
    yaw = loop.controller.pointing_heading(position) - 0.5 * np.pi  # b2 = Rz(yaw) e2
    return RotationMatrix.MakeZRotation(yaw).matrix()


def _write_folder(outcome: Outcome, tmp: Path, metrics=None):
    """The flight's files into the (temporary) folder `tmp`; returns (metrics, replay's
    size in bytes). A Ctrl-C is taken between the files: one inside matplotlib's or Meshcat's
    finalizers (weakref callbacks) would be printed and ignored, and the run go on."""
    plan, log = outcome.plan, outcome.log
    with deferred_sigint() as interrupted:
        metrics = outcome.metrics() if metrics is None else dict(metrics)
        interrupted()
        write_plan(plan, tmp, log)
        save_log(tmp / "log.npz", log, plan.field.frame_origin)
        interrupted()
        t0 = time.perf_counter()
        svg = diagram_picture(outcome.loop.diagram, tmp)
        replay_bytes = write_replay(tmp / "replay.html", plan, log)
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
    return FlightResult(Path(out), metrics, replay_bytes, metrics["report_build_time_s"])


def fly(mission_path, out, seed=None, progress=None, t_final=None) -> FlightResult:
    """The project's main job (DESIGN.md): MISSION.yaml -> DIR. Raises InputError on bad
    input before anything is written. The log streams to disk inside the temporary folder as
    the flight goes (StreamedLog): memory stays bounded however long the flight."""
    mission = load_mission(mission_path)
    if seed is not None:
        mission = dataclasses.replace(mission, seed=int(seed))
    with deferred_sigint():  # numba compiles the planner where it first calls it (interrupts)
        plan = plan_mission(mission)
    with atomic_folder(out) as tmp:
        raw = tmp / "log.stream"
        outcome = simulate_mission(
            mission, plan, progress=progress, t_final=t_final, sink=StreamedLog(raw)
        )
        metrics, replay_bytes = _write_folder(outcome, tmp)
        outcome.log = None
        shutil.rmtree(raw)
    return FlightResult(Path(out), metrics, replay_bytes, metrics["report_build_time_s"])
