"""The closed loop as one Drake diagram (stages 4-7), and its simulation.

reference (C++ TrajectorySource) -> [re-planner (Python, its state in the Context, updated at
the range sensor's 50 Hz)] -> controller with its mixer (numba-compiled, 500 Hz, ZOH) -> rotor
limits (C++ Saturation) -> propellers (C++) -> plant (C++ MultibodyPlant) -> IMU
(numba-compiled, its noise a function of the seed and the tick) and position/velocity sensor
(C++ MatrixGain) -> controller. With `sensors.model: realistic` (docs/estimator.md) the
sensors are the inertial sensors (accelerometer, gyro with bias, magnetometer) and a GNSS
receiver, which the controller reads through the estimator it runs; the re-planner's
obstacles come from a lidar and perception (docs/perception.md); a `wind` section adds the
air (docs/wind.md). Every periodic event falls on the controller's ticks (`tick_period`),
so the simulator takes no extra steps; all per-simulation values are in the Context
(`Flight`).

Integrator: fixed-step second-order Runge-Kutta at the controller's period (2 ms). The input is
held between controller samples, so the step cannot usefully exceed it; at that step RK2's
error on this smooth flight is far below the mm-level tracking error, it keeps the quaternion
close to unit norm (MultibodyPlant normalises it when it evaluates poses), and it needs two
derivative evaluations per step where error-controlled RK3 needs three and would be held at
the same 2 ms by the discrete events anyway. A motor lag shorter than two periods is the one
dynamics too fast for that step: the tick is then split into equal steps (`rk2_steps`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import (
    Adder,
    MatrixGain,
    Multiplexer,
    RandomSource,
    VectorLogSink,
)

from drake_gnc.planning.replanner import ReplannerSetup
from drake_gnc.signals import (
    AIR_LOG,
    FLIGHT_LOG,
    GENERALIZED_FORCE,
    PLANT_STATE,
    POSITION_VELOCITY,
    TRAJECTORY_STATE,
)
from drake_gnc.systems.controller import add_controller, make_gains
from drake_gnc.systems.estimator import Navigation
from drake_gnc.systems.perception import Lidar, Perception, World
from drake_gnc.systems.plant import add_quadrotor
from drake_gnc.systems.reference import make_reference_source
from drake_gnc.systems.replanner import RangeSensor, add_replanner
from drake_gnc.systems.sensors import Gnss, Imu, InertialSensors
from drake_gnc.systems.wind import Aerodynamics


@dataclass
class ClosedLoop:
    diagram: object
    plant: object
    scene_graph: object
    controller: object
    imu: object
    loggers: dict  # "flight" (rows: signals.FLIGHT_LOG), "replanner" (REPLANNER_STATUS)
    period: float
    t_final: float
    x0: np.ndarray  # initial position
    mixer: np.ndarray  # (4, 4): rotor thrust demand = mixer @ (f, tau)
    replanner: object = None
    aerodynamics: object = None
    rotors: object = None  # plant.rotor_dynamics: limits, and lag (started at hover)
    hover_thrust_n: float = 0.0
    navigation: object = None  # estimator.Navigation the controller hosts (realistic, or ekf)
    gnss: object = None  # sensors.Gnss, with the realistic sensors
    lidar: object = None  # perception.Lidar, with the realistic sensors and obstacles
    steps_per_tick: int = 1  # RK2 steps per control tick (rk2_steps)


def _logger(b, name, port, period):
    log = b.AddSystem(VectorLogSink(port.size(), period))
    log.set_name(f"log_{name}")
    b.Connect(port, log.get_input_port())
    return log


# Ticks a flight may last on the exact grid: 2^22 at 500 Hz is 2.3 h of flight.
HORIZON_TICKS = 2**22


def tick_period(rate_hz):
    """The controller's period P: 1 / rate_hz to a relative 2^-31, with so few significant
    bits that every m P with m < HORIZON_TICKS is exact. Every clock of the diagram ticks on
    whole multiples of P (with an offset of whole multiples too), so Drake's event times,
    offset + j period, and the controller's ticks (o + j n) P are the same numbers, not 1 ulp
    apart: an event 1 ulp after a tick is a step of its own, or is lost (a GNSS fix whose
    delivery fell 1 ulp after a logger's sample was never delivered)."""
    mantissa, exponent = math.frexp(1.0 / rate_hz)
    bits = HORIZON_TICKS.bit_length()
    return math.ldexp(round(math.ldexp(mantissa, 53 - bits)), exponent - 53 + bits)


def rk2_steps(period_s, motor_time_constant_s):
    """RK2 steps per control tick: one, unless the motor lag tau is shorter than two. On the
    lag y' = (u - y) / tau, one RK2 step of z = step / tau multiplies y's distance to the
    held command by 1 - z + z^2 / 2: 0.625 at z = 1/2 (the exact lag: exp(-1/2) = 0.607), but 1 at
    z = 2, where the thrust never moves (and more beyond, where it diverges)."""
    if motor_time_constant_s <= 0.0:
        return 1
    return max(1, math.ceil(2.0 * period_s / motor_time_constant_s - 1e-9))  # P: 1/rate + ulps


def _position_velocity_sensor(b, plant, sens, period):
    """The paper's position/velocity sensor: p and v selected from the plant state (C++),
    with optional white noise. Returns its output port (signals.POSITION_VELOCITY)."""
    sel = np.zeros((POSITION_VELOCITY.size, PLANT_STATE.size))
    sel[POSITION_VELOCITY.position, PLANT_STATE.position] = np.eye(3)
    sel[POSITION_VELOCITY.velocity, PLANT_STATE.velocity] = np.eye(3)
    pv = b.AddSystem(MatrixGain(sel))
    pv.set_name("position_velocity_sensor")
    b.Connect(plant.get_state_output_port(), pv.get_input_port())
    if sens.position_noise_std_m == 0 and sens.velocity_noise_std_m_s == 0:
        return pv.get_output_port()
    pv_noise = b.AddSystem(RandomSource(RandomDistribution.kGaussian, 6, period))
    pv_noise.set_name("position_velocity_noise")
    scale = b.AddSystem(
        MatrixGain(np.diag([sens.position_noise_std_m] * 3 + [sens.velocity_noise_std_m_s] * 3))
    )
    add = b.AddSystem(Adder(2, 6))
    b.Connect(pv_noise.get_output_port(), scale.get_input_port())
    b.Connect(scale.get_output_port(), add.get_input_port(1))
    b.Connect(pv.get_output_port(), add.get_input_port(0))
    return add.get_output_port()


def build_closed_loop(plan, use_filter=None, trajectory=None):
    """The diagram for `plan` (a planning.Plan); `trajectory` overrides the reference.

    The systems are added in the order data flows (the diagram keeps that order, and its
    random sources draw their seeds in it): plant, reference, controller, sensors,
    re-planner, air, loggers."""
    mission = plan.mission
    period = tick_period(mission.sensors.rate_hz)
    ctrl = mission.controller
    if use_filter is not None:
        ctrl = dataclasses.replace(ctrl, attitude_filter="mahony" if use_filter else "none")
    traj = plan.trajectory if trajectory is None else trajectory
    b = DiagramBuilder()
    plant, scene_graph, rotors = add_quadrotor(b, mission.vehicle)
    ref = b.AddSystem(make_reference_source(plan.reference if trajectory is None else traj))
    gains = make_gains(
        mission.vehicle, ctrl, mission.sensors, plan.pointing_target(), plan.path.theta_rad
    )
    x0 = traj.state([traj.t0])[0, TRAJECTORY_STATE.position]
    navigation = _navigation(mission, ctrl, period, x0)  # the estimator the controller hosts
    controller, ctrl_out = add_controller(b, gains, period, navigation)
    sensors = _add_sensors(b, plan, plant, controller, ctrl_out, period)
    replanner, lidar, tracked = _add_replanner(b, plan, plant, ref, sensors, period)
    b.Connect(tracked, controller.GetInputPort("reference"))
    aero = _add_air(b, mission, plant, period)
    b.Connect(ctrl_out["rotors"], rotors.get_input_port())
    logged = {
        "state": plant.get_state_output_port(),
        "reference": tracked,
        "command": ctrl_out["command"],
        "pointing": ctrl_out["pointing"],
        "heading": ctrl_out["heading"],
        "rotors": rotors.get_output_port(),
        "imu": sensors.imu_out,
    }
    loggers = _add_loggers(b, mission, period, logged, replanner, aero, sensors.navigation_out)
    diagram = b.Build()
    diagram.set_name("vineyard_flight")
    return ClosedLoop(
        diagram,
        plant,
        scene_graph,
        controller,
        sensors.imu,
        loggers,
        period,
        traj.t_final,
        x0,
        np.array(gains.mixer),
        replanner,
        aero,
        rotors,
        mission.vehicle.mass_kg * mission.vehicle.gravity_m_s2,
        navigation,
        sensors.gnss,
        lidar,
        rk2_steps(period, mission.vehicle.motor_time_constant_s),
    )


def _ticks(mission, rate_hz):
    """Control ticks between two updates of a clock of `rate_hz` (config checks it is whole)."""
    return round(mission.sensors.rate_hz / rate_hz)


def lidar_period_s(mission):
    """The lidar's scan period (s): whole controller ticks (its scans fall on the ticks)."""
    return _ticks(mission, mission.sensors.lidar_rate_hz) * tick_period(mission.sensors.rate_hz)


def _latency_ticks(mission):
    return round(mission.sensors.gnss_latency_s * mission.sensors.rate_hz)


def _navigation(mission, ctrl, period, x0):
    """The estimator the controller hosts [host]: with the realistic sensors, or the ekf
    attitude filter on the paper's IMU (its attitude; p, v stay exact); None otherwise."""
    sens, g = mission.sensors, mission.vehicle.gravity_m_s2
    if sens.model == "realistic":
        return Navigation(sens, g, period, x0, _latency_ticks(mission))
    if ctrl.attitude_filter == "ekf":
        return Navigation(sens, g, period, x0)
    return None


@dataclass
class _Sensors:
    """What `_add_sensors` added: the IMU (or the realistic inertial sensors) and its output
    port (signals.IMU or signals.INERTIAL); with the realistic sensors the GNSS receiver and
    the estimate's port (logged, and the pose perception places the lidar's returns by)."""

    imu: object
    imu_out: object
    gnss: object = None
    navigation_out: object = None


def _add_sensors(b, plan, plant, controller, ctrl_out, period) -> _Sensors:
    """The controller's sensors on the plant: the paper's IMU and position/velocity sensor,
    or the realistic inertial sensors and GNSS receiver [sensors], read through the
    estimator the controller hosts."""
    mission = plan.mission
    sens = mission.sensors
    if sens.model == "realistic":
        imu = b.AddSystem(InertialSensors(sens, mission.vehicle.gravity_m_s2, plan.field, period))
        b.Connect(
            plant.get_generalized_acceleration_output_port(), imu.GetInputPort("plant_acceleration")
        )
        fix_ticks = _ticks(mission, sens.gnss_rate_hz)
        gnss = b.AddSystem(Gnss(sens, period, fix_ticks, _latency_ticks(mission)))
        b.Connect(plant.get_state_output_port(), gnss.GetInputPort("plant_state"))
        b.Connect(gnss.GetOutputPort("fix"), controller.GetInputPort("gnss"))
        out = _Sensors(imu, imu.get_output_port(), gnss, ctrl_out["estimate_navigation"])
    else:
        imu = b.AddSystem(Imu(sens, period))
        pv = _position_velocity_sensor(b, plant, sens, period)
        b.Connect(pv, controller.GetInputPort("position_velocity"))
        out = _Sensors(imu, imu.get_output_port())
    b.Connect(plant.get_state_output_port(), imu.GetInputPort("plant_state"))
    b.Connect(out.imu_out, controller.GetInputPort("imu"))
    return out


def _add_replanner(b, plan, plant, ref, sensors: _Sensors, period):
    """The re-planner between the reference and the controller, with what senses the
    obstacles: the paper's ideal range sensor, or (realistic) a lidar and perception on the
    estimator's pose [lidar] [fit]. Returns (re-planner, lidar, the reference port the
    controller tracks); without obstacles (None, None, the reference's own port)."""
    mission = plan.mission
    if not mission.obstacles:
        return None, None, ref.get_output_port()
    obstacles, lidar = plan.obstacles(), None
    sens = mission.sensors
    if sens.model == "realistic":
        world = World.of(plan.field, obstacles)
        lidar = b.AddSystem(Lidar(sens, world, lidar_period_s(mission)))
        b.Connect(plant.get_state_output_port(), lidar.GetInputPort("plant_state"))
        ranges = b.AddSystem(Perception(lidar, world, sens, period))
        b.Connect(lidar.GetOutputPort("scan"), ranges.GetInputPort("scan"))
        b.Connect(sensors.navigation_out, ranges.GetInputPort("navigation"))
    else:
        ranges = b.AddSystem(RangeSensor(obstacles))
        b.Connect(plant.get_state_output_port(), ranges.GetInputPort("plant_state"))
    w = plan.waypoints
    setup = ReplannerSetup.build(
        plan.field,
        plan.trajectory,
        w.t[w.corner.astype(bool)],
        mission.altitude_agl_m,
        plan.barrier_m,
        mission.replanner,
        _ticks(mission, mission.replanner.range_rate_hz) * period,
    )
    replanner, tracked = add_replanner(b, setup, ref.get_output_port())
    b.Connect(ranges.GetOutputPort("sensed"), replanner.GetInputPort("sensed"))
    return replanner, lidar, tracked


def _add_air(b, mission, plant, period):
    """The air (a `wind` section): wind, gusts and drag on the airframe; None without one."""
    if mission.wind is None:
        return None
    airspeed = max(float(np.linalg.norm(mission.wind.mean_m_s[:2])), mission.cruise_speed_m_s)
    air_period = _ticks(mission, mission.wind.rate_hz) * period
    aero = b.AddSystem(
        Aerodynamics(mission.wind, mission.vehicle, mission.altitude_agl_m, airspeed, air_period)
    )
    b.Connect(plant.get_state_output_port(), aero.GetInputPort("plant_state"))
    b.Connect(
        aero.GetOutputPort("generalized_force"), plant.get_applied_generalized_force_input_port()
    )
    return aero


def _add_loggers(b, mission, period, logged, replanner, aero, navigation_out):
    """One logger at the controller's samples for everything that changes at its rate (one
    system publishing per tick, not seven), its rows named by signals.FLIGHT_LOG; the
    re-planner's status at its updates (it changes only then), the air at its rate, the
    estimate at the controller's."""
    # Sized by the layout: a port of another size would not connect.
    assert list(logged) == list(FLIGHT_LOG._fields[:-1])
    mux = b.AddSystem(Multiplexer([row.stop - row.start for row in FLIGHT_LOG[:-1]]))
    mux.set_name("logged_signals")
    for i, port in enumerate(logged.values()):
        b.Connect(port, mux.get_input_port(i))
    loggers = {"flight": _logger(b, "flight", mux.get_output_port(), period)}
    if replanner is not None:
        every = _ticks(mission, mission.replanner.range_rate_hz) * period
        loggers["replanner"] = _logger(b, "replanner", replanner.GetOutputPort("status"), every)
    if aero is not None:
        air = b.AddSystem(Multiplexer([AIR_LOG.wind_velocity.stop, GENERALIZED_FORCE.size]))
        air.set_name("logged_air")
        b.Connect(aero.GetOutputPort("wind_velocity"), air.get_input_port(0))
        b.Connect(aero.GetOutputPort("generalized_force"), air.get_input_port(1))
        air_period = _ticks(mission, mission.wind.rate_hz) * period
        loggers["air"] = _logger(b, "air", air.get_output_port(), air_period)
    if navigation_out is not None:
        loggers["navigation"] = _logger(b, "navigation", navigation_out, period)
    return loggers
