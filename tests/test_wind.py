"""Wind and drag against independent truth: the Dryden spectra of MIL-F-8785C written here
from the standard, and the drag law integrated by scipy on a free flight."""

import math

import numpy as np
import pytest
from fields import flat_rectangle_mission
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource
from scipy.integrate import solve_ivp
from scipy.signal import welch

from drake_gnc.config import VehicleConfig, WindConfig
from drake_gnc.systems.plant import add_quadrotor
from drake_gnc.systems.wind import Aerodynamics, DrydenModel, aero_step, dryden_intensities

FT = 0.3048


def _mil_spectra(w, sigma, length, V):
    """One-sided gust spectra (m^2/s^2 per rad/s) of MIL-F-8785C's Dryden form."""
    Lu, Lv, Lw = length
    su, sv, sw = sigma
    phi_u = su**2 * 2 * Lu / (math.pi * V) / (1 + (Lu * w / V) ** 2)

    def lateral(s, L):
        return s**2 * L / (math.pi * V) * (1 + 3 * (L * w / V) ** 2) / (1 + (L * w / V) ** 2) ** 2

    return np.array([phi_u, lateral(sv, Lv), lateral(sw, Lw)])


def test_low_altitude_intensities_and_scales():
    """At 50 ft: L_w = 50 ft, L_u = 50 / (0.177 + 0.000823 * 50)^1.2 ft, sigma_w / sigma_u =
    (0.177 + 0.000823 * 50)^0.4 (the standard's formulas, evaluated here)."""
    sigma, length = dryden_intensities(2.0, 50 * FT)
    k = 0.177 + 0.000823 * 50
    np.testing.assert_allclose(length, np.array([50 / k**1.2, 50 / k**1.2, 50]) * FT)
    np.testing.assert_allclose(sigma, [2.0, 2.0, 2.0 * k**0.4])


def test_dryden_gusts_have_the_standards_variance_and_spectrum():
    """A long seeded run of the discretised filters: each gust component's variance is
    sigma^2 and its Welch spectrum follows the standard's, within the estimates' scatter."""
    V, dt, n = 5.0, 0.05, 200_000
    mean = np.array([3.0, 4.0, 0.0])
    model = DrydenModel.build(mean, 1.0, 2.0, V, dt)
    sigma, length = dryden_intensities(1.0, 2.0)
    state = np.eye(1, 13)[0]
    x = model.P0 @ np.zeros(5)
    wind = np.empty((n, 3))
    zero = np.zeros(3)
    for k in range(n):
        x, wind[k], _ = aero_step(
            state, x, mean, model.Phi, model.G, model.C, model.M, zero, 0.0, 7, k
        )
    # Back to (along the mean wind, across it, up).
    gust = (wind - mean) @ model.M
    np.testing.assert_allclose(gust.var(axis=0), sigma**2, rtol=0.08)
    f, P = welch(gust, fs=1 / dt, nperseg=4096, axis=0)  # one-sided, per Hz
    w = 2 * math.pi * f
    band = (f > 0.02) & (f < 2.0)
    expected = _mil_spectra(w[band], sigma, length, V).T * (2 * math.pi)  # per Hz: dw = 2 pi df
    ratio = P[band] / expected
    # Averaged over the band the estimate is unbiased; each bin scatters by about 10 %.
    np.testing.assert_allclose(ratio.mean(axis=0), 1.0, atol=0.08)
    assert np.percentile(np.abs(ratio - 1), 90) < 0.35


def test_drag_decelerates_a_free_flight_as_its_formula_says():
    """Rotors holding the vehicle's weight, level, sliding at 3 m/s through a 2 m/s
    headwind-component wind: the horizontal velocity follows m v' = -c (v - w) - c_p |v - w|
    (v - w), integrated here by scipy."""
    vehicle = VehicleConfig(rotor_drag_n_s_m=(0.4, 0.6, 0.1), parasitic_drag_n_s2_m2=0.05)
    wind = WindConfig(mean_m_s=(-2.0, 0.5, 0.0), gust_std_m_s=0.0, rate_hz=500.0)
    b = DiagramBuilder()
    plant, _, rotors = add_quadrotor(b, vehicle)
    hover = vehicle.mass_kg * vehicle.gravity_m_s2 / 4
    b.Connect(
        b.AddSystem(ConstantVectorSource(np.full(4, hover))).get_output_port(),
        rotors.get_input_port(),
    )
    aero = b.AddSystem(Aerodynamics(wind, vehicle, 2.0, 3.0, 0.002))
    b.Connect(plant.get_state_output_port(), aero.GetInputPort("plant_state"))
    b.Connect(
        aero.GetOutputPort("generalized_force"), plant.get_applied_generalized_force_input_port()
    )
    diagram = b.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    pctx = plant.GetMyMutableContextFromRoot(ctx)
    plant.SetPositions(pctx, [1, 0, 0, 0, 0, 0, 10])
    v0 = np.array([3.0, -1.0, 0.0])
    plant.SetVelocities(pctx, np.r_[np.zeros(3), v0])
    sim.get_mutable_integrator().set_target_accuracy(1e-8)
    sim.AdvanceTo(2.0)
    v_sim = plant.GetVelocities(pctx)[3:]

    c = np.array(vehicle.rotor_drag_n_s_m)
    w = np.array(wind.mean_m_s)

    def f(t, v):
        rel = v - w
        return (
            -c * rel - vehicle.parasitic_drag_n_s2_m2 * np.linalg.norm(rel) * rel
        ) / vehicle.mass_kg

    ref = solve_ivp(f, (0, 2.0), v0, rtol=1e-10, atol=1e-12).y[:, -1]
    # The force is held for 2 ms between samples: a first-order error of about dt |v''|.
    np.testing.assert_allclose(v_sim, ref, atol=2e-3)
    assert np.linalg.norm(v_sim - v0) > 0.3  # the drag did act


