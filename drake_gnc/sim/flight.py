"""One simulation of a closed-loop diagram: its own Simulator and Context (`Flight`), run in
chunks with the verdict's rules checked on each, and the flight log decoded from the loggers
(`collect_log`, by the layouts of `signals`).
"""

from __future__ import annotations

import math
import time

import numpy as np
from pydrake.common import RandomGenerator
from pydrake.common.eigen_geometry import Quaternion
from pydrake.systems.analysis import InitializeParams, ResetIntegratorFromFlags, Simulator

from drake_gnc.errors import FlightError
from drake_gnc.interrupts import deferred_sigint
from drake_gnc.math.rotations import rotations
from drake_gnc.signals import (
    AIR_LOG,
    COMMAND,
    ESTIMATOR_OUTPUTS,
    ESTIMATOR_STATE,
    FLIGHT_LOG,
    GENERALIZED_FORCE,
    HEADING,
    IMU,
    INERTIAL,
    NAV_STATE,
    PLANT_STATE,
    POINTING,
    POSITION_VELOCITY,
    REFERENCE,
    REPLANNER_STATUS,
    Mode,
)
from drake_gnc.sim.diagram import ClosedLoop
from drake_gnc.sim.flight_log import MemoryLog
from drake_gnc.sim.verdict import FlightChecks, replanner_failure
from drake_gnc.systems.plant import start_rotors


class Flight:
    """One simulation of a ClosedLoop: its own Simulator and Context (all per-simulation state
    is in the Context), started from rest at `initial_position` (default: the first
    way-point) with attitude `initial_rotation` (default I, Eq. 45) at `start_time_s` (a
    sortie's take-off; default 0). Several flights of one diagram may run side by side;
    `clone` continues one as it would have gone on. `caching=False` runs with Drake's cache
    disabled: slower, and by Drake's rule the same numbers."""

    def __init__(self, loop: ClosedLoop, seed=0, initial_rotation=None, initial_position=None,
                 caching=True, start_time_s=0.0, _context=None):  # fmt: skip
        self.loop = loop
        self.sim = Simulator(loop.diagram, _context) if _context else Simulator(loop.diagram)
        self.context = self.sim.get_mutable_context()
        self.last_t = -math.inf  # the last instant taken from the loggers (take_log)
        if _context is None:
            if not caching:
                self.context.DisableCaching()
            loop.diagram.SetRandomContext(self.context, RandomGenerator(int(seed)))
            self.context.SetTime(round(start_time_s / loop.period) * loop.period)
            for sensor in (loop.imu, loop.aerodynamics, loop.gnss, loop.lidar):
                if sensor is not None:
                    sensor.set_seed(self.context, seed)
            pctx = loop.plant.GetMyMutableContextFromRoot(self.context)
            q = np.zeros(7)
            if initial_rotation is not None:
                q[:4] = Quaternion(np.asarray(initial_rotation)).wxyz()
            else:
                q[0] = 1.0
            q[4:] = loop.x0 if initial_position is None else initial_position
            loop.plant.SetPositions(pctx, q)
            loop.plant.SetVelocities(pctx, np.zeros(6))
            if loop.navigation is not None and loop.navigation.realistic:
                loop.controller.align(self.context, q[:4], q[4:], seed)
            start_rotors(loop.rotors, self.context, loop.hover_thrust_n / 4.0)
        ResetIntegratorFromFlags(self.sim, "runge_kutta2", loop.period / loop.steps_per_tick)
        self.sim.get_mutable_integrator().set_fixed_step_mode(True)
        # A clone's initialisation events have run already: run again, they would sample anew.
        # (Its loggers do log its first instant a second time: `take_log` keeps one.)
        self.sim.Initialize(InitializeParams(suppress_initialization_events=_context is not None))

    def clone(self):
        """A flight that continues from this one's Context (copied) exactly as it would."""
        other = Flight(self.loop, _context=self.context.Clone())
        other.last_t = self.last_t
        return other

    @property
    def ticks(self):
        """Control ticks simulated so far."""
        return round(self.context.get_time() / self.loop.period)

    def advance(self, ticks):
        """Advance to tick `ticks` (time ticks P: the same number as the ticks' own times);
        nothing if it is not ahead (Drake would publish that instant's samples again)."""
        if ticks > self.ticks:
            self.sim.AdvanceTo(ticks * self.loop.period)

    def take_log(self):
        """The log (`collect_log`) of the instants logged since the last call, which the
        loggers then forget: a flight of hours holds a second of samples at a time."""
        chunk = collect_log(self.loop, self.context)
        for logger in self.loop.loggers.values():
            logger.FindMutableLog(self.context).Clear()
        new = chunk["t"] > self.last_t
        if not new.all():
            chunk = {k: v[new] for k, v in chunk.items()}
        if len(chunk["t"]):
            self.last_t = float(chunk["t"][-1])
        return chunk

    def planner_state(self):
        """The re-planner's state (replanner.PlannerState), None without one."""
        planner = self.loop.replanner
        return planner.planner_state(self.context) if planner is not None else None

    def run(self, t_final=None, progress=None, checks=None, sink=None, landing_s=None,
            sortie=1):  # fmt: skip
        """Fly to t_final, or else to `landing_s` (default: the trajectory's end) plus the
        detours' delay, in chunks of about 1 s; returns (log, wall time s), the log being
        `sink`'s (default: a MemoryLog), to which each chunk goes with its `sortie`. Stops
        with FlightError at the first sample that breaks one of `checks` (default: NaN and
        divergence only) or when the re-planner gives up. Ctrl-C is taken between chunks
        (interrupts.deferred_sigint)."""
        checks = FlightChecks() if checks is None else checks
        sink = MemoryLog() if sink is None else sink
        loop = self.loop
        chunk = max(round(1.0 / loop.period), 1)
        landing = loop.t_final if landing_s is None else landing_s
        end = math.ceil((landing if t_final is None else t_final) / loop.period - 1e-9)
        wall0 = time.perf_counter()
        with deferred_sigint() as interrupted:
            try:
                while self.ticks < end:
                    self.advance(min(self.ticks + chunk, end))
                    interrupted()
                    log = self.take_log()
                    log["sortie"] = np.full(len(log["t"]), sortie, np.int16)
                    try:
                        checks.check_log(log)
                    except FlightError as e:
                        # The samples up to the failure (its own included) go with it, for
                        # the report: the flight ends there, not at the end of the chunk.
                        if e.t_s is not None:
                            n = int(np.searchsorted(log["t"], e.t_s, side="right"))
                            log = {k: v[:n] for k, v in log.items()}
                        sink.append(log)
                        raise
                    sink.append(log)
                    t = self.context.get_time()
                    state = self.planner_state()
                    gave_up = replanner_failure(state)
                    if gave_up is not None:
                        raise gave_up
                    if state is not None and state.mode == Mode.ENDED:
                        break  # the rest of the path out of reach: the flight ends here
                    if state is not None:
                        if t_final is None:  # the detours' delay lengthens the flight
                            t_end = landing + state.shift_s
                            if state.mode not in (Mode.IDLE, Mode.RESUMED):  # on a detour
                                t_end = max(t_end, t + 2.0)
                            end = math.ceil(t_end / loop.period - 1e-9)
                    if progress:
                        progress(t, end * loop.period, time.perf_counter() - wall0)
            except FlightError as e:
                e.log, e.wall_s = sink.result(), time.perf_counter() - wall0
                raise
        return sink.result(), time.perf_counter() - wall0


