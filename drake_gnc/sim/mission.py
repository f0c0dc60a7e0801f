"""A mission flown: every sortie from its take-off, the verdict's rules checked as it goes.

`simulate_mission` plans (unless given a plan), builds the diagram (unless given one) and flies
each sortie in its own `Flight` from rest on its pad; a sortie that breaks a rule ends the
mission there, and the `Outcome` carries the reason (`verdict`). Nothing is written here:
`outputs.flight_folder` writes the flight's files.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.math import RotationMatrix

from drake_gnc.errors import FlightError
from drake_gnc.planning.plan import plan_mission
from drake_gnc.sim.diagram import build_closed_loop
from drake_gnc.sim.flight import Flight
from drake_gnc.sim.flight_log import MemoryLog, length, read_rows
from drake_gnc.sim.verdict import TRANSIENT_S, FlightChecks, battery_failure, surroundings


@dataclasses.dataclass
class Outcome:
    """A simulated flight, before anything is written."""

    plan: object
    loop: object
    log: dict
    wall_s: float
    failure: str | None
    surroundings: object
    # The re-planner's records, every sortie's (planning.replanner LostStretch, DetourNote).
    coverage_lost: list = dataclasses.field(default_factory=list)
    detours: list = dataclasses.field(default_factory=list)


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
    lost, notes = [], []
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
        state = flight.planner_state()
        if state is not None:
            lost.extend(state.lost)
            notes.extend(state.notes)
        wall += w
        n = length(log) if log else 0
        flown = float(read_rows(log, "t", n - 1, n)[0]) - s.t_takeoff_s if n else 0.0
        flown_before += flown
        failure = failure or battery_failure(s.index, flown, mission.endurance_s)
        if failure is not None:
            break
    return Outcome(plan, loop, log, wall, failure, checks.surroundings, lost, notes)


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
