"""`make bench`: speed and scale, printed as tables (not timed tests)."""

from __future__ import annotations

import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from matplotlib.path import Path as Polygon

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drake_gnc.outputs.metrics import outcome_metrics  # noqa: E402
from drake_gnc.planning.isoa import plan_coverage  # noqa: E402
from drake_gnc.planning.riccati import default_weights, solve_min_snap  # noqa: E402
from drake_gnc.world.clearance import Clearance  # noqa: E402
from drake_gnc.world.grid import OccupancyGrid  # noqa: E402

RES = 0.1
AREAS_HA = (1, 10, 100)


def field(area_ha, shape):
    """A vineyard of `area_ha` (square or hexagon), rows 2.5 m apart at 15 deg."""
    side = np.sqrt(area_ha * 1e4)
    if shape == "square":
        poly = np.array([[0, 0], [side, 0], [side, side], [0, side]])
    else:
        r = side / np.sqrt(3 * np.sqrt(3) / 2)
        a = np.radians(np.arange(6) * 60.0 + 10.0)
        poly = np.column_stack([r * np.cos(a), r * np.sin(a)])
        poly -= poly.min(axis=0)
    lo, hi = poly.min(axis=0) - 1, poly.max(axis=0) + 1
    w, h = (np.ceil((hi - lo) / RES)).astype(int)
    free = np.zeros((h, w), bool)
    t = np.radians(15.0)
    path = Polygon(poly)
    c = poly.mean(axis=0)
    rows_in = Polygon(c + (poly - c) * (1 - 8.0 / side))  # a headland of a few metres
    for i0 in range(0, h, 512):  # in bands, to keep the generator's memory small
        ii = np.arange(i0, min(i0 + 512, h))
        jj, iig = np.meshgrid(np.arange(w), ii)
        x, y = lo[0] + (jj + 0.5) * RES, lo[1] + (iig + 0.5) * RES
        pts = np.column_stack([x.ravel(), y.ravel()])
        inside = path.contains_points(pts).reshape(x.shape)
        deep = rows_in.contains_points(pts).reshape(x.shape)
        s = -np.sin(t) * x + np.cos(t) * y
        row = np.abs(np.mod(s, 2.5) - 1.25) >= 0.95  # canopy 0.6 m centred on s = 2.5 k
        free[ii] = inside & ~(row & deep)
    return OccupancyGrid(free, RES, lo)


def bench_coverage(areas_ha=AREAS_HA):
    print("\nISOA coverage planner (0.1 m cells, the clearance's distance transform included)")
    print(
        f"{'field':>14} {'cells':>12} {'time s':>8} {'peak MB':>8} {'us/cell':>8} "
        f"{'theta':>7} {'segments':>8} {'coverage':>8} {'corridors':>9}"
    )
    for ha in areas_ha:
        for shape in ("square", "hexagon"):
            grid = field(ha, shape)
            t0 = time.perf_counter()
            path = plan_coverage(grid, Clearance(grid), 2.5, 0.3)
            dt = time.perf_counter() - t0
            # Memory in a second run: tracemalloc's bookkeeping would distort the time.
            tracemalloc.start()
            plan_coverage(grid, Clearance(grid), 2.5, 0.3)
            peak = tracemalloc.get_traced_memory()[1] / 1e6
            tracemalloc.stop()
            n = grid.free.size
            print(
                f"{f'{ha} ha {shape}':>14} {n:>12,d} {dt:>8.2f} {peak:>8.0f} "
                f"{1e6 * dt / n:>8.3f} {path.theta_deg:>7.2f} {path.n_main_segments:>8d} "
                f"{path.coverage_fraction:>8.3f} {path.corridor_coverage_fraction:>9.3f}",
                flush=True,
            )


def bench_riccati():
    print("\nRiccati min-snap generator (exact per interval)")
    print(f"{'way-points':>10} {'solve s':>9} {'us/way-point':>13}")
    rng = np.random.default_rng(0)
    S, Q, R = default_weights(1e4, 1e3, 10.0, 0.0, 1.0)
    for n in (30, 300, 3000):
        t = np.arange(n) * 4.0
        Y = np.zeros((n, 9))
        Y[:, :3] = np.cumsum(rng.normal(0, 2, (n, 3)), axis=0)
        x0 = np.zeros(12)
        x0[:3] = Y[0, :3]
        best = min(
            _timed(lambda t=t, Y=Y, x0=x0: solve_min_snap(t, Y, x0, S, Q, R)) for _ in range(3)
        )
        print(f"{n:>10d} {best:>9.3f} {1e6 * best / n:>13.1f}")


