"""Figures and the HTML report (the paper's Figs. 9-21 for one flight)."""

from __future__ import annotations

import base64
import html
import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from drake_gnc.sim import flight_log  # noqa: E402
from drake_gnc.sim.flight_log import blocks, length, sortie_rows, take  # noqa: E402
from drake_gnc.sim.verdict import TRANSIENT_S, evidence  # noqa: E402

_MAP_PIXELS = 1200  # the map drawn at most this many pixels a side (a figure shows fewer)


def map_axes(ax, field):
    """The field's map on `ax` (local frame, m): free space white, the rows black, the strip
    the airframe's centre may not take grey."""
    g = field.grid
    x0, x1, y0, y1 = g.extent
    f = max(1, -(-max(g.shape) // _MAP_PIXELS))
    # Block means of f x f cells: a row narrower than a block stays visible, in grey.
    h, w = (np.array(g.shape) // f) * f
    free = g.free[:h, :w].reshape(h // f, f, w // f, f).mean(axis=(1, 3))
    roomy = field.inflated.free[:h, :w].reshape(h // f, f, w // f, f).mean(axis=(1, 3))
    shade = free - 0.25 * (free - roomy)
    x1, y1 = x0 + w * g.resolution, y0 + h * g.resolution
    ax.imshow(
        shade,
        origin="lower",
        extent=(x0, x1, y0, y1),
        cmap="gray",
        vmin=0,
        vmax=1,
        interpolation="nearest" if f == 1 else "antialiased",
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")


def _tick_label(v, step):
    return f"{v:.{max(0, -int(np.floor(np.log10(step))))}f}"


def _georeferenced_axes(ax, field):
    """Label a map plot drawn in the local frame with the map frame's coordinates (the CRS's
    easting and northing), and add a scale bar and a north arrow (true north: the CRS's
    grid north turned by its meridian convergence)."""
    from matplotlib.ticker import MaxNLocator
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    geo = field.georef
    for axis, o, lim in (
        (ax.xaxis, field.frame_origin[0], ax.get_xlim()),
        (ax.yaxis, field.frame_origin[1], ax.get_ylim()),
    ):
        ticks = MaxNLocator(5).tick_values(lim[0] + o, lim[1] + o)
        ticks = ticks[(ticks >= lim[0] + o) & (ticks <= lim[1] + o)]
        step = ticks[1] - ticks[0] if len(ticks) > 1 else 1.0
        axis.set_ticks(ticks - o, labels=[_tick_label(v, step) for v in ticks])
    if field.georef.crs.to_epsg() is not None:
        ax.set_xlabel(f"easting (m, {geo.name})")
        ax.set_ylabel(f"northing (m, {geo.name})")
    else:
        lon, lat, _ = geo.to_lon_lat_alt([[0.0, 0.0, 0.0]])[0]
        ax.set_xlabel(f"east (m) of {lat:.6f} N, {lon:.6f} E")
        ax.set_ylabel("north (m)")
    width = ax.get_xlim()[1] - ax.get_xlim()[0]
    bar = 10.0 ** np.floor(np.log10(width / 4))
    bar *= 5 if 5 * bar <= width / 4 else 2 if 2 * bar <= width / 4 else 1
    ax.add_artist(
        AnchoredSizeBar(ax.transData, bar, f"{bar:g} m", "lower left", frameon=True, pad=0.4)
    )
    x0, x1, y0, y1 = field.grid.extent
    a = np.radians(
        geo.north_deg(
            0.5 * (x0 + x1) + field.frame_origin[0], 0.5 * (y0 + y1) + field.frame_origin[1]
        )
    )
    tip = (0.06, 0.88)
    arrow = {"xy": tip, "xycoords": "axes fraction", "textcoords": "offset points"}
    ax.annotate(
        "",
        xytext=(22 * np.sin(a), -22 * np.cos(a)),
        **arrow,
        arrowprops={"arrowstyle": "->", "lw": 2.0, "color": "tab:red"},
    )
    ax.annotate(
        "N",
        xytext=(-9 * np.sin(a), 9 * np.cos(a)),
        **arrow,
        ha="center",
        va="center",
        fontsize=8,
        bbox={"boxstyle": "round", "fc": "white", "lw": 0.5},
    )


def plot_plan(plan, out_png):
    """Fig. 9: the coverage path and way-points over the map (inflation in grey)."""
    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    map_axes(ax, plan.field)
    v = plan.path.vertices
    pieces = np.stack([v[:-1], v[1:]], axis=1)
    main = np.array([kind == "main" for kind in plan.path.kinds])
    for mask, colour in ((main, "black"), (~main, "red")):  # one collection each: 10 ha has
        ax.add_collection(LineCollection(pieces[mask], colors=colour, lw=1.2))  # 1e4 pieces
    _, xyz = plan.dense()
    ax.plot(xyz[:, 0], xyz[:, 1], color="tab:blue", lw=0.8, label="trajectory")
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
    if plan.field.georef is not None:
        _georeferenced_axes(ax, plan.field)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def _decimate(log, n=3000):
    """Every step-th row of each time series (a row per sample), read a block at a time."""
    k = length(log)
    rows = np.arange(0, k, max(k // n, 1))
    return {key: take(log, key, rows) for key in log}


def _error_envelope(log, n=4000):
    """(t, max |x - x_ref| per bin) in at most n bins of whole steps, a block of bins at a
    time: peaks survive the decimation (a plain stride would miss a 2 ms spike in an hour's
    flight)."""
    k = length(log)
    step = max(k // n, 1)
    m = k // step * step
    size = step * max(flight_log.BLOCK_ROWS // step, 1)  # whole bins a block
    t, peak = [np.zeros(0)], [np.zeros(0)]
    for a, r in blocks(log, ("t", "position", "reference_position"), size):
        whole = min(len(r["t"]), m - a) // step * step  # the bins inside the first m rows
        err = np.linalg.norm(r["position"][:whole] - r["reference_position"][:whole], axis=1)
        t.append(r["t"][:whole:step].copy())  # a view would keep the block
        peak.append(err.reshape(-1, step).max(axis=1))
    return np.concatenate(t), np.concatenate(peak)


def figure_png(fig):
    """A matplotlib figure as base64 PNG (closed after)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")  # no label clipped at the edges
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _obstacles(ax, plan):
    for ob in plan.obstacles():
        ax.add_patch(plt.Circle((ob.x, ob.y), ob.radius, color="tab:orange", zorder=4))


def _finish(ax, title, labels=("x (m)", "y (m)"), **legend):
    """Axis labels, legend, title: the tail every figure shares."""
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    if len(labels) > 2:
        ax.set_zlabel(labels[2])
    ax.legend(**{"fontsize": 7, **legend})
    ax.set_title(title)


def flight_figures(plan, log):
    """The paper's figures for one flight: [(title, base64 PNG)], Figs. 9-21, and ours."""
    d = _decimate(log)
    planned = plan.dense()[1]
    figs = [
        ("Coverage path over the map (Fig. 9)", _path_figure(plan, d)),
        ("Trajectory in 2D (Fig. 10)", _trajectory_figure(plan, planned)),
        ("Trajectory in 3D (Fig. 11)", _trajectory_3d_figure(plan, d, planned)),
        *_measured_figures(d),
        ("Tracking (Figs. 14-15)", _tracking_figure(d)),
        ("Pointing and thrust directions (Figs. 16-18)", _directions_figure(d)),
    ]
    if "replanner_active" in log and any(
        r["replanner_active"].any() for _, r in blocks(log, ("replanner_active",))
    ):
        figs.append(("Re-planning (Fig. 19)", _replanning_figure(plan, d, planned)))
    if "wind_velocity" in d:
        figs.append(("Wind and drag", _air_figure(d)))
    figs.append(("Rotor thrusts against their limits", _rotor_figure(plan, d)))
    if "estimated_position" in d:
        figs.extend(_navigation_figures(d))
    figs.append(("Position error (Figs. 20-21)", _error_figure(plan, log)))
    return figs


def _path_figure(plan, d):
    fig, ax = plt.subplots(figsize=(8, 6), dpi=90)
    map_axes(ax, plan.field)
    v = plan.path.vertices
    ax.plot(v[:, 0], v[:, 1], color="black", lw=1.0, label="ISOA path")
    w = plan.waypoints.position
    ax.scatter(w[:, 0], w[:, 1], s=10, c="tab:green", zorder=3, label="way-points")
    ax.plot(d["position"][:, 0], d["position"][:, 1], color="tab:red", lw=0.8, label="flown")
    _obstacles(ax, plan)
    _finish(ax, "Fig. 9: coverage path over the map, and the flown path", loc="upper right")
    if plan.field.georef is not None:
        _georeferenced_axes(ax, plan.field)
    return figure_png(fig)


def _trajectory_figure(plan, planned):
    w = plan.waypoints.position
    fig, ax = plt.subplots(figsize=(8, 5), dpi=90)
    ax.plot(planned[:, 0], planned[:, 1], color="tab:blue", label="trajectory")
    ax.scatter(w[:, 0], w[:, 1], s=12, c="tab:green", zorder=3, label="way-points")
    ax.set_aspect("equal")
    _finish(ax, "Fig. 10: Riccati minimum-snap trajectory through the way-points")
    return figure_png(fig)


def _trajectory_3d_figure(plan, d, planned):
    fig = plt.figure(figsize=(8, 6), dpi=90)
    ax = fig.add_subplot(projection="3d")
    ax.plot(*planned.T, color="tab:blue", lw=1, label="trajectory")
    ax.plot(*d["position"].T, color="tab:red", lw=0.6, label="flown")
    ax.scatter(*plan.waypoints.position.T, s=8, c="tab:green", label="way-points")
    # Metres of height over a field tens of metres wide: the height axis drawn a third as
    # tall as the field is wide, so its ticks are readable.
    ax.set_box_aspect((1.0, 1.0, 0.35))
    ax.zaxis.labelpad = 6
    # Heights in metres: at least a metre's span, so millimetres of tracking do not fill the
    # axis, and no offset notation.
    z = np.concatenate([planned[:, 2], d["position"][:, 2]])
    mid, half = 0.5 * (z.min() + z.max()), max(0.5 * (z.max() - z.min()), 0.5) + 0.1
    ax.set_zlim(mid - half, mid + half)
    ax.zaxis.get_major_formatter().set_useOffset(False)
    _finish(ax, "Fig. 11: trajectory in 3D", ("x (m)", "y (m)", "z (m)"))
    return figure_png(fig)


def _measured_figures(d):
    """Figs. 12-13: the paper's IMU's measured vectors, or what takes their place with the
    realistic sensors (accelerometer, magnetometer)."""
    if "measured_b1" in d:
        measured = (
            ("measured_b1", "b_1 (up)", "Fig. 12: measured vector b_1 (up)"),
            ("measured_b2", "b_2 (magnetic)", "Fig. 13: measured vector b_2 (magnetic)"),
        )
    else:
        measured = (
            ("measured_specific_force", "f (m/s^2)", "Accelerometer: specific force"),
            ("measured_magnetic_field", "m", "Magnetometer"),
        )
    figs = []
    for key, name, title in measured:
        fig, ax = plt.subplots(figsize=(8, 3.5), dpi=90)
        for k, c in enumerate("xyz"):
            ax.plot(d["t"], d[key][:, k], lw=0.5, label=f"{name} {c}")
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7, ncol=3)
        ax.set_title(f"{title}, body frame (noisy)")
        figs.append((title, figure_png(fig)))
    return figs


def _tracking_figure(d):
    t = d["t"]
    fig, axs = plt.subplots(3, 1, figsize=(8, 6), dpi=90, sharex=True)
    for k, c in enumerate("xyz"):
        axs[k].plot(t, d["reference_position"][:, k], color="tab:blue", label="reference")
        axs[k].plot(t, d["position"][:, k], color="tab:red", ls="--", lw=0.8, label="flown")
        axs[k].set_ylabel(f"{c} (m)")
    axs[0].legend(fontsize=7)
    axs[-1].set_xlabel("t (s)")
    axs[0].set_title("Figs. 14-15: tracking of the reference position")
    return figure_png(fig)


def _directions_figure(d):
    t = d["t"]
    fig, axs = plt.subplots(2, 1, figsize=(8, 5), dpi=90, sharex=True)
    for k, c in enumerate("xyz"):
        axs[0].plot(t, d["pointing_command"][:, k], lw=1.2, label=f"b2d {c}")
        axs[0].plot(t, d["b2"][:, k], lw=0.6, ls="--", label=f"b2 {c}")
        axs[1].plot(t, d["thrust_direction_command"][:, k], lw=1.2, label=f"b3d {c}")
        axs[1].plot(t, d["b3"][:, k], lw=0.6, ls="--", label=f"b3 {c}")
    axs[0].legend(fontsize=6, ncol=6)
    axs[1].legend(fontsize=6, ncol=6)
    axs[-1].set_xlabel("t (s)")
    axs[0].set_title("Figs. 16-18: pointing (b2) and thrust (b3) directions, commanded and flown")
    return figure_png(fig)


def _replanning_figure(plan, d, planned):
    fig, ax = plt.subplots(figsize=(8, 6), dpi=90)
    map_axes(ax, plan.field)
    a = d["replanner_active"].astype(bool)
    ax.plot(d["position"][:, 0], d["position"][:, 1], color="tab:red", lw=0.6)
    ax.scatter(d["position"][a, 0], d["position"][a, 1], s=1, c="tab:purple", label="re-planned")
    ax.plot(planned[:, 0], planned[:, 1], color="tab:blue", lw=0.6, label="global")
    _obstacles(ax, plan)
    _finish(ax, "Fig. 19: re-planning around the obstacles (APF)")
    return figure_png(fig)


def _air_figure(d):
    t = d["t"]
    fig, axs = plt.subplots(2, 1, figsize=(8, 5), dpi=90, sharex=True)
    for k, c in enumerate("xyz"):
        axs[0].plot(t, d["wind_velocity"][:, k], lw=0.7, label=f"wind {c}")
        axs[1].plot(t, d["drag_force"][:, k], lw=0.7, label=f"drag {c}")
    axs[0].set_ylabel("wind (m/s, map)")
    axs[1].set_ylabel("drag (N, map)")
    axs[0].legend(fontsize=7, ncol=3)
    axs[1].legend(fontsize=7, ncol=3)
    axs[-1].set_xlabel("t (s)")
    axs[0].set_title("The air: mean wind with Dryden gusts, and the drag on the airframe")
    return figure_png(fig)


def _error_figure(plan, log):
    te, err = _error_envelope(log)
    fig, ax = plt.subplots(figsize=(8, 3.5), dpi=90)
    ax.semilogy(te, np.maximum(err, 1e-7) * 1e3, lw=0.4)
    for s in plan.sorties:  # where each sortie's accuracy figures start
        ax.axvline(s.t_takeoff_s + TRANSIENT_S, color="grey", ls=":")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|x - x_ref| (mm)")
    ax.set_title(
        "Figs. 20-21: position error profile" + (" (peaks)" if len(te) < length(log) else "")
    )
    return figure_png(fig)


def sortie_sections(plan, log, metrics):
    """A section per sortie flown (docs/sorties.md): its figures of metrics.json and its path
    over the map, coloured by its tracking error."""
    if len(plan.sorties) == 1 and not plan.mission.sorties:
        return ""
    parts = []
    rows = sortie_rows(log)
    for fig_m in metrics.get("sorties", []):
        s = plan.sorties[fig_m["sortie"] - 1]
        idx = np.arange(*rows[s.index])
        idx = idx[:: max(len(idx) // 4000, 1)]
        p = take(log, "position", idx)
        err = np.linalg.norm(p - take(log, "reference_position", idx), axis=1)
        fig, ax = plt.subplots(figsize=(8, 5), dpi=80)
        map_axes(ax, plan.field)
        ax.plot(s.polyline[:, 0], s.polyline[:, 1], color="black", lw=0.6, label="planned")
        # Coloured up to the sortie's worst error after its take-off transient (saturated in it).
        top = fig_m["max_position_error_m"] or float(err.max())
        sc = ax.scatter(p[:, 0], p[:, 1], c=1e3 * err, s=2, cmap="viridis", vmin=0.0,
                        vmax=1e3 * top, label="flown")  # fmt: skip
        fig.colorbar(sc, ax=ax, label="|x - x_ref| (mm)")
        ax.scatter(*s.polyline[0], marker="^", s=80, c="magenta", zorder=5, label="home")
        _finish(ax, f"Sortie {s.index}: main segments {s.first + 1}-{s.last + 1}")
        table = "".join(
            f"<tr><td>{html.escape(k.replace('_', ' '))}</td><td>{_fmt(fig_m[k], f)}</td></tr>"
            for k, f in (
                ("t_takeoff_s", "{:.1f}"),
                ("flight_time_s", "{:.1f}"),
                ("planned_flight_time_s", "{:.1f}"),
                ("landing_error_m", "mm"),
                ("max_position_error_m", "mm"),
                ("min_airframe_clearance_m", "{:.3f}"),
            )
        )
        parts.append(
            f"<h3>Sortie {s.index}</h3>\n<table>{table}</table>\n"
            + figures_html([(f"Sortie {s.index} over the map", figure_png(fig))])
        )
    endurance = plan.mission.endurance_s
    head = (
        f"<p>{len(plan.sorties)} sorties from home"
        + (f", endurance {endurance:g} s" if endurance is not None else "")
        + ", each from rest on the pad (docs/sorties.md).</p>"
    )
    return "<h2>Sorties</h2>\n" + head + "\n".join(parts)


def _rotor_figure(plan, d):
    """Each rotor's thrust command (the mixer's demand) and the thrust it gave, against the
    limits [0, rotor_max_thrust]."""
    top = plan.mission.vehicle.rotor_max_thrust_n
    fig, ax = plt.subplots(figsize=(8, 3.5), dpi=90)
    for k in range(4):
        line = ax.plot(d["t"], d["rotor_thrust_demand"][:, k], lw=0.5, label=f"rotor {k} asked")
        ax.plot(d["t"], d["rotor_thrust"][:, k], lw=0.8, ls="--", color=line[0].get_color())
    for limit, name in ((0.0, "0 N"), (top, f"rotor_max_thrust {top:g} N")):
        ax.axhline(limit, color="black", lw=0.8)
        ax.annotate(name, (1.0, limit), xycoords=("axes fraction", "data"), fontsize=7,
                    ha="right", va="bottom")  # fmt: skip
    ax.set_ylim(-0.05 * top, 1.05 * top)
    _finish(ax, "Rotor thrusts: asked (solid) and given (dashed), within [0, max]",
            ("t (s)", "thrust (N)"), ncol=4)  # fmt: skip
    fig.tight_layout()
    return figure_png(fig)


def _attitude_errors(q, q_hat):
    """R_hat^T R as a rotation vector (K, 3), body frame, rad: the estimate's attitude error
    in the filter's own terms (R = R_hat Exp(dtheta))."""
    from pydrake.common.eigen_geometry import AngleAxis, Quaternion

    out = np.empty((len(q), 3))
    for k, (a, b) in enumerate(zip(q, q_hat, strict=True)):
        e = Quaternion(b / np.linalg.norm(b)).inverse().multiply(Quaternion(a / np.linalg.norm(a)))
        aa = AngleAxis(e)
        out[k] = aa.axis() * aa.angle()
    return out


def _navigation_figures(d):
    """Estimated against true position and attitude, and the filter's errors within their
    3-sigma bounds (docs/estimator.md)."""
    t, figs = d["t"], []
    fig, axs = plt.subplots(3, 1, figsize=(8, 6), dpi=90, sharex=True)
    for k, c in enumerate("xyz"):
        axs[k].plot(t, d["position"][:, k], color="tab:red", lw=0.8, label="true")
        axs[k].plot(t, d["estimated_position"][:, k], color="tab:blue", lw=0.6, ls="--",
                    label="estimated (what the controller read)")  # fmt: skip
        axs[k].set_ylabel(f"{c} (m)")
    axs[0].legend(fontsize=7)
    axs[-1].set_xlabel("t (s)")
    axs[0].set_title("Estimated and true position")
    figs.append(("Estimated and true position", figure_png(fig)))

    theta = _attitude_errors(d["quaternion_wxyz"], d["filter_quaternion_wxyz"])
    errors = (
        ("position (m)", d["position"] - d["filter_position"], 0),
        ("velocity (m/s)", d["velocity"] - d["filter_velocity"], 3),
        ("attitude (deg)", np.degrees(theta), 6),
    )
    fig, axs = plt.subplots(3, 3, figsize=(10, 7), dpi=90, sharex=True)
    for row, (name, e, first) in enumerate(errors):
        scale = 180.0 / np.pi if row == 2 else 1.0
        for k, c in enumerate("xyz" if row < 2 else ("roll", "pitch", "yaw")):
            bound = 3.0 * d["estimation_sigma"][:, first + k] * scale
            ax = axs[row, k]
            ax.fill_between(t, -bound, bound, color="tab:blue", alpha=0.2, lw=0, label="3 sigma")
            ax.plot(t, e[:, k], color="tab:red", lw=0.5, label="error")
            ax.set_title(f"{name}: {c}", fontsize=8)
    axs[0, 0].legend(fontsize=7)
    for ax in axs[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle("Estimator: true minus estimated, within the filter's 3-sigma bounds")
    fig.tight_layout()
    figs.append(("Estimation errors and their 3-sigma bounds", figure_png(fig)))
    return figs


_ROWS = (
    ("mission_completed", "mission completed", "{}"),
    ("failure", "failure", "{}"),
    ("max_position_error_m", f"max position error after {TRANSIENT_S:g} s (mm)", "mm"),
    ("rms_position_error_m", f"RMS position error after {TRANSIENT_S:g} s (mm)", "mm"),
    ("max_pointing_error_deg", f"max pointing error after {TRANSIENT_S:g} s (deg)", "{:.2f}"),
    ("min_obstacle_clearance_m", "min obstacle clearance (m)", "{:.3f}"),
    ("max_corridor_excursion_m", "max corridor excursion (m)", "{:.3f}"),
    ("coverage_fraction", "coverage of the free cells", "{:.3f}"),
    ("corridor_coverage_fraction", "coverage of the flyable corridors", "{:.3f}"),
    ("path_length_m", "coverage path length (m)", "{:.1f}"),
    ("flight_time_s", "flight time (s)", "{:.1f}"),
    ("sim_wall_time_s", "simulation wall time (s)", "{:.2f}"),
    ("realtime_factor", "real-time factor", "{:.1f}"),
    ("max_estimated_position_error_m", "max error from the estimated position (mm)", "mm"),
    ("max_estimation_error_m", "max position estimation error (mm)", "mm"),
    ("max_attitude_estimation_error_deg", "max attitude estimation error (deg)", "{:.2f}"),
    ("peak_torque_n_m", "peak torque x, y, z (N m)", "vec"),
    ("rms_torque_n_m", "RMS torque x, y, z (N m)", "vec"),
    ("seed", "noise seed", "{}"),
)


def _fmt(v, f):
    if v is None:
        return "n/a"
    if f == "mm":
        return f"{1e3 * v:.3f}"
    if f == "vec":
        return ", ".join(f"{x:.3f}" for x in v)
    return f.format(v)


_CSS = """body { font-family: sans-serif; margin: 1rem auto; color: #222; }
table { border-collapse: collapse; } td { border: 1px solid #ccc; padding: 0.2rem 0.6rem; }
figure { margin: 1rem 0; } img { max-width: 100%; }
.diagram svg { max-width: 100%; height: auto; }
.bad { color: #b00; font-weight: bold; }"""


def html_page(title, body, width_rem=60):
    """A self-contained page: our style, `body` (HTML) inside."""
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>{html.escape(title)}</title>
<style>
{_CSS}
body {{ max-width: {width_rem}rem; }}
</style></head><body>
{body}
</body></html>
"""


def figures_html(figs):
    """[(title, base64 PNG)] as embedded figures with captions."""
    return "\n".join(
        f'<figure><img alt="{html.escape(title)}" src="data:image/png;base64,{b64}">'
        f"<figcaption>{html.escape(title)}</figcaption></figure>"
        for title, b64 in figs
    )


def _flown_by_error(fig, ax, d):
    """The flown path coloured by |position - reference| (mm), with its colour bar."""
    xy = d["position"][:, :2]
    err = 1e3 * np.linalg.norm(d["position"] - d["reference_position"], axis=1)
    lines = LineCollection(np.stack([xy[:-1], xy[1:]], axis=1), cmap="viridis", lw=1.2, zorder=3)
    lines.set_array(0.5 * (err[:-1] + err[1:]))
    ax.add_collection(lines)
    fig.colorbar(lines, ax=ax, shrink=0.7, label="tracking error (mm)")


def _skipped(ax, plan, metrics):
    """Each stretch of the path left out in flight (metrics' coverage_lost), and its reason,
    numbered on the map and in the legend."""
    origin = plan.field.frame_origin[:2]
    for k, e in enumerate(metrics.get("coverage_lost") or [], start=1):
        a, b = np.asarray(e["from"]) - origin, np.asarray(e["to"]) - origin
        ax.plot([a[0], b[0]], [a[1], b[1]], color="magenta", lw=4.0, alpha=0.7, zorder=4,
                label=f"left out {k}: {e['length_m']:.1f} m (below)")  # fmt: skip
        ax.annotate(str(k), tuple((a + b) / 2), color="magenta", fontsize=9, zorder=5)


def _skipped_list(metrics):
    """The stretches left out in flight, numbered as on the map, with where and why."""
    lost = metrics.get("coverage_lost") or []
    if not lost:
        return "<p>No stretch of the path was left out in flight.</p>"
    items = "".join(
        f"<li>{e['length_m']:.1f} m from ({e['from'][0]:.2f}, {e['from'][1]:.2f}) to "
        f"({e['to'][0]:.2f}, {e['to'][1]:.2f}) m, at obstacle {e['obstacle']['index']}: "
        f"{html.escape(e['reason'])}</li>"
        for e in lost
    )
    return (
        "<p>Left out in flight (the verdict's coverage forgives only what no flight can "
        f'reach):</p>\n<ol id="left-out">{items}</ol>'
    )


def corridor_section(plan, log, metrics):
    """The corridors (docs/coverage.md [corridors]): a map of them coloured by how much of
    each the flight flew, and their table: width, flyable or why not, planned and flown."""
    corridors = plan.path.corridors
    if not corridors:
        return "<h2>Corridors</h2><p>No rows on the map: the ISOA covered the open ground.</p>"
    flown = {(c["corridor"], c["part"]): c["flown_coverage"] for c in metrics.get("corridors", [])}
    fig, ax = plt.subplots(figsize=(8, 6), dpi=90)
    map_axes(ax, plan.field)
    _flown_by_error(fig, ax, _decimate(log))
    _skipped(ax, plan, metrics)
    for c in corridors:
        f = flown.get((c.index, c.part), 0.0)
        if not c.flyable:
            style = {"color": "tab:red", "ls": ":", "lw": 2.0}
        else:
            style = {"color": plt.cm.RdYlGn(f), "lw": 3.0, "alpha": 0.8}
        ax.plot(c.centre[:, 0], c.centre[:, 1], **style)
        x, y = c.centre[len(c.centre) // 2]
        ax.annotate(f"{c.index}" if c.part == 1 else f"{c.index}.{c.part}", (x, y), fontsize=7)
    _obstacles(ax, plan)
    if not all(c.flyable for c in corridors):
        ax.plot([], [], color="tab:red", ls=":", lw=2.0, label="too narrow: skipped")
    ax.plot([], [], color=plt.cm.RdYlGn(1.0), lw=3.0, label="corridor flown (red: not flown)")
    _finish(ax, "Coverage: corridors by the share flown, the flight by its tracking error",
            fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.12), ncol=3)  # fmt: skip
    rows = "\n".join(
        "<tr>"
        + "".join(
            f"<td>{html.escape(v)}</td>"
            for v in (
                f"{c.index}" if c.part == 1 else f"{c.index}.{c.part}",
                f"{c.length_m:.1f}",
                f"{c.width_m:.3f}",
                "yes" if c.flyable else "no",
                c.reason or "",
                f"{c.planned_coverage:.3f}",
                "n/a" if (c.index, c.part) not in flown else f"{flown[(c.index, c.part)]:.3f}",
            )
        )
        + "</tr>"
        for c in corridors
    )
    need = 2.0 * plan.field.inflation_m
    return f"""<h2>Corridors</h2>
<p>{len(corridors)} corridor parts between the rows; a corridor is flyable when it is at least
{need:.2f} m wide (2 x (vehicle.radius + safety_radius)).</p>
{figures_html([("Corridors", figure_png(fig))])}
{_skipped_list(metrics)}
<table id="corridors">
<tr><th>corridor</th><th>length (m)</th><th>width (m)</th><th>flyable</th><th>why not</th>
<th>planned</th><th>flown</th></tr>
{rows}
</table>"""


def verdict_section(plan, metrics):
    """The verdict with its evidence: each rule, its limit, the flight's figure, held or not;
    and the conditions the flight was flown in."""
    word = {True: "yes", False: "NO", None: "n/a"}
    rules = "\n".join(
        f'<tr class="{"bad" if held is False else ""}"><td>{html.escape(rule)}</td>'
        f"<td>{html.escape(limit)}</td><td>{html.escape(value)}</td><td>{word[held]}</td></tr>"
        for rule, limit, value, held in evidence(plan.mission, metrics)
    )
    conditions = "\n".join(
        f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>"
        for k, v in flight_conditions(plan.mission)
    )
    return f"""<h2>Verdict and its evidence</h2>
<table id="rules"><tr><td>rule</td><td>limit</td><td>this flight</td><td>held</td></tr>
{rules}
</table>
<h3>Conditions</h3>
<table id="conditions">
{conditions}
</table>"""


def flight_conditions(mission):
    """(name, value) of what the flight was flown in: air, sensors, estimator, seed, ..."""
    w, s, c = mission.wind, mission.sensors, mission.controller
    air = "still air (no wind section: no drag)"
    if w is not None:
        speed = float(np.linalg.norm(w.mean_m_s))
        air = f"mean {speed:.2f} m/s {list(w.mean_m_s)}, gusts {w.gust_std_m_s:g} m/s (Dryden)"
    sensors = "the paper's: vector IMU, exact position and velocity"
    if s.model == "realistic":
        sensors = (
            f"realistic: IMU, GNSS {s.gnss_rate_hz:g} Hz ({s.gnss_position_std_m:g} m, "
            f"{s.gnss_latency_s:g} s latency), lidar"
        )
    return [
        ("air", air),
        ("sensors", sensors),
        ("attitude estimate", c.attitude_filter),
        ("controller", f"k_x {c.k_x:g} N/m, k_v {c.k_v:g} N s/m, k_i {c.k_i:g} N/(m s)"),
        ("vehicle", f"mass {mission.vehicle.mass_kg:g} kg (model error "
                    f"{mission.vehicle.mass_error:+.0%}), rotor lag "
                    f"{mission.vehicle.motor_time_constant_s:g} s"),
        ("obstacles the map does not show", str(len(mission.obstacles))),
        ("re-planner", f"the paper's APF, detour {mission.replanner.detour}"),
        ("seed", str(mission.seed)),
    ]  # fmt: skip


def write_report(path, plan, log, metrics, diagram_svg=None):
    """One self-contained page: metrics, the paper's figures, the replay link, the diagram."""
    rows = "\n".join(
        f"<tr><td>{html.escape(label)}</td><td>{html.escape(_fmt(metrics.get(k), f))}</td></tr>"
        for k, label, f in _ROWS
        if k in metrics and not (k == "failure" and metrics[k] is None)
    )
    figs = figures_html(flight_figures(plan, log))
    sorties = sortie_sections(plan, log, metrics)
    if diagram_svg:
        diagram = f'<div class="diagram">{diagram_svg}</div>'
    else:
        diagram = (
            "<p>Graphviz's <code>dot</code> is not installed: the diagram's Graphviz text is "
            "in <code>diagram.dot</code>.</p>"
        )
    status = "completed" if metrics["mission_completed"] else "NOT completed"
    why = html.escape(metrics.get("failure") or "")
    cls = "" if metrics["mission_completed"] else "bad"
    name = html.escape(plan.mission.path.parent.name)
    body = f"""<h1>Flight over {name}: mission {status}</h1>
<p class="{cls}">{why}</p>
<p>Mokrane et al., Sensors 2022, pipeline: ISOA coverage, way-points, Riccati minimum-snap
trajectory, APF re-planning, vector-measurement geometric SE(3) control, noisy IMU.
Mission file: <code>{html.escape(str(plan.mission.path))}</code>.
<a href="replay.html">Open the 3D replay</a> (Meshcat, plays offline).</p>
{verdict_section(plan, metrics)}
<h2>Metrics</h2>
<table id="metrics">
{rows}
</table>
<h2>Figures</h2>
{figs}
{corridor_section(plan, log, metrics)}
{sorties}
<h2>The Drake diagram</h2>
{diagram}"""
    path.write_text(html_page(f"drake_gnc flight: {plan.mission.path.parent.name}", body))
