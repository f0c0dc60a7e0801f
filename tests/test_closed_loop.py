"""System tests: the real Drake diagram (C++ plant, Python IMU and controller) in closed loop."""

import dataclasses
import inspect

import numpy as np
import pytest
from finite_differences import assert_desired_rates_match

from drake_gnc.config import load_mission
from drake_gnc.planning.plan import plan_mission
from drake_gnc.sim.diagram import build_closed_loop
from drake_gnc.sim.flight import simulate
from drake_gnc.sim.stability import hover_trajectory
from drake_gnc.systems.controller import control_law, make_gains

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def plan():
    m = load_mission(ROOT / "maps" / "flat_rectangle" / "mission.yaml")
    quiet = dataclasses.replace(m.sensors, vector_noise_variance=0.0, gyro_noise_variance=0.0)
    return plan_mission(dataclasses.replace(m, sensors=quiet))


@pytest.mark.parametrize("use_filter", [False, True])
def test_hover_converges_to_pointing_attitude(plan, use_filter):
    ref = hover_trajectory(plan, 10.0)
    p0 = plan.waypoints.position[0]
    loop = build_closed_loop(plan, use_filter=use_filter, trajectory=ref)
    log, _ = simulate(loop, t_final=10.0)
    # Starting at attitude I, the vehicle must yaw to point b2 at S_p and hold position.
    assert np.linalg.norm(log["position"][-1] - p0) < 5e-3
    sp = plan.pointing_target()
    s = (sp - p0) / np.linalg.norm(sp - p0)
    s_perp = s - s[2] * np.array([0, 0, 1.0])
    s_perp /= np.linalg.norm(s_perp)
    assert np.degrees(np.arccos(np.clip(log["b2"][-1] @ s_perp, -1, 1))) < 3.0


def test_controller_inputs_carry_no_attitude(plan):
    ref = hover_trajectory(plan, 10.0)
    loop = build_closed_loop(plan, trajectory=ref)
    names = {
        loop.controller.get_input_port(i).get_name()
        for i in range(loop.controller.num_input_ports())
    }
    assert names == {"imu", "position_velocity", "reference"}
    assert "R" not in inspect.signature(control_law).parameters
    # What actually feeds them in the diagram: the IMU's measurement, the position/velocity
    # sensor and the reference; the plant's state (which holds the attitude) reaches the
    # controller only through those two sensors.
    feeds = {}
    for (dst, i), (src, _) in loop.diagram.connection_map().items():
        if dst.get_name() == "controller":
            feeds[dst.get_input_port(i).get_name()] = src.get_name()
    assert feeds == {  # and the rotors get only the controller's mixer's commands
        "imu": "imu",
        "position_velocity": "position_velocity_sensor",
        "reference": "reference",
    }
    assert loop.imu.get_output_port().size() == 9  # b_1, b_2, gyro: no attitude in it


def test_desired_rates_match_finite_differences(plan):
    """Omega_d and Omega_d' (docs/controller.md [omega-d]) against central differences of
    R_d(t) on the plan's reference, with the vehicle on it (zero feedback)."""
    m = plan.mission
    g = make_gains(m.vehicle, m.controller, m.sensors, plan.pointing_target(), 0.0)
    tr = plan.trajectory
    times = np.random.default_rng(0).uniform(1, tr.t_final - 1, 12)
    assert_desired_rates_match(g, tr, times, atol_w=1e-6, atol_dw=1e-5)