def simulate(loop: ClosedLoop, seed=0, t_final=None, initial_rotation=None,
             initial_position=None, progress=None, checks=None, caching=True):  # fmt: skip
    """A `Flight` of `loop` from its start, run to t_final (see `Flight.run`); returns
    (log dict, wall time s)."""
    flight = Flight(loop, seed, initial_rotation, initial_position, caching)
    return flight.run(t_final, progress, checks)


def _attitudes(quat):
    """The plant's quaternions (K, 4) normalised, and their rotations R (K, 3, 3, body to
    map), all samples in one compiled call (Drake's Quaternion(q).rotation() one sample at a
    time costs more than a control tick's simulation; a test checks the two agree)."""
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return quat, rotations(quat)


def _samples(log):
    """(times, rows) of a VectorLog, each instant once (a Simulator started on a cloned
    Context logs its first instant again), copied by the mask: the arrays Drake returns view
    the log's own buffer, which `Flight.take_log` clears and the next samples overwrite."""
    t = log.sample_times()
    once = np.r_[True, np.diff(t) > 0.0]
    return t[once], log.data().T[once]


def collect_log(loop: ClosedLoop, ctx):
    """The flight's log (docs/contracts.md `log.npz`) from the loggers in a simulation's context."""
    logs = {k: _samples(v.FindLog(ctx)) for k, v in loop.loggers.items()}
    t, rows = logs["flight"]
    out = _flight_rows(loop, t, rows)
    if "navigation" in logs:
        out.update(_navigation_rows(t, *logs["navigation"]))
    if "air" in logs:
        out.update(_air_rows(loop, ctx, t, *logs["air"]))
    if "replanner" in logs:
        out.update(_replanner_rows(loop, ctx, t, *logs["replanner"]))
    return out


