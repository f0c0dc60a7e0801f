"""Issue 4 system tests: full flights against the paper's accuracy bars, Theorem 1 sweeps,
the IMU's noise statistics, determinism, and the flight straight over S_p."""

import dataclasses

import numpy as np
import pytest
from finite_differences import assert_desired_rates_match
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink

from drake_gnc.config import SensorConfig, load_mission
from drake_gnc.errors import FlightError
from drake_gnc.outputs.metrics import tracking_figures
from drake_gnc.planning.plan import plan_mission
from drake_gnc.sim.diagram import build_closed_loop
from drake_gnc.sim.flight import simulate
from drake_gnc.sim.stability import attitude_sweep, random_axes
from drake_gnc.sim.verdict import FlightChecks, surroundings
from drake_gnc.systems.controller import desired_attitude, heading_profile, make_gains
from drake_gnc.systems.sensors import Imu


def flight_checks(plan, loop):
    """Every rule of the verdict, as `drake-gnc fly` checks it."""
    return FlightChecks.for_flight(plan, loop.mixer, surroundings(plan))


ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
BARS_M = {"flat_rectangle": 2.8e-3, "tilted_hexagon": 4.1e-3}  # paper Sec. 4, after 5 s


@pytest.fixture(scope="module")
def plans():
    return {s: plan_mission(load_mission(ROOT / "maps" / s / "mission.yaml")) for s in BARS_M}


@pytest.mark.parametrize("scenario", sorted(BARS_M))
@pytest.mark.parametrize("use_filter", [False, True], ids=["raw", "filtered"])
def test_full_flight_meets_the_papers_bar(plans, scenario, use_filter):
    """120 s with the paper's noise (seed 0), both designs: max error after 5 s under the
    paper's figure, torque within what a 4.34 kg airframe gives (10 N m roll/pitch, ~1 yaw)."""
    plan = plans[scenario]
    loop = build_closed_loop(plan, use_filter=use_filter)
    checks = flight_checks(plan, loop)
    if not use_filter:
        # The paper's raw design: its noisy torque (peaks near 3 N m) asks a rotor for
        # negative thrust, which the verdict calls not completed; flown on, the mixer gives
        # up the yaw it can't have. The paper's bar is checked on that flight.
        with pytest.raises(FlightError, match="rotor limit"):
            simulate(loop, seed=0, t_final=20.0, checks=checks)
        checks = dataclasses.replace(checks, mixer=None)
    log, _ = simulate(loop, seed=0, checks=checks)
    assert log["t"][-1] == pytest.approx(plan.trajectory.t_final, abs=0.01)
    f = tracking_figures(log)
    assert f["max_position_error_m"] < BARS_M[scenario]
    assert f["max_pointing_error_deg"] < 5.0
    peak = f["peak_torque_n_m"]
    assert max(peak[0], peak[1]) < 10.0 and peak[2] < 1.5


@pytest.mark.parametrize("attitude_only", [True, False], ids=["attitude_loop", "full_loop"])
@pytest.mark.parametrize("use_filter", [False, True], ids=["raw", "filtered"])
def test_recovers_from_170_degrees(plans, attitude_only, use_filter):
    """Theorem 1 with the saturated feedback (docs/controller.md [saturation]) on a few
    random axes (all 50 run in `make bench`)."""
    cases = attitude_sweep(
        plans["flat_rectangle"], random_axes(3, seed=7), 170.0, attitude_only, use_filter
    )
    assert all(c.converged for c in cases), [(c.final_attitude_error_deg, c.note) for c in cases]


def test_straight_line_tracks_with_no_noise(plans):
    plan = plans["flat_rectangle"]
    m = plan.mission
    quiet = dataclasses.replace(m.sensors, vector_noise_variance=0.0, gyro_noise_variance=0.0)
    plan_q = dataclasses.replace(plan, mission=dataclasses.replace(m, sensors=quiet))
    loop = build_closed_loop(plan_q, use_filter=False)
    log, _ = simulate(loop, t_final=20.0)  # the first main segment: a straight line
    w = log["t"] > 5.0
    assert np.abs(log["reference_velocity"][w, 0]).max() > 0.9  # really flying
    err = np.linalg.norm(log["position"][w] - log["reference_position"][w], axis=1)
    assert err.max() < 2e-4  # 0.1 mm seen: the IMU's one-sample latency


def _flat_overpass(plans, dt):
    """The flat field's reference sampled every dt, the gains, and the horizontal distance
    to S_p at each sample."""
    plan = plans["flat_rectangle"]
    sp = plan.pointing_target()
    m = plan.mission
    g = make_gains(m.vehicle, m.controller, m.sensors, sp, plan.path.theta_rad)
    tr = plan.trajectory
    t = np.arange(0.0, tr.t_final, dt)
    D = tr.derivatives(t)
    return g, tr, t, D, np.linalg.norm(D[:, :2] - sp[:2], axis=1)


