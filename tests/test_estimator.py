"""The realistic navigation chain (docs/estimator.md): accelerometer, gyro bias, GNSS and the
error-state EKF, each against an independent truth, and the controller fed by it alone."""

import dataclasses
import math

import numpy as np
import pytest
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, TrajectorySource, VectorLogSink
from pydrake.trajectories import PiecewisePolynomial
from scipy import stats

from drake_gnc.config import SensorConfig, WindConfig, load_mission
from drake_gnc.planning.plan import plan_mission
from drake_gnc.signals import ESTIMATOR_STATE, GNSS_FIX, INERTIAL, PLANT_STATE
from drake_gnc.sim.diagram import build_closed_loop, tick_period
from drake_gnc.sim.flight import Flight, simulate
from drake_gnc.sim.stability import hover_trajectory
from drake_gnc.systems.sensors import Gnss, InertialSensors
from drake_gnc.world.clearance import Clearance
from drake_gnc.world.dem import Terrain
from drake_gnc.world.field import Field
from drake_gnc.world.grid import OccupancyGrid

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
G = 9.81


def _mission(**sensors):
    m = load_mission(ROOT / "maps" / "flat_rectangle" / "mission.yaml")
    s = dataclasses.replace(m.sensors, model="realistic", **sensors)
    return dataclasses.replace(
        m, sensors=s, controller=dataclasses.replace(m.controller, attitude_filter="ekf")
    )


@pytest.fixture(scope="module")
def realistic_plan():
    return plan_mission(_mission())


def _quat_to_R(q):
    return Quaternion(q / np.linalg.norm(q)).rotation()


def test_accelerometer_measures_specific_force():
    """On a flight with drag (a 3 m/s wind), through the first corners: the noise-free
    accelerometer measures the specific force, computed here from the forces instead of the
    plant's acceleration: (sum of rotor thrusts e_3 + R^T F_drag) / m. The log's row at t_k
    holds the state before that instant's updates: the sample taken at t_(k-1), with the
    thrusts, drag and attitude of row k-1."""
    m = _mission(accel_noise_std_m_s2=0.0, gyro_noise_std_rad_s=0.0, magnetometer_noise_std=0.0)
    m = dataclasses.replace(m, wind=WindConfig(mean_m_s=(3.0, 0.0, 0.0)))
    loop = build_closed_loop(plan_mission(m))
    log, _ = simulate(loop, t_final=12.0)
    R = np.array([Quaternion(q).rotation() for q in log["quaternion_wxyz"][1:-1]])
    thrust, drag = log["rotor_thrust"][1:-1], log["drag_force"][1:-1]
    expected = np.einsum("kji,kj->ki", R, drag)
    expected[:, 2] += thrust.sum(axis=1)
    expected /= m.vehicle.mass_kg
    measured = log["measured_specific_force"][2:]
    # To 1e-4 m/s^2: the integrator's quaternion leaves unit norm by parts per million.
    np.testing.assert_allclose(measured, expected, atol=1e-4)
    # The manoeuvre is no hover: the specific force is not g e_3 in the body frame.
    assert np.abs(measured - [0.0, 0.0, G]).max() > 0.05


def _sensor_diagram(system, period, ports):
    b = DiagramBuilder()
    b.AddSystem(system)
    for name, value in ports.items():
        if not hasattr(value, "get_output_port"):
            value = ConstantVectorSource(value)
        src = b.AddSystem(value)
        b.Connect(src.get_output_port(), system.GetInputPort(name))
    out = system.get_output_port()
    log = b.AddSystem(VectorLogSink(out.size(), period))
    b.Connect(out, log.get_input_port())
    return b.Build(), log


def test_gyro_bias_is_a_random_walk_of_its_rate():
    """At rest, the gyro reads its bias plus white noise: over 100 s at 500 Hz the sample's
    std is gyro_noise_std (seen in sample-to-sample jumps), and the difference of
    consecutive 1 s means has the variance of a random walk's, (2/3) walk^2 (1 s), plus the
    white noise's 2 std^2 / 500."""
    sens = SensorConfig(model="realistic", gyro_bias_walk=0.01, gyro_noise_std_rad_s=0.002)
    period = 0.002
    grid = OccupancyGrid(np.ones((4, 4), bool), 1.0, np.zeros(2))
    imu = InertialSensors(sens, G, Field(grid, Clearance(grid), grid, Terrain(), 0.0), period)
    state = np.zeros(PLANT_STATE.size)
    state[PLANT_STATE.quaternion] = (1.0, 0.0, 0.0, 0.0)
    diagram, log = _sensor_diagram(
        imu, period, {"plant_state": state, "plant_acceleration": np.zeros(6)}
    )
    sim = Simulator(diagram)
    imu.set_seed(sim.get_mutable_context(), 11)
    sim.Initialize()
    sim.AdvanceTo(100.0)
    gyro = log.FindLog(sim.get_context()).data().T[:, INERTIAL.gyro]
    means = gyro[1:].reshape(100, 500, 3).mean(axis=1)
    steps = np.diff(means, axis=0).ravel()
    n = len(steps)
    lo, hi = stats.chi2.ppf([0.001, 0.999], n) / n
    ratio = np.var(steps) / (2.0 / 3.0 * 0.01**2 + 2 * 0.002**2 / 500)
    assert lo < ratio < hi
    # Sample to sample: twice the white noise's variance plus one tick of the walk's.
    jumps = np.diff(gyro[1:], axis=0).ravel()
    assert np.var(jumps) == pytest.approx(2 * 0.002**2 + 0.01**2 * period, rel=0.02)