def _flight_rows(loop, t, D):
    """The log's keys from the one logger at the controller's samples (signals.FLIGHT_LOG)."""
    X, ref, cmd, pnt, heading, rotors, imu = (D[:, row] for row in FLIGHT_LOG[:-1])
    quat, R = _attitudes(X[:, PLANT_STATE.quaternion])
    out = {
        "t": t,
        "position": X[:, PLANT_STATE.position],
        "velocity": X[:, PLANT_STATE.velocity],
        "quaternion_wxyz": quat,
        "angular_velocity_world": X[:, PLANT_STATE.angular_velocity_world],
        "b2": R[:, :, 1],
        "b3": R[:, :, 2],
        "reference_position": ref[:, REFERENCE.position],
        "reference_velocity": ref[:, REFERENCE.velocity],
        "reference_acceleration": ref[:, REFERENCE.acceleration],
        "thrust": cmd[:, COMMAND.thrust],
        "torque": cmd[:, COMMAND.torque],
        "rotor_thrust": rotors,
        "rotor_thrust_demand": cmd @ loop.mixer.T,
        "heading_rad": heading[:, HEADING.heading],
        "heading_rate_rad_s": heading[:, HEADING.heading_rate],
        "pointing_command": pnt[:, POINTING.pointing_command],
        "thrust_direction_command": pnt[:, POINTING.thrust_direction_command],
    }
    if loop.gnss is None:  # the paper's IMU
        out["measured_b1"] = imu[:, IMU.v1]
        out["measured_b2"] = imu[:, IMU.v2]
        out["measured_gyro"] = imu[:, IMU.gyro]
    else:
        out["measured_specific_force"] = imu[:, INERTIAL.accel]
        out["measured_gyro"] = imu[:, INERTIAL.gyro]
        out["measured_magnetic_field"] = imu[:, INERTIAL.magnetometer]
    return out


def _navigation_rows(t, nt, nav):
    """The estimate, logged at the same instants as the flight's rows: the navigation port's
    rows (signals.ESTIMATOR_OUTPUTS["navigation"])."""
    assert np.array_equal(nt, t)
    E, k = ESTIMATOR_STATE, ESTIMATOR_OUTPUTS["navigation"].start

    def rows(s):
        return nav[:, s.start - k : s.stop - k]

    pv_out, nominal = rows(E.position_velocity), rows(E.nominal)
    PV, NS = POSITION_VELOCITY, NAV_STATE
    return {
        "estimated_position": pv_out[:, PV.position],  # what the controller read
        "estimated_velocity": pv_out[:, PV.velocity],
        "estimated_quaternion_wxyz": rows(E.quaternion),
        "filter_position": nominal[:, NS.position],  # the filter's own, which sigma bounds
        "filter_velocity": nominal[:, NS.velocity],
        "filter_quaternion_wxyz": nominal[:, NS.quaternion],
        "estimated_gyro_bias": nominal[:, NS.gyro_bias],
        "estimation_sigma": rows(E.sigma),
    }


def _air_rows(loop, ctx, t, at, air):
    """As the re-planner's status below: a flight sample at t sees the air set at the last
    update before t, logged at the air's first sample >= t (or in the context)."""
    now = loop.aerodynamics.air(ctx)
    air = np.vstack([air, now])[np.searchsorted(at, t - 1e-9)]
    force = air[:, AIR_LOG.generalized_force]
    return {
        "wind_velocity": air[:, AIR_LOG.wind_velocity],
        "drag_force": force[:, GENERALIZED_FORCE.force],
    }


def _replanner_rows(loop, ctx, t, rt, rd):
    """A sample at time t logs the status before that instant's update: the one set at the
    last update before t, which the status log holds at its first sample >= t (and the
    context, after its last sample)."""
    st = np.vstack([rd, loop.replanner.planner_state(ctx).status()])
    st = st[np.searchsorted(rt, t - 1e-9)]
    mode = st[:, REPLANNER_STATUS.mode].astype(int)
    return {
        "replanner_active": np.isin(mode, (Mode.AVOIDING, Mode.MERGING)),
        "replanner_mode": mode,
        "replanner_obstacle": st[:, REPLANNER_STATUS.obstacle].astype(int),
        "replanner_time_shift_s": st[:, REPLANNER_STATUS.time_shift_s],
    }