def _timed(f):
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


def bench_flight():
    """The 120 s flight of flat_rectangle (both designs) beside Drake's C++ quadrotor with its
    LQR controller over the same span and step; the replay's size and the report's time."""
    import tempfile

    from pydrake.examples import QuadrotorPlant, StabilizingLQRController
    from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
    from pydrake.systems.framework import DiagramBuilder

    from drake_gnc.config import load_mission
    from drake_gnc.outputs.flight_folder import fly
    from drake_gnc.planning.plan import plan_mission
    from drake_gnc.sim.diagram import build_closed_loop
    from drake_gnc.sim.flight import simulate

    mission = ROOT / "maps" / "flat_rectangle" / "mission.yaml"
    plan = plan_mission(load_mission(mission))
    T = plan.trajectory.t_final
    b = DiagramBuilder()
    quad = b.AddSystem(QuadrotorPlant())
    lqr = b.AddSystem(StabilizingLQRController(quad, [0.0, 0.0, 1.0]))
    b.Connect(quad.get_output_port(0), lqr.get_input_port(0))
    b.Connect(lqr.get_output_port(0), quad.get_input_port(0))
    d = b.Build()

    def reference():
        sim = Simulator(d)
        ResetIntegratorFromFlags(sim, "runge_kutta2", 0.002)
        sim.get_mutable_integrator().set_fixed_step_mode(True)
        sim.get_mutable_context().SetContinuousState(np.r_[0.5, -0.5, 1.5, np.zeros(9)])
        sim.Initialize()
        t0 = time.perf_counter()
        sim.AdvanceTo(T)
        return time.perf_counter() - t0

    loops = {f: build_closed_loop(plan, use_filter=f) for f in (True, False)}
    for lp in loops.values():
        simulate(lp, seed=0, t_final=0.1)  # numba's compiled code loaded
    best = {"ref": np.inf, True: np.inf, False: np.inf}
    for _ in range(3):  # interleaved: this machine's speed drifts
        for f, lp in loops.items():
            best[f] = min(best[f], simulate(lp, seed=0)[1])
        best["ref"] = min(best["ref"], reference())
    print(f"\nClosed-loop flight, flat_rectangle, {T:.0f} s simulated, RK2 at 2 ms (best of 3,")
    print("interleaved)")
    print(f"{'system':>44} {'wall s':>8} {'RTF':>8} {'x C++':>7}")
    for key, name in (
        (True, "drake_gnc, Mahony filter (default)"),
        (False, "drake_gnc, raw vectors"),
        ("ref", "Drake C++ QuadrotorPlant + StabilizingLQR"),
    ):
        w = best[key]
        print(f"{name:>44} {w:>8.2f} {T / w:>8.1f} {w / best['ref']:>7.1f}", flush=True)
    bench_tick_budget(plan)
    with tempfile.TemporaryDirectory() as tmp:
        res = fly(mission, Path(tmp) / "out")
        m = res.metrics
        print(
            f"fly: RTF {m['realtime_factor']:.1f}, replay.html {res.replay_bytes / 1e6:.2f} MB, "
            f"report + replay + diagram built in {res.report_time_s:.2f} s"
        )


