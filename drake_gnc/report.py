"""Figures and the HTML report (the paper's Figs. 9-21 for one flight)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _map_axes(ax, field):
    g = field.grid
    x0, x1, y0, y1 = g.extent
    shade = np.where(g.free, 1.0, 0.0) - 0.25 * (g.free & ~field.inflated.free)
    ax.imshow(
        shade,
        origin="lower",
        extent=(x0, x1, y0, y1),
        cmap="gray",
        vmin=0,
        vmax=1,
        interpolation="nearest",
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")


def plot_plan(plan, out_png):
    """Fig. 9: the coverage path and way-points over the map (inflation in grey)."""
    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    _map_axes(ax, plan.field)
    v = plan.path.vertices
    for (a, b), kind in zip(zip(v[:-1], v[1:], strict=True), plan.path.kinds, strict=True):
        ax.plot([a[0], b[0]], [a[1], b[1]], color="black" if kind == "main" else "red", lw=1.2)
    ax.plot(
        plan.samples_X[:, 0], plan.samples_X[:, 1], color="tab:blue", lw=0.8, label="trajectory"
    )
    w = plan.waypoints
    ax.scatter(
        w.position[~w.corner, 0],
        w.position[~w.corner, 1],
        s=10,
        c="tab:green",
        label="way-points",
        zorder=3,
    )
    ax.scatter(
        w.position[w.corner, 0],
        w.position[w.corner, 1],
        s=18,
        c="tab:orange",
        marker="s",
        label="corners",
        zorder=3,
    )
    sp = plan.pointing_target()
    ax.scatter([sp[0]], [sp[1]], marker="*", s=120, c="magenta", label="pointing target")
    p = plan.path
    ax.set_title(
        f"ISOA coverage: {p.n_main_segments} main segments at {p.theta_deg:.1f} deg, "
        f"{p.length_m:.1f} m, coverage {100 * p.coverage_fraction:.1f} %"
    )
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)