def test_gnss_fixes_arrive_at_their_rate_after_their_latency():
    """Fixes of a vehicle moving at (1, -2, 0.5) m/s: each fix is delivered `gnss_latency`
    after it is taken on the fix period's grid, and holds the position and velocity of
    then, to its noise."""
    sens = SensorConfig(model="realistic", gnss_rate_hz=10.0, gnss_latency_s=0.06,
                        gnss_position_std_m=1e-6, gnss_velocity_std_m_s=1e-6)  # fmt: skip
    tick = tick_period(500.0)
    v = np.array([1.0, -2.0, 0.5])
    times = np.array([0.0, 10.0])
    states = np.zeros((PLANT_STATE.size, 2))
    states[PLANT_STATE.quaternion, :] = [[1.0], [0.0], [0.0], [0.0]]
    states[PLANT_STATE.position, 1] = 10.0 * v
    states[PLANT_STATE.velocity, :] = v[:, None]
    source = TrajectorySource(PiecewisePolynomial.FirstOrderHold(times, states))
    gnss = Gnss(sens, tick, 50, 30)
    diagram, log = _sensor_diagram(gnss, tick, {"plant_state": source})
    sim = Simulator(diagram)
    sim.AdvanceTo(3.0)
    d = log.FindLog(sim.get_context())
    t, fix = d.sample_times(), d.data().T
    # The log's row at tick k holds the output before that instant's updates: the last fix
    # delivered before it, at tick 30 + 50 j < k, taken at tick 50 j.
    k = np.round(t / tick).astype(int)
    late = k > 30
    taken = np.where(late, (k - 31) // 50 * 50, 0) * tick
    np.testing.assert_allclose(fix[late, GNSS_FIX.time], taken[late], atol=1e-9)
    np.testing.assert_allclose(fix[late, GNSS_FIX.position], taken[late, None] * v, atol=1e-4)
    np.testing.assert_allclose(fix[:, GNSS_FIX.velocity], np.tile(v, (len(t), 1)), atol=1e-4)
    # One new fix every 0.1 s: sequence numbers step by one.
    seq = fix[:, GNSS_FIX.sequence]
    assert set(np.diff(seq)) == {0.0, 1.0} and seq[-1] - seq[0] == pytest.approx(29 + 1)


def _log_so3(R):
    aa = RotationMatrix(R).ToAngleAxis()
    return aa.axis() * aa.angle()


def test_estimator_is_consistent(realistic_plan):
    """Normalised estimation error squared (12 states: p, v, attitude, gyro bias) at 10, 20
    and 30 s of ten independently seeded flights: its mean lies within the chi-square
    bounds (99.8 %) for 30 independent samples of 12 degrees of freedom."""
    loop = build_closed_loop(realistic_plan)
    E = ESTIMATOR_STATE
    nees = []
    for seed in range(10):
        flight = Flight(loop, seed=seed)
        for t_s in (10.0, 20.0, 30.0):
            flight.advance(round(t_s / loop.period))
            ctx = flight.context
            x_est = loop.controller.estimate(ctx)
            plant_state = loop.plant.get_state_output_port().Eval(
                loop.plant.GetMyContextFromRoot(ctx)
            )
            bias = loop.imu.bias(ctx)
            nominal = x_est[E.nominal]
            R_true = _quat_to_R(plant_state[PLANT_STATE.quaternion])
            R_hat = _quat_to_R(nominal[6:10])
            e = np.concatenate(
                [
                    plant_state[PLANT_STATE.position] - nominal[0:3],
                    plant_state[PLANT_STATE.velocity] - nominal[3:6],
                    _log_so3(R_hat.T @ R_true),
                    bias - nominal[10:13],
                ]
            )
            P = x_est[E.covariance].reshape(12, 12)
            nees.append(e @ np.linalg.solve(P, e))
    n = len(nees)
    lo, hi = stats.chi2.ppf([0.001, 0.999], 12 * n) / n
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)