def bench_tick_budget(plan, T=30.0):
    """Where a control tick's time goes in the default flight: the Python of the controller's
    and the IMU's events (timed around their callbacks, in a fresh diagram), the compiled
    controller math alone (on the inputs of the flight's last tick), and the rest: Drake's C++
    (two RK2 stages of the plant, the events, the caches, the logger)."""
    from drake_gnc.sim.diagram import build_closed_loop
    from drake_gnc.sim.flight import Flight
    from drake_gnc.systems import controller, sensors

    spent = {"controller": 0.0, "imu": 0.0}
    originals = (controller.GeometricController._update, sensors.Imu._sample)

    def timed(key, f):
        def wrapper(self, context, state):
            t0 = time.perf_counter()
            f(self, context, state)
            spent[key] += time.perf_counter() - t0

        return wrapper

    controller.GeometricController._update = timed("controller", originals[0])
    sensors.Imu._sample = timed("imu", originals[1])
    try:
        loop = build_closed_loop(plan)
        Flight(loop).run(0.1)
        spent.update(controller=0.0, imu=0.0)
        flight = Flight(loop)
        wall = flight.run(T)[1]
    finally:
        controller.GeometricController._update, sensors.Imu._sample = originals
    ticks = T / loop.period
    law = loop.controller
    ctx = law.GetMyContextFromRoot(flight.context)
    args = (
        law._gains,
        ctx.get_discrete_state(0).get_value().copy(),
        law.GetInputPort("imu").Eval(ctx),
        law.GetInputPort("position_velocity").Eval(ctx),
        law.GetInputPort("reference").Eval(ctx),
        T,
        loop.period,
    )
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):  # the system's call: the state (a copy here) updated in place
        controller.controller_update(*args)
    math_us = (time.perf_counter() - t0) / n * 1e6
    us = {k: v / ticks * 1e6 for k, v in spent.items()}
    total = wall / ticks * 1e6
    print(f"\nOne control tick of the default flight ({T:.0f} s, {total:.1f} us a tick)")
    print(f"{'part':>52} {'us':>6}")
    rows = (
        ("controller: compiled math and its dispatch", math_us),
        ("controller: Python (ports, state, call)", us["controller"] - math_us),
        ("IMU: Python and compiled math", us["imu"]),
        ("Drake C++: plant (2 RK2 stages), events, logging", total - us["controller"] - us["imu"]),
    )
    for name, v in rows:
        print(f"{name:>52} {v:>6.1f}")


