"""Real rotors: the first-order motor lag behind the limits, and thrust coefficients off the
controller's model, against their formulas."""

import numpy as np
import pytest
from fields import flat_rectangle_mission
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink

from drake_gnc.config import VehicleConfig, load_mission
from drake_gnc.sim.mission import simulate_mission
from drake_gnc.systems.plant import rotor_dynamics


@pytest.mark.parametrize("tau", [0.005, 0.03])
def test_motor_lag_step_response(tau):
    """From rest, a step command: each rotor's thrust is c (1 - exp(-t / tau)), c the
    command limited to [0, rotor_max_thrust] (40 N asked of a 30 N rotor gives 30 N's step)."""
    vehicle = VehicleConfig(motor_time_constant_s=tau)
    b = DiagramBuilder()
    rotors = b.AddSystem(rotor_dynamics(vehicle))
    command = np.array([5.0, 12.0, 40.0, -3.0])
    b.Connect(b.AddSystem(ConstantVectorSource(command)).get_output_port(), rotors.get_input_port())
    log = b.AddSystem(VectorLogSink(4, 0.001))
    b.Connect(rotors.get_output_port(), log.get_input_port())
    sim = Simulator(b.Build())
    sim.get_mutable_integrator().set_target_accuracy(1e-9)
    sim.AdvanceTo(5 * tau)
    d = log.FindLog(sim.get_context())
    t, y = d.sample_times(), d.data().T
    expected = np.clip(command, 0, 30.0) * (1 - np.exp(-t / tau))[:, None]
    np.testing.assert_allclose(y, expected, atol=1e-6)


def _flight(tmp_path, name, vehicle, t_final=20.0):
    mission = flat_rectangle_mission(tmp_path / name, f"vehicle: {vehicle}\n")
    return simulate_mission(load_mission(mission), t_final=t_final)


@pytest.mark.parametrize("tau", [0.001, 0.003])
def test_a_lag_shorter_than_the_step_follows_its_command_in_flight(tmp_path, tau):
    """A motor lag under two 2 ms steps, in flight: over each tick the thrust moves toward
    the command held over it as exp(-P / tau) says. (One RK2 step a tick multiplies the
    distance by 1 - z + z^2 / 2, z = P / tau: 1 at tau = 1 ms, the thrust never moving; the
    tick is split instead, diagram.rk2_steps.)"""
    log = _flight(tmp_path, "fast", f"{{motor_time_constant: {tau}}}", t_final=3.0).log
    period = np.diff(log["t"]).mean()
    held = np.clip(log["rotor_thrust_demand"][1:], 0.0, 30.0)  # logged at the tick's end
    thrust = log["rotor_thrust"]
    exact = held + (thrust[:-1] - held) * np.exp(-period / tau)
    distance = np.abs(thrust[:-1] - held).max()
    assert distance > 1.0  # the start's transient moves the commands
    assert np.abs(thrust[1:] - exact).max() < 0.02 * distance


def test_rotors_stronger_than_the_model_lift_the_vehicle_by_the_formula(tmp_path):
    """Rotors giving (1 + e) times the thrust the controller believes: in steady flight the
    position loop balances m g against (1 + e)(m g - k_x e_z), so the vehicle flies
    e_z = e m g / ((1 + e) k_x) above its reference."""
    e = 0.1
    out = _flight(tmp_path, "strong", f"{{thrust_error: {e}}}")
    m = out.plan.mission
    err = out.log["position"][:, 2] - out.log["reference_position"][:, 2]
    steady = err[out.log["t"] > 10.0].mean()
    weight = m.vehicle.mass_kg * m.vehicle.gravity_m_s2
    np.testing.assert_allclose(steady, e * weight / ((1 + e) * m.controller.k_x), rtol=0.05)


def test_a_flight_with_lagging_rotors_starts_at_hover_and_tracks(tmp_path):
    """With a 30 ms motor lag the rotors start at hover thrust (no drop at t = 0) and the
    reference is tracked as closely as by ideal rotors, within a millimetre."""
    lag = _flight(tmp_path, "lag", "{motor_time_constant: 0.03}")
    ideal = _flight(tmp_path, "ideal", "{motor_time_constant: 0.0}")
    m = lag.plan.mission
    hover = m.vehicle.mass_kg * m.vehicle.gravity_m_s2 / 4
    np.testing.assert_allclose(lag.log["rotor_thrust"][0], hover, rtol=1e-12)
    assert lag.failure is None and ideal.failure is None
    gap = np.abs(lag.log["rotor_thrust"] - lag.log["rotor_thrust_demand"]).max()
    assert gap > 0.1  # the thrust does lag its command
    errs = []
    for out in (lag, ideal):
        t = out.log["t"]
        e = np.linalg.norm(out.log["position"] - out.log["reference_position"], axis=1)
        errs.append(e[t > 5.0].max())
    assert errs[0] < errs[1] + 1e-3
