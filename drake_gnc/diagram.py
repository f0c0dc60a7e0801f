"""The closed loop as one Drake diagram (stages 4-7), and its simulation.

reference (C++ TrajectorySource) -> [replanner: global + correction (C++ Adder and
TrajectorySource), the correction planned at 50 Hz] -> controller with its mixer (Python,
500 Hz, ZOH) -> rotor limits (C++ Saturation) -> propellers (C++) -> plant (C++
MultibodyPlant) -> IMU (Python, noise from a C++ RandomSource) and position/velocity sensor
(C++ MatrixGain) -> controller. Every periodic event falls on the controller's ticks
(`tick_period`), so the simulator takes no extra steps.

Integrator: fixed-step second-order Runge-Kutta at the controller's period (2 ms). The input is
held between controller samples, so the step cannot usefully exceed it; at that step RK2's
error on this smooth flight is far below the mm-level tracking error, it keeps the quaternion
close to unit norm (MultibodyPlant normalises it when it evaluates poses), and it needs two
derivative evaluations per step where error-controlled RK3 needs three and would be held at
the same 2 ms by the discrete events anyway.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from pydrake.common import RandomDistribution, RandomGenerator
from pydrake.common.eigen_geometry import Quaternion
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    Adder,
    MatrixGain,
    Multiplexer,
    RandomSource,
    VectorLogSink,
)

from drake_gnc.controller import add_controller, make_gains
from drake_gnc.errors import FlightError
from drake_gnc.interrupts import deferred_sigint
from drake_gnc.plant import add_quadrotor
from drake_gnc.replanner import (
    AVOIDING,
    BLOCKED,
    IDLE,
    MERGING,
    RESUMED,
    RangeSensor,
    add_replanner,
    cylinders,
)
from drake_gnc.riccati import make_reference_source
from drake_gnc.sensors import Imu
from drake_gnc.verdict import FlightChecks


@dataclass
class ClosedLoop:
    diagram: object
    plant: object
    scene_graph: object
    controller: object
    imu: object
    loggers: dict
    rows: dict  # name -> rows of the "flight" log
    period: float
    t_final: float
    x0: np.ndarray  # initial position
    mixer: np.ndarray  # (4, 4): rotor thrust demand = mixer @ (f, tau)
    replanner: object = None


def _logger(b, name, port, period):
    log = b.AddSystem(VectorLogSink(port.size(), period))
    log.set_name(f"log_{name}")
    b.Connect(port, log.get_input_port())
    return log


def tick_period(rate_hz, multiples=()):
    """The controller's period, 1 / rate_hz to within a few units of round-off, chosen so that
    every multiple n P (n in `multiples`: the slower clocks' ticks) is exact: then Drake's
    event times j (n P) and the ticks (j n) P are the same real number, rounded once, and
    every event falls on a tick (with P = 1 / rate_hz, 300 Hz and 50 Hz do not)."""
    mantissa, exponent = math.frexp(1.0 / rate_hz)
    bits = max((int(n).bit_length() for n in multiples), default=0)
    return math.ldexp(round(math.ldexp(mantissa, 53 - bits)), exponent - 53 + bits)


def build_closed_loop(plan, use_filter=None, trajectory=None):
    """The diagram for `plan` (a planning.Plan); `trajectory` overrides the reference."""
    mission = plan.mission
    sens, ctrl = mission.sensors, mission.controller
    # The re-planner's updates are a whole number of control ticks apart (config checks it).
    every_ticks = round(sens.rate_hz / mission.replanner.range_rate_hz)
    period = tick_period(sens.rate_hz, (every_ticks,) if mission.obstacles else ())
    if use_filter is not None:
        ctrl = dataclasses.replace(ctrl, attitude_filter="mahony" if use_filter else "none")
    traj = plan.trajectory if trajectory is None else trajectory
    b = DiagramBuilder()
    plant, scene_graph, rotors = add_quadrotor(b, mission.vehicle)
    ref = b.AddSystem(make_reference_source(traj))
    gains = make_gains(mission.vehicle, ctrl, sens, plan.pointing_target(), plan.path.theta_rad)
    controller, ctrl_out = add_controller(b, gains, period)
    imu = b.AddSystem(Imu(sens, period))
    noise = b.AddSystem(RandomSource(RandomDistribution.kGaussian, 9, period))
    noise.set_name("imu_noise")
    b.Connect(noise.get_output_port(), imu.GetInputPort("noise"))
    b.Connect(plant.get_state_output_port(), imu.GetInputPort("plant_state"))
    # Position/velocity sensor: select p and v from the plant state (+ optional noise).
    sel = np.zeros((6, 13))
    sel[0:3, 4:7] = np.eye(3)
    sel[3:6, 10:13] = np.eye(3)
    pv = b.AddSystem(MatrixGain(sel))
    pv.set_name("position_velocity_sensor")
    b.Connect(plant.get_state_output_port(), pv.get_input_port())
    pv_out = pv.get_output_port()
    if sens.position_noise_std_m > 0 or sens.velocity_noise_std_m_s > 0:
        pv_noise = b.AddSystem(RandomSource(RandomDistribution.kGaussian, 6, period))
        pv_noise.set_name("position_velocity_noise")
        scale = b.AddSystem(
            MatrixGain(np.diag([sens.position_noise_std_m] * 3 + [sens.velocity_noise_std_m_s] * 3))
        )
        add = b.AddSystem(Adder(2, 6))
        b.Connect(pv_noise.get_output_port(), scale.get_input_port())
        b.Connect(scale.get_output_port(), add.get_input_port(1))
        b.Connect(pv_out, add.get_input_port(0))
        pv_out = add.get_output_port()
    b.Connect(pv_out, controller.GetInputPort("position_velocity"))
    b.Connect(imu.get_output_port(), controller.GetInputPort("imu"))
    tracked = ref.get_output_port()
    replanner = None
    every = every_ticks * period
    if mission.obstacles:
        # The re-planner between the reference and the controller: global + its correction.
        obstacles = cylinders(mission, plan.field.terrain)
        ranges = b.AddSystem(RangeSensor(obstacles))
        b.Connect(plant.get_state_output_port(), ranges.GetInputPort("plant_state"))
        replanner, global_in, tracked = add_replanner(
            b, plan, obstacles, mission.replanner, every, period
        )
        b.Connect(ref.get_output_port(), global_in)
        b.Connect(ranges.GetOutputPort("ranges"), replanner.GetInputPort("ranges"))
    b.Connect(tracked, controller.GetInputPort("reference"))
    b.Connect(ctrl_out["rotors"], rotors.get_input_port())
    # One logger at the controller's samples for everything that changes at its rate (one
    # system publishing per tick, not five), split into named rows when read.
    logged = {
        "state": plant.get_state_output_port(),
        "reference": tracked,
        "command": ctrl_out["command"],
        "pointing": ctrl_out["pointing"],
        "heading": ctrl_out["heading"],
        "rotors": rotors.get_output_port(),
        "imu": imu.get_output_port(),
    }
    mux = b.AddSystem(Multiplexer([port.size() for port in logged.values()]))
    mux.set_name("logged_signals")
    rows, k = {}, 0
    for i, (name, port) in enumerate(logged.items()):
        b.Connect(port, mux.get_input_port(i))
        rows[name], k = slice(k, k + port.size()), k + port.size()
    loggers = {"flight": _logger(b, "flight", mux.get_output_port(), period)}
    if replanner is not None:  # its status changes only at its updates: logged at their rate
        loggers["replanner"] = _logger(b, "replanner", replanner.GetOutputPort("status"), every)
    diagram = b.Build()
    diagram.set_name("vineyard_flight")
    return ClosedLoop(
        diagram,
        plant,
        scene_graph,
        controller,
        imu,
        loggers,
        rows,
        period,
        traj.t_final,
        traj.state([traj.t0])[0, :3],
        np.array(gains.mixer),
        replanner,
    )


def simulate(
    loop: ClosedLoop,
    seed=0,
    t_final=None,
    initial_rotation=None,
    initial_position=None,
    progress=None,
    checks=None,
    caching=True,
):
    """Simulate from rest at the first way-point, attitude I (Eq. 45) unless given; returns
    (log dict, wall time s). The simulation advances in chunks of about 1 s, on the
    controller's ticks, and stops with FlightError at the first sample that breaks one of
    `checks` (verdict.FlightChecks; default: NaN and divergence only) or when the re-planner
    gives up. Ctrl-C is taken between chunks (interrupts.deferred_sigint). `caching=False`
    runs with Drake's cache disabled: slower, and by Drake's rule the same numbers."""
    checks = FlightChecks() if checks is None else checks
    diagram = loop.diagram
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    if not caching:
        ctx.DisableCaching()
    diagram.SetRandomContext(ctx, RandomGenerator(int(seed)))
    pctx = loop.plant.GetMyMutableContextFromRoot(ctx)
    q = np.zeros(7)
    quat = Quaternion(np.asarray(initial_rotation)) if initial_rotation is not None else None
    q[:4] = quat.wxyz() if quat is not None else [1.0, 0.0, 0.0, 0.0]
    q[4:] = loop.x0 if initial_position is None else initial_position
    loop.plant.SetPositions(pctx, q)
    loop.plant.SetVelocities(pctx, np.zeros(6))
    ResetIntegratorFromFlags(sim, "runge_kutta2", loop.period)
    sim.get_mutable_integrator().set_fixed_step_mode(True)
    # Chunk ends m P with m a whole number of ticks: the same numbers as the ticks' times.
    chunk = max(round(1.0 / loop.period), 1)
    ticks_end = math.ceil((loop.t_final if t_final is None else t_final) / loop.period - 1e-9)
    wall0 = time.perf_counter()
    m, k0 = 0, 0
    with deferred_sigint() as interrupted:
        try:
            sim.Initialize()
            while m < ticks_end:
                m = min(m + chunk, ticks_end)
                t = m * loop.period
                sim.AdvanceTo(t)
                interrupted()
                k0 = _check_chunk(loop, ctx, k0, checks)
                if loop.replanner is not None:
                    status = loop.replanner.status(ctx)
                    if int(status[0]) == BLOCKED:
                        raise FlightError(f"mission not completed: {loop.replanner.blocked_reason}")
                    if t_final is None:  # the detours' delay lengthens the flight
                        t_end = loop.t_final + float(status[2])
                        if int(status[0]) not in (IDLE, RESUMED):  # still on a detour
                            t_end = max(t_end, t + 2.0)
                        ticks_end = math.ceil(t_end / loop.period - 1e-9)
                if progress:
                    progress(t, ticks_end * loop.period, time.perf_counter() - wall0)
        except FlightError as e:
            # The log up to the failure goes with the error, for the report.
            e.log, e.wall_s = collect_log(loop, ctx), time.perf_counter() - wall0
            raise
    wall = time.perf_counter() - wall0
    return collect_log(loop, ctx), wall


def _check_chunk(loop, ctx, k0, checks):
    """Check the samples logged since index k0; returns the next index."""
    log = loop.loggers["flight"].FindLog(ctx)
    D = log.data()[:, k0:].T
    pointing = D[:, loop.rows["pointing"]]
    quat = D[:, loop.rows["state"]][:, :4]
    w, x, y, z = (quat / np.linalg.norm(quat, axis=1, keepdims=True)).T
    b2 = np.column_stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)])
    checks.check(
        log.sample_times()[k0:],
        D[:, loop.rows["state"]][:, 4:7],
        D[:, loop.rows["reference"]][:, :3],
        D[:, loop.rows["command"]],
        b2,
        pointing[:, :3],
    )
    return k0 + len(D)


def collect_log(loop: ClosedLoop, ctx):
    logs = {k: v.FindLog(ctx) for k, v in loop.loggers.items()}
    t = logs["flight"].sample_times()
    D = logs["flight"].data().T
    X, ref, cmd, pnt, heading, rotors, imu = (
        D[:, loop.rows[k]]
        for k in ("state", "reference", "command", "pointing", "heading", "rotors", "imu")
    )
    quat = X[:, :4] / np.linalg.norm(X[:, :4], axis=1, keepdims=True)
    R = np.array([Quaternion(qq).rotation() for qq in quat])
    out = {
        "t": t,
        "position": X[:, 4:7],
        "velocity": X[:, 10:13],
        "quaternion_wxyz": quat,
        "attitude": R,
        "angular_velocity_world": X[:, 7:10],
        "b2": R[:, :, 1],
        "b3": R[:, :, 2],
    }
    out.update(
        {
            "reference_position": ref[:, :3],
            "reference_velocity": ref[:, 3:6],
            "reference_acceleration": ref[:, 6:9],
            "thrust": cmd[:, 0],
            "torque": cmd[:, 1:4],
            "rotor_thrust": rotors,
            "rotor_thrust_demand": cmd @ loop.mixer.T,
            "heading_rad": heading[:, 0],
            "heading_rate_rad_s": heading[:, 1],
            "pointing_command": pnt[:, :3],
            "thrust_direction_command": pnt[:, 3:6],
            "measured_b1": imu[:, 0:3],
            "measured_b2": imu[:, 3:6],
            "measured_gyro": imu[:, 6:9],
        }
    )
    if "replanner" in logs:
        # A sample at time t logs the status before that instant's update: the one set at
        # the last update before t, which the status log holds at its first sample >= t
        # (and the context, after its last sample).
        rlog = logs["replanner"]
        st = np.vstack([rlog.data().T, loop.replanner.status(ctx)])
        st = st[np.searchsorted(rlog.sample_times(), t - 1e-9)]
        out["replanner_active"] = np.isin(st[:, 0], (AVOIDING, MERGING))
        out["replanner_mode"] = st[:, 0].astype(int)
        out["replanner_obstacle"] = st[:, 1].astype(int)
        out["replanner_time_shift_s"] = st[:, 2]
    return out