def bench_attitude_sweep(n=50):
    from drake_gnc.config import load_mission
    from drake_gnc.planning.plan import plan_mission
    from drake_gnc.sim.stability import attitude_sweep, random_axes

    plan = plan_mission(load_mission(ROOT / "maps" / "flat_rectangle" / "mission.yaml"))
    print(f"\nTheorem 1: {n} random axes, 170 deg initial attitude error, hover")
    print(f"{'loop':>16} {'design':>10} {'converged':>10} {'worst end error deg':>20}")
    for attitude_only in (True, False):
        for use_filter in (False, True):
            cases = attitude_sweep(plan, random_axes(n), 170.0, attitude_only, use_filter)
            ok = sum(c.converged for c in cases)
            worst = max(c.final_attitude_error_deg for c in cases)
            loop = "attitude alone" if attitude_only else "full loop"
            design = "filtered" if use_filter else "raw"
            print(f"{loop:>16} {design:>10} {f'{ok}/{n}':>10} {worst:>20.4f}", flush=True)
    print(f"\nRecovery with the ground (full loop, filtered, real rotors, {n // 5} axes)")
    print(f"{'height AGL m':>13} {'upset deg':>10} {'recovered':>10} {'crashed':>8} {'loss m':>7}")
    for h in (2.0, 5.0, 10.0):
        for angle in (90.0, 170.0):
            cases = attitude_sweep(plan, random_axes(n // 5, 1), angle, False, height_agl_m=h)
            ok = sum(c.converged for c in cases)
            crashed = sum("ground" in c.note for c in cases)
            loss = np.nanmax([c.height_loss_m for c in cases] + [0.0])
            k = len(cases)
            print(f"{h:>13.0f} {angle:>10.0f} {f'{ok}/{k}':>10} {f'{crashed}/{k}':>8} {loss:>7.2f}")


def bench_replanner():
    """The three-cylinder flight's real-time factor beside the same field without obstacles,
    and the Python time of the re-planner's updates (one per range sample, 50 Hz) by kind."""
    import shutil
    import tempfile

    from drake_gnc.config import load_mission
    from drake_gnc.planning.plan import plan_mission
    from drake_gnc.sim.diagram import build_closed_loop
    from drake_gnc.sim.flight import simulate
    from drake_gnc.sim.verdict import FlightChecks, surroundings
    from drake_gnc.systems import replanner as rp

    mission = ROOT / "maps" / "flat_rectangle" / "mission.yaml"
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "sc"
        shutil.copytree(mission.parent, d)
        (d / "mission.yaml").write_text(
            (d / "mission.yaml").read_text()
            + "obstacles:\n"
            + "  - {x: 8.0, y: 1.25, radius: 0.2, height: 1.5}\n"
            + "  - {x: 12.0, y: 4.55, radius: 0.1, height: 4.0}\n"
            + "  - {x: 17.0, y: 6.25, radius: 0.2, height: 1.0}\n"
        )
        plan = plan_mission(load_mission(d / "mission.yaml"))
    updates = []  # (mode before, mode after, seconds)
    step = rp.step

    def timed_step(setup, state, ranges, t):
        t0 = time.perf_counter()
        new = step(setup, state, ranges, t)
        updates.append((state.mode, new.mode, time.perf_counter() - t0))
        return new

    loop = build_closed_loop(plan)
    bare_plan = plan_mission(load_mission(mission))
    bare = build_closed_loop(bare_plan)
    print("\nRe-planner, flat_rectangle with three cylinders (best of 2, runs alternated)")
    print(f"{'flight':>28} {'simulated s':>12} {'wall s':>8} {'RTF':>6}")
    best = {}
    for _ in range(3):
        for name, lp, p in (
            ("no obstacles", bare, bare_plan),
            ("three cylinders", loop, plan),
        ):
            updates.clear()
            checks = FlightChecks.for_flight(p, lp.mixer, surroundings(p))
            rp.step = timed_step
            try:
                log, wall = simulate(lp, seed=0, checks=checks)
            finally:
                rp.step = step
            if wall / log["t"][-1] < best.get(name, (np.inf,))[0]:
                best[name] = (wall / log["t"][-1], log["t"][-1], list(updates))
    for name, (per_s, T, _) in best.items():
        print(f"{name:>28} {T:>12.1f} {per_s * T:>8.2f} {1 / per_s:>6.1f}")
    ratio = best["no obstacles"][0] / best["three cylinders"][0]
    print(f"{'three cylinders / none':>28} {'':>12} {'':>8} {ratio:>6.2f}")
    ups = best["three cylinders"][2]
    M = rp.Mode
    kinds = {
        "watching (idle, resumed)": lambda b, a: b in (M.IDLE, M.RESUMED) and a == b,
        "episode start": lambda b, a: b != M.AVOIDING and a == M.AVOIDING,
        "avoiding": lambda b, a: b == a == M.AVOIDING,
        "merging": lambda b, a: b == M.MERGING and a == M.MERGING,
        "merge starts": lambda b, a: b == M.AVOIDING and a == M.MERGING,
        "hand-back": lambda b, a: b == M.MERGING and a == M.RESUMED,
    }
    print(f"{'update (step)':>28} {'count':>6} {'median us':>10} {'99 % us':>8} {'max us':>8}")
    for name, match in kinds.items():
        us = np.array([dt for b, a, dt in ups if match(b, a)]) * 1e6
        if len(us):
            q50, q99 = np.percentile(us, [50, 99])
            print(f"{name:>28} {len(us):>6} {q50:>10.1f} {q99:>8.1f} {us.max():>8.1f}")
    us = np.array([dt for _, _, dt in ups]) * 1e6
    print(
        f"{'all':>28} {len(us):>6} {np.median(us):>10.1f} {np.percentile(us, 99):>8.1f} "
        f"{us.max():>8.1f}"
    )


def bench_detour(posts=60):
    """One re-plan of the search (replanner.detour: search) on maps/hectare_sorties (a
    hectare, 0.05 m cells): a 3 m post dropped on the coverage path at random, too tall to
    fly over, and the search from the carrot's place before it to the path beyond (the
    connectivity, the A*, the shortening), timed as the re-planner runs it, by kind of
    route; the search grid's build once per diagram."""
    import dataclasses as dc

    from drake_gnc.config import load_mission
    from drake_gnc.planning import replanner as rp
    from drake_gnc.planning.plan import plan_mission
    from drake_gnc.world.obstacles import Obstacle

    mission = load_mission(ROOT / "maps" / "hectare_sorties" / "mission.yaml")
    plan = plan_mission(mission)
    w = plan.waypoints
    barrier = plan.field.inflation_m + mission.replanner.clearance_m
    t0 = time.perf_counter()
    setup = rp.ReplannerSetup.build(
        plan.field, plan.trajectory, w.t[w.corner.astype(bool)], mission.altitude_agl_m,
        barrier, mission.replanner, 0.02,
    )  # fmt: skip
    build_s = time.perf_counter() - t0
    ts, P, _ = setup.ahead
    rng = np.random.default_rng(0)
    airborne = np.flatnonzero(np.abs(P[:, 2] - P[:, 2].max()) < 1.0)
    times = {"round or back": [], "blocked": []}
    lengths = []
    for k in rng.choice(airborne[200:-200], posts, replace=False):
        post = Obstacle(float(P[k, 0]), float(P[k, 1]), 0.25, 3.0)
        # The vehicle on the path 2.5 m before it, as the range sensor first sees it.
        j = k - int(2.5 / (mission.cruise_speed_m_s * rp._AHEAD_DT_S))
        s = dc.replace(
            rp.PlannerState(), mode=rp.Mode.AVOIDING, obstacles=(post,), obstacle=0,
            carrot_end=tuple(P[j].tolist()), carrot_t_s=float(ts[j]), from_t_s=float(ts[j]),
            target_time_s=float(setup.corner_times[min(np.searchsorted(setup.corner_times, ts[j]),
                                                       len(setup.corner_times) - 1)]),
        )  # fmt: skip
        rp._search(setup, s, 0.0, "bench")  # the first call compiles
        t1 = time.perf_counter()
        new = rp._search(setup, s, 0.0, "bench")
        dt = time.perf_counter() - t1
        times["blocked" if new.mode == rp.Mode.BLOCKED else "round or back"].append(dt)
        if new.mode != rp.Mode.BLOCKED:
            pts = [new.carrot_end, new.target, *(g[:3] for g in new.goals)]
            lengths.append(float(np.linalg.norm(np.diff(np.array(pts), axis=0), axis=1).sum()))
    print(f"\nDetour search, maps/hectare_sorties (1 ha, 0.05 m cells), {posts} posts on the path")
    print(f"{'search grid build (once a diagram)':>36} {build_s * 1e3:>9.1f} ms")
    print(f"{'re-plan':>36} {'count':>6} {'median ms':>10} {'99 % ms':>8} {'max ms':>8}")
    for name, dts in times.items():
        if dts:
            ms = np.array(dts) * 1e3
            print(f"{name:>36} {len(ms):>6} {np.median(ms):>10.1f} {np.percentile(ms, 99):>8.1f}"
                  f" {ms.max():>8.1f}")  # fmt: skip
    if lengths:
        print(
            f"{'route length m (median, max)':>36} {np.median(lengths):>10.1f} {max(lengths):>8.1f}"
        )


def bench_campaign(runs=16):
    """Flights per minute of a seeds-only campaign of flat_rectangle on 1 and 2 workers."""
    import tempfile

    from drake_gnc.campaign.runner import run_campaign

    print(f"\nCampaign: {runs} full flat_rectangle flights over noise seeds, LocalCluster")
    print(
        f"{'workers':>8} {'flying s':>9} {'flights/min':>12} {'per core-hour':>14} {'speed-up':>9}"
    )
    base = None
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "c.yaml"
        spec.write_text(
            f"mission: {ROOT / 'maps/flat_rectangle/mission.yaml'}\nruns: {runs}\nseed: 0\n"
            "vary:\n  seed: {uniform_int: [0, 1000000]}\n"
        )
        for workers in (1, 2):
            s = run_campaign(spec, Path(tmp) / f"out{workers}", workers=workers)
            rate = s["flights_per_minute"]
            base = base or rate
            print(
                f"{workers:>8} {s['flying_wall_s']:>9.1f} {rate:>12.2f} "
                f"{s['flights_per_core_hour']:>14.0f} {rate / base:>9.2f}"
            )


def _realistic(field_name, wind_m_s, k_i=40.0, **sensors):
    """A shipped field with issue 13's realistic world: RTK GNSS (2 cm, 10 Hz, 50 ms), the
    realistic IMU, motor lag 30 ms, the controller's mass 10 % off, and a mean wind of
    `wind_m_s` across the rows with 1 m/s Dryden gusts (none when 0)."""
    from drake_gnc.config import parse_mission, read_yaml
    from drake_gnc.planning.plan import plan_mission

    path = ROOT / "maps" / field_name / "mission.yaml"
    data = read_yaml(path)
    data["sensors"] = {"model": "realistic", **sensors}
    data["vehicle"] = {"motor_time_constant": 0.03, "mass_error": 0.1}
    data["controller"] = {"k_i": k_i}
    plan = plan_mission(parse_mission(data, path))
    if wind_m_s > 0.0:
        across = plan.path.theta_rad + np.pi / 2  # perpendicular to the main lines
        data["wind"] = {
            "mean": [wind_m_s * np.cos(across), wind_m_s * np.sin(across), 0.0],
            "gust_std": 1.0,
        }
        plan = plan_mission(parse_mission(data, path))
    return plan


def bench_realistic():
    """Issue 13's figures: the realistic world on both shipped fields, with and without wind
    (the max tracking error after 5 s against the true and the estimated position), the
    paper's model with the estimator's attitude, the real-time factors, and the 170 deg
    sweep with real rotors in the realistic model."""
    import dataclasses

    from drake_gnc.config import load_mission
    from drake_gnc.planning.plan import plan_mission
    from drake_gnc.sim.mission import simulate_mission
    from drake_gnc.sim.stability import attitude_sweep, random_axes

    print("\nRealistic world: RTK GNSS, IMU, EKF, 30 ms motor lag, mass 10 % off (one seed)")
    print(
        f"{'field':>15} {'wind':>10} {'k_i':>4} {'done':>5} {'true mm':>8} {'est. mm':>8} "
        f"{'nav mm':>7} {'clear m':>8} {'exc. m':>7} {'RTF':>6}"
    )
    for name in ("flat_rectangle", "tilted_hexagon"):
        for wind, k_i in ((5.0, 40.0), (5.0, 0.0), (0.0, 40.0)):
            o = simulate_mission(_realistic(name, wind, k_i).mission)
            m = outcome_metrics(o)
            label = "5 + gusts" if wind else "none"
            print(
                f"{name:>15} {label:>10} {k_i:>4.0f} {str(m['mission_completed']):>5} "
                f"{1e3 * m['max_position_error_m']:>8.1f} "
                f"{1e3 * m['max_estimated_position_error_m']:>8.1f} "
                f"{1e3 * m['max_estimation_error_m']:>7.1f} "
                f"{m['min_airframe_clearance_m']:>8.3f} {m['max_corridor_excursion_m']:>7.3f} "
                f"{m['realtime_factor']:>6.1f}",
                flush=True,
            )
    paper = load_mission(ROOT / "maps" / "flat_rectangle" / "mission.yaml")
    print("\nThe paper's model on flat_rectangle: attitude from the Mahony filter or the EKF")
    print(f"{'attitude':>10} {'max mm':>8} {'RMS mm':>8} {'RTF':>6}")
    for filt in ("mahony", "ekf"):
        m = dataclasses.replace(
            paper, controller=dataclasses.replace(paper.controller, attitude_filter=filt)
        )
        r = outcome_metrics(simulate_mission(m))
        print(
            f"{filt:>10} {1e3 * r['max_position_error_m']:>8.3f} "
            f"{1e3 * r['rms_position_error_m']:>8.3f} {r['realtime_factor']:>6.1f}",
            flush=True,
        )
    print("\nReal-time factor, flat_rectangle, no wind (best of 3, interleaved)")
    best = {"paper": 0.0, "realistic": 0.0}
    plans = {
        "paper": plan_mission(paper),
        "realistic": plan_mission(
            dataclasses.replace(
                paper,
                sensors=dataclasses.replace(paper.sensors, model="realistic"),
                controller=dataclasses.replace(paper.controller, attitude_filter="ekf"),
            )
        ),  # fmt: skip
    }
    for _ in range(3):
        for key, plan in plans.items():
            best[key] = max(
                best[key], outcome_metrics(simulate_mission(plan.mission, plan))["realtime_factor"]
            )
    print(f"{'paper':>10} {best['paper']:>6.1f}\n{'realistic':>10} {best['realistic']:>6.1f}")
    print(f"{'ratio':>10} {best['realistic'] / best['paper']:>6.2f}")
    n = 20
    plan = _realistic("flat_rectangle", 0.0)
    print(f"\n170 deg upsets about {n} random axes, realistic model, real rotors (30 ms lag)")
    print(f"{'loop':>16} {'converged':>10} {'worst end error deg':>20}")
    for attitude_only in (True, False):
        cases = attitude_sweep(plan, random_axes(n), 170.0, attitude_only)
        ok = sum(c.converged for c in cases)
        worst = np.nanmax([c.final_attitude_error_deg for c in cases])
        loop = "attitude alone" if attitude_only else "full loop"
        print(f"{loop:>16} {f'{ok}/{n}':>10} {worst:>20.3f}", flush=True)


def _command(*args):
    """Run `python -m drake_gnc ARGS` as a user would: (wall s, peak resident MB, exit code).
    The peak is the child's own VmHWM, read while it runs (its rusage would count this
    process's memory, which the child's high-water mark inherits across fork and exec)."""
    import subprocess

    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "drake_gnc", *map(str, args)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    peak_kb = 0
    status = Path(f"/proc/{p.pid}/status")
    while p.poll() is None:
        time.sleep(0.05)  # first: before its exec the child is still a copy of this process
        try:
            for line in status.read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak_kb = max(peak_kb, int(line.split()[1]))
        except OSError:
            pass
    return time.perf_counter() - t0, peak_kb / 1024.0, p.returncode


def _folder_mb(folder, names=None):
    files = [f for f in Path(folder).iterdir() if names is None or f.name in names]
    return sum(f.stat().st_size for f in files) / 1e6


def bench_scale():
    """Whole commands at real size: `plan` of a 10 ha block (330 m x 303 m) at 0.1 and 0.05 m
    cells, and of the same block with the tight rows of maps/tight_rows (2.2 m apart, 1.7 m
    corridors) at 0.1 m, with the share of their corridors the plan covers; `fly` of the
    shipped hectare in sorties (maps/hectare_sorties). Targets (issue 25): 10 s at 0.1 m,
    25 s at 0.05 m, 2 GB, the corridors covered."""
    import json
    import tempfile

    sys.path.insert(0, str(ROOT / "maps"))
    import make_maps

    print("\nWhole commands at real size (wall, peak resident memory, what they write)")
    print(f"{'command':>38} {'wall s':>8} {'peak MB':>8} {'output MB':>10} {'exit':>5} "
          f"{'corridors':>10} {'covered':>8}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        cases = (
            ("plan 10 ha, 0.1 m cells", 0.1, 2.5, 0.6, ""),
            ("plan 10 ha, 0.05 m cells", 0.05, 2.5, 0.6, ""),
            ("plan 10 ha, 1.7 m corridors", 0.1, 2.2, 0.5, ""),
            ("plan 10 ha, 30-min sorties", 0.1, 2.5, 0.6, "endurance: 1800\n"),
        )
        for label, res, spacing, canopy, extra in cases:
            rows = np.arange(spacing, 303.0 - spacing, spacing)
            make_maps.write_scenario("ten_ha", [(0, 0), (330, 0), (330, 303), (0, 303)], 0.0,
                                     rows, 6.0, (0.01, 0.0, 0.0), root=tmp, res=res,
                                     canopy=canopy, swath_width=spacing, extra=extra)  # fmt: skip
            mission = Path(tmp) / "ten_ha" / "mission.yaml"
            out = Path(tmp) / "out"
            wall, peak, code = _command("plan", mission, "--out", out)
            plan = json.loads((out / "plan.json").read_text()) if code == 0 else {}
            table = plan.get("corridors", [])
            print(f"{label:>38} {wall:>8.1f} {peak:>8.0f} {_folder_mb(out):>10.1f} {code:>5} "
                  f"{len(table):>10d} {plan.get('corridor_coverage_fraction', 0.0):>8.3f}",
                  flush=True)  # fmt: skip
        out = Path(tmp) / "hectare"
        wall, peak, code = _command(
            "fly", ROOT / "maps" / "hectare_sorties" / "mission.yaml", "--out", out
        )
        print(f"{'fly hectare_sorties':>38} {wall:>8.1f} {peak:>8.0f} {_folder_mb(out):>10.1f} "
              f"{code:>5}")  # fmt: skip
        for name in ("log.npz", "replay.html", "report.html"):
            print(f"{'  ' + name:>38} {'':>8} {'':>8} {_folder_mb(out, [name]):>10.1f}")


if __name__ == "__main__":
    which = sys.argv[1:] or [
        "riccati", "coverage", "scale", "flight", "replanner", "detour", "sweep", "realistic",
        "campaign",
    ]  # fmt: skip
    if "riccati" in which:
        bench_riccati()
    if "coverage" in which:
        bench_coverage()
    if "scale" in which:
        bench_scale()
    if "flight" in which:
        bench_flight()
    if "replanner" in which:
        bench_replanner()
    if "detour" in which:
        bench_detour()
    if "sweep" in which:
        bench_attitude_sweep()
    if "realistic" in which:
        bench_realistic()
    if "campaign" in which:
        bench_campaign()