def test_flight_over_the_pointing_target_stays_smooth(plans):
    """Flat field: the corridor y = 3.75 runs straight over S_p (docs/pointing.md). Along the
    reference, with the heading the controller commands, b2d must turn continuously: no step
    of more than a smooth rate allows, and Omega_d' stays bounded, so the yaw torque it asks
    stays within 1 N m."""
    g, tr, t, D, passes = _flat_overpass(plans, 0.002)
    assert passes.min() < 0.05  # the flight does pass over S_p
    H = heading_profile(g, D, 0.002)
    out = [desired_attitude(g, y[:3], y[3:6], y, h, np.zeros(3)) for y, h in zip(D, H, strict=True)]
    b2d = np.array([o[1][1] for o in out])
    W = np.array([o[2] for o in out])
    dW = np.array([o[3] for o in out])
    step = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", b2d[1:], b2d[:-1]), -1, 1)))
    assert step.max() < 0.5  # deg per 2 ms, i.e. under 4.4 rad/s
    assert np.abs(np.diff(W, axis=0)).max() < 0.05  # Omega_d continuous
    assert 0.1377 * np.abs(dW[:, 2]).max() < 1.0
    # The turn really happens: b2d reverses across the pass.
    k = int(np.argmin(passes))
    assert b2d[k - 4000] @ b2d[k + 4000] < -0.9


def test_desired_rates_near_the_pointing_target_match_finite_differences(plans):
    g, tr, t, D, passes = _flat_overpass(plans, 0.01)
    k = int(np.argmin(passes))
    times = t[k] + np.linspace(-2.5, 2.5, 11)
    assert_desired_rates_match(g, tr, times, atol_w=1e-5, atol_dw=1e-4)


def test_imu_noise_mean_and_variance_match_the_setting():
    """The IMU's samples over 20 000 ticks of a fixed attitude: means, variances, no
    correlation one tick apart nor between channels; another seed, other noise."""
    cfg = SensorConfig(vector_noise_variance=4e-4, gyro_noise_variance=9e-4)
    b = DiagramBuilder()
    q = np.array([np.cos(0.3), 0.0, np.sin(0.3), 0.0])  # 34 deg about y
    state = np.concatenate([q, [1, 2, 3], [0.1, -0.2, 0.3], [0, 0, 0]])
    src = b.AddSystem(ConstantVectorSource(state))
    imu = b.AddSystem(Imu(cfg))
    b.Connect(src.get_output_port(), imu.GetInputPort("plant_state"))
    log = b.AddSystem(VectorLogSink(9, imu.period_s))
    b.Connect(imu.get_output_port(), log.get_input_port())
    d = b.Build()
    runs = []
    for seed in (3, 4):
        sim = Simulator(d)
        imu.set_seed(sim.get_mutable_context(), seed)
        sim.AdvanceTo(40.0)  # 20 000 samples
        runs.append(log.FindLog(sim.get_context()).data().T[10:])
    X = runs[0]
    n = len(X)
    R = np.array([[np.cos(0.6), 0, np.sin(0.6)], [0, 1, 0], [-np.sin(0.6), 0, np.cos(0.6)]])
    r1, r2 = np.array(cfg.gravity_direction), np.array(cfg.magnetic_direction)
    truth = np.concatenate([R.T @ r1, R.T @ (r2 / np.linalg.norm(r2)), R.T @ [0.1, -0.2, 0.3]])
    var = np.array([4e-4] * 6 + [9e-4] * 3)
    # Means within 4.5 standard errors; variances within 5% (the chi-square spread at
    # n = 20 000 is 1%); samples one period apart, and channels, uncorrelated (a correlation
    # estimate's spread is 1 / sqrt(n) = 0.007).
    assert np.all(np.abs(X.mean(axis=0) - truth) < 4.5 * np.sqrt(var / n))
    np.testing.assert_allclose(X.var(axis=0), var, rtol=0.05)
    e = (X - truth) / np.sqrt(var)
    assert np.all(np.abs(np.mean(e[1:] * e[:-1], axis=0)) < 0.05)
    corr = np.corrcoef(e.T)
    assert np.abs(corr - np.eye(9)).max() < 0.05
    other = (runs[1] - truth) / np.sqrt(var)
    assert np.abs(np.mean(e * other, axis=0)).max() < 0.05  # seeds 3 and 4 independent
    # Normal, not only its first two moments: the fraction beyond 2 sigma (4.55 %).
    assert abs(np.mean(np.abs(e) > 2.0) - 0.0455) < 0.005


def test_same_seed_same_flight_other_seed_other_noise(plans):
    loop = build_closed_loop(plans["flat_rectangle"])
    a, _ = simulate(loop, seed=11, t_final=2.0)
    b, _ = simulate(loop, seed=11, t_final=2.0)
    c, _ = simulate(loop, seed=12, t_final=2.0)
    for k in ("position", "measured_b1", "torque"):
        np.testing.assert_array_equal(a[k], b[k])
    assert np.abs(a["measured_b1"] - c["measured_b1"]).max() > 1e-3
    np.testing.assert_array_equal(a["reference_position"], c["reference_position"])
