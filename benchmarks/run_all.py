"""`make bench`: speed and scale, printed as tables (not timed tests)."""

from __future__ import annotations

import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from matplotlib.path import Path as Polygon

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drake_gnc.coverage import plan_coverage  # noqa: E402
from drake_gnc.riccati import default_weights, solve_min_snap  # noqa: E402
from drake_gnc.terrain import OccupancyGrid  # noqa: E402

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
    print("\nISOA coverage planner (0.1 m cells)")
    print(
        f"{'field':>14} {'cells':>12} {'time s':>8} {'peak MB':>8} {'us/cell':>8} "
        f"{'theta':>7} {'segments':>8} {'coverage':>8}"
    )
    for ha in areas_ha:
        for shape in ("square", "hexagon"):
            grid = field(ha, shape)
            t0 = time.perf_counter()
            path = plan_coverage(grid, grid.inflated(0.3), 2.5)
            dt = time.perf_counter() - t0
            # Memory in a second run: tracemalloc's bookkeeping would distort the time.
            tracemalloc.start()
            plan_coverage(grid, grid.inflated(0.3), 2.5)
            peak = tracemalloc.get_traced_memory()[1] / 1e6
            tracemalloc.stop()
            n = grid.free.size
            print(
                f"{f'{ha} ha {shape}':>14} {n:>12,d} {dt:>8.2f} {peak:>8.0f} "
                f"{1e6 * dt / n:>8.3f} {path.theta_deg:>7.2f} {path.n_main_segments:>8d} "
                f"{path.coverage_fraction:>8.3f}",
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


if __name__ == "__main__":
    which = sys.argv[1:] or ["riccati", "coverage"]
    if "riccati" in which:
        bench_riccati()
    if "coverage" in which:
        bench_coverage()