@pytest.mark.parametrize("seed", [0, 3])
def test_same_seed_same_gusts(seed):
    mean = np.array([0.0, 5.0, 0.0])
    model = DrydenModel.build(mean, 1.0, 2.0, 5.0, 0.01)
    state, zero = np.eye(1, 13)[0], np.zeros(3)

    def run(s):
        x, out = np.zeros(5), []
        for k in range(200):
            x, wind, _ = aero_step(
                state, x, mean, model.Phi, model.G, model.C, model.M, zero, 0.0, s, k
            )
            out.append(wind)
        return np.array(out)

    np.testing.assert_array_equal(run(seed), run(seed))
    assert np.abs(run(seed) - run(seed + 1)).max() > 0.01


def _windy_flight(tmp_path, k_i):
    from drake_gnc.config import load_mission
    from drake_gnc.sim.mission import simulate_mission

    mission = flat_rectangle_mission(
        tmp_path / f"k{k_i}",
        f"wind: {{mean: [0.0, 4.0, 0.0], gust_std: 0.0}}\ncontroller: {{k_i: {k_i}}}\n",
    )
    return simulate_mission(load_mission(mission), t_final=16.0)


def test_a_crosswind_offsets_the_track_by_drag_over_k_x_and_integral_action_removes_it(
    tmp_path,
):
    """Along the first row at constant speed in a steady crosswind, the position loop alone
    holds the drag off with an offset F / k_x (F from the drag law at the relative airspeed,
    computed here); with integral action the offset goes."""
    out = _windy_flight(tmp_path, 0.0)
    log, m = out.log, out.plan.mission
    t = log["t"]
    sel = (t > 8.0) & (t < 15.0)
    v = log["reference_velocity"][sel].mean(axis=0)
    rel = v - np.array([0.0, 4.0, 0.0])
    c = np.array(m.vehicle.rotor_drag_n_s_m)
    drag = -c * rel - m.vehicle.parasitic_drag_n_s2_m2 * np.linalg.norm(rel) * rel
    offset = (log["position"] - log["reference_position"])[sel].mean(axis=0)
    assert np.linalg.norm(v) > 0.5  # flying along the row
    np.testing.assert_allclose(offset[1], drag[1] / m.controller.k_x, rtol=0.1)
    out = _windy_flight(tmp_path, 40.0)
    log = out.log
    offset = (log["position"] - log["reference_position"])[sel].mean(axis=0)
    assert np.abs(offset).max() < 3e-3


@pytest.mark.parametrize(
    "extra, k_i",
    [
        ("", 0.0),  # the paper's world: the paper's controller
        ("wind: {mean: [0.0, 0.0, 0.0]}\n", 40.0),  # in still air, drag acts
        ("wind: {mean: [3.0, 0.0, 0.0]}\n", 40.0),
        ("sensors: {model: realistic}\n", 40.0),
        ("wind: {mean: [3.0, 0.0, 0.0]}\ncontroller: {k_i: 0.0}\n", 0.0),  # as the user says
        ("sensors: {model: realistic}\ncontroller: {k_i: 12.5}\n", 12.5),
    ],
)
def test_integral_action_is_on_by_default_in_air_and_in_the_realistic_world(tmp_path, extra, k_i):
    from drake_gnc.config import load_mission

    mission = load_mission(flat_rectangle_mission(tmp_path / "m", extra))
    assert mission.controller.k_i == k_i


@pytest.mark.parametrize(
    "wind, seeds",
    [((0.0068, -3.735), (229466, *range(6))), ((-4.479, 0.846), (989728, *range(6)))],
)
def test_the_start_in_a_wind_asks_no_rotor_for_negative_thrust(tmp_path, wind, seeds):
    """Started at rest in the air in a 4 m/s wind (the paper's noisy vector IMU, whose first
    sample starts the attitude filter a few degrees off): over noise seeds, two of them once
    asking for -2.2 and -0.3 N at t = 0.002 s, no rotor is asked for less than 0 N or more
    than its limit in the first half second."""
    import dataclasses

    from drake_gnc.config import load_mission
    from drake_gnc.planning.plan import plan_mission
    from drake_gnc.sim.diagram import build_closed_loop
    from drake_gnc.sim.mission import simulate_mission

    extra = f"wind: {{mean: [{wind[0]}, {wind[1]}, 0.0]}}\n"
    mission = load_mission(flat_rectangle_mission(tmp_path / "m", extra))
    plan = plan_mission(mission)
    loop = build_closed_loop(plan)
    top = mission.vehicle.rotor_max_thrust_n
    for seed in seeds:
        out = simulate_mission(dataclasses.replace(mission, seed=seed), plan, loop, t_final=0.5)
        assert out.failure is None, (seed, out.failure)
        demand = out.log["rotor_thrust_demand"]
        assert demand.min() >= 0.0 and demand.max() <= top, seed