def test_same_seed_same_realistic_flight(realistic_plan):
    loop = build_closed_loop(realistic_plan)
    a, _ = simulate(loop, seed=5, t_final=3.0)
    b, _ = simulate(loop, seed=5, t_final=3.0)
    c, _ = simulate(loop, seed=6, t_final=3.0)
    for key in ("position", "estimated_position", "measured_gyro", "rotor_thrust"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["estimated_position"], c["estimated_position"])


def test_controller_reads_only_the_sensors(realistic_plan):
    """The wiring: the controller, which hosts the estimator, reads the inertial sensors,
    the GNSS receiver and the reference, and nothing else: no port carries the plant's
    state to it."""
    loop = build_closed_loop(realistic_plan, trajectory=hover_trajectory(realistic_plan, 5.0))
    feeds = {}
    for (dst, i), (src, _) in loop.diagram.connection_map().items():
        if dst.get_name() == "controller":
            feeds[dst.get_input_port(i).get_name()] = src.get_name()
    assert feeds == {"imu": "inertial_sensors", "gnss": "gnss", "reference": "reference"}
    assert loop.imu.get_output_port().size() == INERTIAL.size  # force, rates, field


def test_gnss_latency_is_compensated():
    """Cruising at 1.5 m/s with fixes 90 ms late: the estimate is not dragged behind the
    vehicle (its along-track error averages under 3 mm); a filter that took the fixes as
    fresh would trail by a good part of 1.5 m/s x 90 ms = 13.5 mm."""
    m = _mission(gnss_latency_s=0.09)
    m = dataclasses.replace(m, cruise_speed_m_s=1.5)
    plan = plan_mission(m)
    log, _ = simulate(build_closed_loop(plan), t_final=40.0)
    k = log["t"] > 5.0
    v = log["velocity"][k]
    speed = np.linalg.norm(v, axis=1)
    cruising = speed > 1.0
    along = np.einsum(
        "ki,ki->k",
        (log["filter_position"][k] - log["position"][k])[cruising],
        v[cruising] / speed[cruising, None],
    )
    assert abs(along.mean()) < 3e-3, along.mean()


def test_paper_sensors_with_the_ekf_attitude_hover(realistic_plan):
    """The paper's IMU with the estimator's attitude in place of the Mahony filter: hovering
    from attitude I, the vehicle holds its place and turns b_2 to S_p."""
    m = load_mission(ROOT / "maps" / "flat_rectangle" / "mission.yaml")
    m = dataclasses.replace(m, controller=dataclasses.replace(m.controller, attitude_filter="ekf"))
    plan = plan_mission(m)
    loop = build_closed_loop(plan, trajectory=hover_trajectory(plan, 10.0))
    assert loop.navigation is not None and not loop.navigation.realistic
    log, _ = simulate(loop, t_final=10.0)
    p0 = plan.waypoints.position[0]
    assert np.linalg.norm(log["position"][-1] - p0) < 2e-3
    s = plan.pointing_target() - p0
    s[2] = 0.0
    s /= np.linalg.norm(s)
    assert math.degrees(math.acos(np.clip(log["b2"][-1] @ s, -1, 1))) < 1.0


def test_realistic_flight_folder_shows_the_estimator(tmp_path):
    """A realistic flight's folder: metrics with the navigation figures (tracking against
    the estimate, the estimate's own errors, each from the log), the log's estimate and
    sigma, and the report's figures of them and of the rotors against their limits."""
    import json

    from drake_gnc.outputs.flight_folder import write_flight
    from drake_gnc.sim.mission import simulate_mission

    outcome = simulate_mission(_mission(), t_final=8.0)
    write_flight(outcome, tmp_path / "out")
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    log = np.load(tmp_path / "out" / "log.npz")
    k = log["t"] > 5.0
    est = log["estimated_position"][k]
    assert m["max_estimation_error_m"] == pytest.approx(
        np.linalg.norm(est - log["position"][k], axis=1).max()
    )
    assert m["max_estimated_position_error_m"] == pytest.approx(
        np.linalg.norm(est - log["reference_position"][k], axis=1).max()
    )
    assert 0.0 < m["max_attitude_estimation_error_deg"] < 2.0
    assert log["estimation_sigma"].shape == (len(log["t"]), 12)
    html = (tmp_path / "out" / "report.html").read_text()
    for title in (
        "Estimation errors and their 3-sigma bounds",
        "Estimated and true position",
        "Rotor thrusts against their limits",
        "Accelerometer: specific force",
    ):
        assert title in html
