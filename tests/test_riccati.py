"""The Riccati generator against independent optima (tests/reference_minsnap.py)."""

import numpy as np
import pytest
from reference_minsnap import kkt_min_snap, sweep_ode, zoh_min_snap

from drake_gnc.config import load_mission
from drake_gnc.planning.plan import plan_mission
from drake_gnc.planning.riccati import default_weights, solve_min_snap
from drake_gnc.planning.trajectory import PiecewiseReference
from drake_gnc.systems.reference import make_reference_source

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
DEFAULT_W = (1e4, 1e3, 10.0)


def random_case(seed, n=7, h=4.0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * h
    Y = np.zeros((n, 9))
    Y[:, :3] = np.cumsum(rng.normal(0, 2.0, (n, 3)), axis=0)
    Y[:, 3:6] = rng.normal(0, 1.0, (n, 3))
    Y[:, 6:] = rng.normal(0, 0.2, (n, 3))
    x0 = np.zeros(12)
    x0[:3] = Y[0, :3]
    return t, Y, x0


def coupled_weights(seed):
    """Random SPD S and R with cross-axis terms."""
    rng = np.random.default_rng(seed + 100)
    A = rng.normal(size=(9, 9))
    S = A @ A.T + np.diag(np.repeat(DEFAULT_W, 3))
    B = rng.normal(size=(3, 3))
    R = B @ B.T + np.eye(3)
    return S, np.zeros((12, 12)), R


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("coupled", [False, True])
def test_matches_polynomial_kkt_optimum(seed, coupled):
    t, Y, x0 = random_case(seed)
    S, Q, R = coupled_weights(seed) if coupled else default_weights(*DEFAULT_W, 0.0, 1.0)
    tr = solve_min_snap(t, Y, x0, S, Q, R)
    J, pos = kkt_min_snap(t, Y, x0, S, R)
    tt = np.random.default_rng(seed).uniform(t[0], t[-1], 200)
    assert np.abs(tr.state(tt)[:, :3] - pos(tt)).max() < 1e-8
    assert abs(tr.cost - J) / J < 1e-8


@pytest.mark.parametrize("scenario", ["flat_rectangle", "tilted_hexagon"])
def test_shipped_scenarios_match_kkt_and_pass_waypoints(scenario):
    plan = plan_mission(load_mission(ROOT / "maps" / scenario / "mission.yaml"))
    w, (S, _, R) = plan.waypoints, plan.weights
    J, pos = kkt_min_snap(w.t, w.Y, plan.x0, S, R)
    tt = np.linspace(w.t[0], w.t[-1], 400)
    assert np.abs(plan.trajectory.state(tt)[:, :3] - pos(tt)).max() < 1e-8
    assert abs(plan.trajectory.cost - J) / J < 1e-8
    res = np.abs(plan.trajectory.residuals)
    assert res[:, :3].max() < 0.01 and res[:, 3:6].max() < 0.05
    # The trajectory stays where the airframe's centre may go (the plan refuses otherwise).
    _, X = plan.dense(50_000)
    assert plan.field.inflated.is_free(X[:, 0], X[:, 1]).all()


def test_q_nonzero_zoh_converges_from_above():
    t, Y, x0 = random_case(4, n=4)
    S, Q, R = default_weights(1e2, 1e1, 1.0, 0.05, 1.0)
    tr = solve_min_snap(t, Y, x0, S, Q, R)
    gaps, errs = [], []
    for n in (4, 8, 16, 32):
        J, xs = zoh_min_snap(t, Y, x0, S, Q, R, n)
        gaps.append(J - tr.cost)
        errs.append(np.abs(xs[:, :3] - tr.state(t)[:, :3]).max())
    # ZOH snaps are a subset of all inputs: their optimum is never below the true one.
    assert all(g > 0 for g in gaps)
    # ... and converges to it at second order in the step.
    assert all(b < a / 3 for a, b in zip(gaps[:-1], gaps[1:], strict=True))
    assert errs[-1] < 1e-4 and gaps[-1] / tr.cost < 1e-3


def _cost_by_quadrature(t, X, U, t_wp, Y, S, Q, R):
    from scipy.integrate import simpson

    integrand = np.einsum("ki,ij,kj->k", X, Q, X) + np.einsum("ki,ij,kj->k", U, R, U)
    idx = np.searchsorted(t, t_wp)
    res = X[idx, :9] - Y
    return 0.5 * (np.einsum("ki,ij,kj->", res, S, res) + simpson(integrand, x=t))


def test_random_snap_perturbations_raise_cost():
    t_wp, Y, x0 = random_case(5, n=5)
    S, Q, R = default_weights(*DEFAULT_W, 0.0, 1.0)
    tr = solve_min_snap(t_wp, Y, x0, S, Q, R)
    t = np.linspace(t_wp[0], t_wp[-1], 16 * 160 + 1)
    D = tr.derivatives(t)
    J0 = _cost_by_quadrature(t, D[:, :12], D[:, 12:], t_wp, Y, S, Q, R)
    assert abs(J0 - tr.cost) / tr.cost < 1e-6
    rng = np.random.default_rng(7)
    T = t_wp[-1]
    for _ in range(5):
        # A smooth perturbation of the position, zero with 3 derivatives at t0 (x0 fixed).
        c = rng.normal(size=(3, 3))
        s = t / T
        basis = np.stack([s**4, s**5, s**6])  # (3, K)
        d = [basis]
        for _k in range(4):
            d.append(np.gradient(d[-1], t, axis=1, edge_order=2))
        dX = np.hstack([(c @ d[k]).T for k in range(4)])
        dU = (c @ d[4]).T
        eps = 0.05
        Jp = _cost_by_quadrature(t, D[:, :12] + eps * dX, D[:, 12:] + eps * dU, t_wp, Y, S, Q, R)
        Jm = _cost_by_quadrature(t, D[:, :12] - eps * dX, D[:, 12:] - eps * dU, t_wp, Y, S, Q, R)
        assert Jp > J0 and Jm > J0
        # First-order optimality: the cost's slope along the perturbation vanishes.
        assert abs(Jp - Jm) < 1e-3 * (Jp + Jm - 2 * J0)


def test_paper_equations_pass_and_misprints_fail():
    t, Y, x0 = random_case(6, n=4)
    S, Q, R = default_weights(1e3, 1e2, 1.0, 0.0, 1.0)
    J, pos = kkt_min_snap(t, Y, x0, S, R)
    good = sweep_ode(t, Y, x0, S, Q, R)
    assert np.abs(good[:, :3] - pos(t)).max() < 1e-6
    for flags in ((True, False), (False, True)):
        bad = sweep_ode(t, Y, x0, S, Q, R, *flags)
        assert np.abs(bad[:, :3] - pos(t)).max() > 1e-2


def test_continuity_up_to_jerk_and_snap():
    t_wp, Y, x0 = random_case(8)
    tr = solve_min_snap(t_wp, Y, x0, *default_weights(*DEFAULT_W, 0.0, 1.0))
    eps = 1e-7
    left = tr.derivatives(t_wp[1:-1] - eps)
    right = tr.derivatives(t_wp[1:-1] + eps)
    scale = np.abs(left).max(axis=0) + 1.0
    assert np.all(np.abs(left[:, :12] - right[:, :12]) < 1e-5 * scale[:12])
    # The output leaves b''' out, so its costate never jumps: the snap is continuous too.
    assert np.all(np.abs(left[:, 12:] - right[:, 12:]) < 1e-5 * scale[12:])
    # ... while the crackle (snap's derivative) does jump: the check can see a kink.
    d = 1e-3
    crackle_l = (tr.snap(t_wp[1:-1] - d) - tr.snap(t_wp[1:-1] - 2 * d)) / d
    crackle_r = (tr.snap(t_wp[1:-1] + 2 * d) - tr.snap(t_wp[1:-1] + d)) / d
    assert np.abs(crackle_l - crackle_r).max() > 1e-3


def test_drake_source_equals_library_in_a_simulated_diagram():
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    t_wp, Y, x0 = random_case(9)
    tr = solve_min_snap(t_wp, Y, x0, *default_weights(*DEFAULT_W, 0.0, 1.0))
    b = DiagramBuilder()
    src = b.AddSystem(make_reference_source(tr))
    diagram = b.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    sctx = src.GetMyContextFromRoot(ctx)
    for t in np.sort(np.random.default_rng(1).uniform(0, t_wp[-1], 25)):
        sim.AdvanceTo(t)
        y = src.get_output_port().Eval(sctx)
        np.testing.assert_allclose(y, tr.derivatives([t])[0], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize(
    "mutate,msg",
    [
        (lambda t, Y, x0, S, R: (t[::-1].copy(), Y, x0, S, R), "increasing"),
        (lambda t, Y, x0, S, R: (t, Y, x0, S, -R), "positive definite"),
        (lambda t, Y, x0, S, R: (t, Y, x0, S - 2e4 * np.eye(9), R), "positive"),
        (lambda t, Y, x0, S, R: (t, np.where(Y == Y[2, 2], np.nan, Y), x0, S, R), "NaN"),
    ],
)
def test_bad_input(mutate, msg):
    t, Y, x0 = random_case(0)
    S, Q, R = default_weights(*DEFAULT_W, 0.0, 1.0)
    t, Y, x0, S, R = mutate(t, Y, x0, S, R)
    with pytest.raises(ValueError, match=msg):
        solve_min_snap(t, Y, x0, S, Q, R)


def _reference(seed):
    t_wp, Y, x0 = random_case(seed)
    tr = solve_min_snap(t_wp, Y, x0, *default_weights(*DEFAULT_W, 0.0, 1.0))
    return tr, PiecewiseReference.from_trajectory(tr)


def test_piecewise_reference_plays_the_trajectory():
    """Its 15 rows, in numpy and as Drake's polynomials, against the library's state and snap
    (computed by matrix exponentials of the Hamiltonian)."""
    tr, ref = _reference(4)
    pp = ref.to_drake()
    ts = np.sort(np.random.default_rng(2).uniform(0, tr.t_final, 40))
    expect = tr.derivatives(ts)
    np.testing.assert_allclose([ref.values(t) for t in ts], expect, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose([pp.value(t)[:, 0] for t in ts], expect, rtol=1e-9, atol=1e-9)


def test_reference_is_held_beyond_its_ends_as_drake_holds_it():
    """Before the start and past the end: the end values, held, as Drake's
    PiecewisePolynomial (and so the reference source) holds them."""
    tr, ref = _reference(5)
    pp = ref.to_drake()
    for t, held in ((tr.t_final + 2.5, tr.t_final + 9.0), (-1.0, -3.0)):
        np.testing.assert_allclose(ref.values(t), pp.value(held)[:, 0], atol=1e-12)
    np.testing.assert_array_equal(ref.values(tr.t_final + 1.0), ref.values(tr.t_final + 7.0))
