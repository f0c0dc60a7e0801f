"""A campaign's page (`DIR/campaign.html`, offline): the success rate with its confidence
interval, the distributions of the flights' figures, their dependence on each varied key,
the failures and the worst flights with links to their reports."""

from __future__ import annotations

import html
import json
import math
import re

import numpy as np

from drake_gnc.config import parse_mission
from drake_gnc.outputs.report import figure_png, figures_html, html_page, map_axes, plt
from drake_gnc.world.field import load_field

WORST = 3  # completed flights with the largest tracking error also get their folders
# A failure's kind, for the page's outcomes: the re-planner's sentences (planning.replanner)
# by what they say, the verdict's (sim.verdict) by the words before their first colon.
_REPLANNER_KINDS = (
    ("blocked: no route reaches the rest", "no route round it or back reaches"),
    ("blocked in its corridor", "blocks the corridor"),
    ("blocked: every re-plan failed", "every re-plan failed"),
    ("stuck short of a corner", "did not reach the corner"),
)
FIGURES = (
    ("max_position_error_m", "max tracking error (mm)", 1e3),
    ("min_airframe_clearance_m", "airframe clearance (m)", 1.0),
    ("max_corridor_excursion_m", "corridor excursion (m)", 1.0),
    ("flight_time_s", "flight time (s)", 1.0),
    ("realtime_factor", "real-time factor", 1.0),
)


def wilson_interval(successes, n, z=1.959963984540054):
    """The Wilson score interval of a binomial proportion (95 % by default)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def _values(metrics, key):
    return np.array([m.get(key) if m.get(key) is not None else np.nan for m in metrics], float)


def summary(prepared, metrics: dict, wall_s, flown, fly_wall_s, workers) -> dict:
    """The campaign's figures: success rate and interval, error percentiles, throughput
    (flights over the wall time from their submission to the last one's end: the cluster's
    start is left out, the workers' first imports are in)."""
    ms = [metrics[r] for r in sorted(metrics)]
    ok = sum(bool(m.get("mission_completed")) for m in ms)
    infeasible = len(infeasible_runs(metrics))
    feasible = len(ms) - infeasible
    err = _values(ms, "max_position_error_m")
    err = err[np.isfinite(err)]
    sim = sum(m.get("flight_time_s") or 0.0 for m in ms)
    out = {
        "runs": len(ms),
        "completed": ok,
        "success_rate": ok / len(ms),
        "success_rate_95ci": wilson_interval(ok, len(ms)),
        "infeasible": infeasible,
        "feasible_success_rate": ok / feasible if feasible else None,
        "feasible_success_rate_95ci": wilson_interval(ok, feasible) if feasible else None,
        "max_position_error_mm_percentiles": {
            f"p{q}": float(np.percentile(err, q)) * 1e3 for q in (50, 90, 99, 100)
        }
        if len(err)
        else {},
        "flown_now": flown,
        "wall_s": wall_s,
        "flying_wall_s": fly_wall_s,
        "simulated_s": sim,
    }
    if workers:
        out["workers"] = workers
    if flown and fly_wall_s > 0:
        out["flights_per_minute"] = 60.0 * flown / fly_wall_s
        if workers:
            out["flights_per_core_hour"] = 3600.0 * flown / (fly_wall_s * workers)
    return out


def failure_kind(failure):
    """The kind of a flight's failure message, its numbers left out (None: completed)."""
    if failure is None:
        return None
    for kind, words in _REPLANNER_KINDS:
        if words in failure:
            return kind
    head = failure.split(":", 1)[0]
    head = head if len(head) <= 40 else failure[:40]
    return re.sub(r"[-+]?\d[\d.]*", "#", head)  # "ended # m from the last way-point"


def infeasible_runs(metrics: dict):
    """The failed runs no flight could have completed as drawn (metrics' `infeasible`)."""
    failed = (r for r in sorted(metrics) if not metrics[r].get("mission_completed"))
    return [r for r in failed if metrics[r].get("infeasible")]


def outcomes(metrics: dict):
    """The flights by outcome: (kind, runs) rows, completed first (those that left stretches
    of the coverage path out apart), then the failures infeasible by construction, then each
    kind of real failure, most frequent first."""
    done = [r for r in sorted(metrics) if metrics[r].get("mission_completed")]
    skipped = [r for r in done if metrics[r].get("coverage_lost")]
    rows = [("completed, the whole path", [r for r in done if r not in skipped])]
    rows.append(("completed, stretches left out (coverage_lost)", skipped))
    infeasible = infeasible_runs(metrics)
    rows.append(("failed, infeasible by construction (the draw)", infeasible))
    kinds = {}
    for r in sorted(metrics):
        if not metrics[r].get("mission_completed") and r not in infeasible:
            kinds.setdefault(failure_kind(metrics[r].get("failure")), []).append(r)
    rows += sorted(kinds.items(), key=lambda kv: (-len(kv[1]), str(kv[0])))
    return [(k, v) for k, v in rows if v]


def failure_layers(field, prepared, metrics: dict) -> dict:
    """What the failure map shows, in the base map's local frame (m): `lost`, the stretches
    completed flights left out ((x, y) pairs); `groups`, a kind of failure each (infeasible
    ones `hollow`), with its runs, where each ended (`ends`: (run, (x, y))) and the posts of
    its runs (`posts`: (x, y, radius))."""
    origin = np.asarray(field.frame_origin, float)[:2]
    lost = [
        (tuple(np.asarray(e["from"][:2]) - origin), tuple(np.asarray(e["to"][:2]) - origin))
        for r in sorted(metrics)
        for e in metrics[r].get("coverage_lost") or []
    ]
    infeasible = set(infeasible_runs(metrics))
    groups = []
    for kind, runs in outcomes(metrics):
        if str(kind).startswith("completed"):
            continue
        ends = [(r, metrics[r].get("end_position")) for r in runs]
        posts = [
            (float(c["x"]) - origin[0], float(c["y"]) - origin[1], float(c["radius"]))
            for r in runs
            for c in prepared.missions[r].get("obstacles") or []
        ]
        groups.append({
            "kind": kind,
            "runs": runs,
            "hollow": runs[0] in infeasible,
            "ends": [(r, tuple(np.asarray(q[:2]) - origin)) for r, q in ends if q is not None],
            "posts": posts,
        })  # fmt: skip
    return {"lost": lost, "groups": groups}


def failure_map(field, prepared, metrics: dict):
    """Where each failed flight ended (metrics' `end_position`) over the base mission's map,
    by kind (infeasible ones hollow), with the posts of the failed runs and the stretches the
    completed ones left out: where in the field things go wrong (failure_layers, drawn)."""
    return _draw_failure_map(field, failure_layers(field, prepared, metrics))


# pragma: no mutate start
# The drawing of what failure_layers and figure_series compute: sizes, colours and fonts
# are not rules a user relies on (docs/testing.md [mutation]).
def _draw_failure_map(field, layers):
    fig, ax = plt.subplots(figsize=(8, 6), dpi=80)
    map_axes(ax, field)
    for a, b in layers["lost"]:
        ax.plot([a[0], b[0]], [a[1], b[1]], color="magenta", lw=3, alpha=0.6)
    groups = layers["groups"]
    colours = plt.cm.tab10(np.arange(max(len(groups), 1)) % 10)
    for g, colour in zip(groups, colours, strict=False):
        if g["ends"]:
            xy = np.array([q for _, q in g["ends"]])
            hollow = g["hollow"]
            ax.scatter(xy[:, 0], xy[:, 1], s=40, marker="s" if hollow else "X", zorder=4,
                       facecolors="none" if hollow else [colour], edgecolors=[colour],
                       label=f"{g['kind']} (n = {len(g['runs'])})")  # fmt: skip
            for r, q in g["ends"][:40]:
                ax.annotate(str(r), q, fontsize=6, xytext=(3, 3), textcoords="offset points")
            for x, y, radius in g["posts"]:
                ax.add_patch(plt.Circle((x, y), radius, fill=False, color=colour))
    ax.set_title("Where the failed flights ended (magenta: stretches completed flights left out)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return figure_png(fig)


def _draw_figures(series):
    figs = []
    for title, panels in series:
        fig, axs = plt.subplots(1, len(panels), figsize=(3.0 * len(panels), 3.2), dpi=80)
        for ax, panel in zip(np.atleast_1d(axs), panels, strict=True):
            for name, colour, (x, y) in (
                ("completed", "tab:blue", panel["completed"]),
                ("failed", "tab:red", panel["failed"]),
            ):
                if panel["kind"] == "cdf" and len(x):
                    ax.step(x, y, where="post", color=colour, label=f"{name} (n = {len(x)})")
                elif panel["kind"] == "scatter":
                    ax.scatter(x, y, s=10 if name == "completed" else 14, c=colour,
                               marker="o" if name == "completed" else "x", label=name)  # fmt: skip
            ax.set_xlabel(panel["xlabel"])
            if panel["kind"] == "cdf":
                ax.set_ylim(0, 1.02)
            else:
                ax.set_ylabel(panel["ylabel"])
            if ax.get_legend_handles_labels()[0] and (panel["kind"] == "cdf" or ax is axs[0]):
                ax.legend(fontsize=7)
        if panels[0]["kind"] == "cdf":
            axs[0].set_ylabel("share of the group's runs at or below")
            fig.suptitle("Empirical distributions (CDFs), completed and failed runs each to 1")
        fig.tight_layout()
        figs.append((title, figure_png(fig)))
    return figs


# pragma: no mutate end


def _scalar(v):
    """One number for a varied value: a vector's norm, a list's length, a choice's own."""
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
        return float(np.linalg.norm(v))
    if isinstance(v, list):
        return float(len(v))
    return None


def _unit_of(v):
    if isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
        return " (magnitude)"
    return " (count)" if isinstance(v, list) else ""


def empirical_cdf(values):
    """(x, F): the finite values sorted and the share of them at or below each, ending at 1."""
    x = np.sort(np.asarray(values, float)[np.isfinite(values)])
    return x, np.arange(1, len(x) + 1) / max(len(x), 1)


def constant_keys(prepared) -> dict:
    """The varied keys that took one value in every run (listed once, as conditions)."""
    out = {}
    for key in prepared.campaign.vary:
        seen = {json.dumps(v[key], sort_keys=True) for v in prepared.values}
        if len(seen) == 1:
            out[key] = prepared.values[0][key]
    return out


def figure_series(prepared, metrics: dict):
    """What the page's figures show: (title, panels), each panel's completed and failed runs'
    (x, y). "Distributions": each of FIGURES' empirical CDF (x the figure in its unit, y the
    share of the group at or below). "Against KEY" for each key that varies: the tracking
    error (mm) and the airframe clearance (m) against the key's value (_scalar: a vector's
    magnitude, a list's length; a value with no number, its place among the values drawn)."""
    ms = [metrics[r] for r in sorted(metrics)]
    ok = np.array([bool(m.get("mission_completed")) for m in ms], bool)
    cdfs = []
    for key, label, scale in FIGURES:
        v = _values(ms, key) * scale
        completed, failed = empirical_cdf(v[ok]), empirical_cdf(v[~ok])
        cdfs.append({"kind": "cdf", "xlabel": label, "completed": completed, "failed": failed})
    series = [("Distributions", cdfs)]
    fixed = constant_keys(prepared)
    for key in prepared.campaign.vary:
        if key in fixed:
            continue
        drawn = [prepared.values[r][key] for r in sorted(metrics)]
        x = [_scalar(v) for v in drawn]
        if any(v is None for v in x):
            labels = sorted({json.dumps(v) for v in drawn})
            x = [labels.index(json.dumps(v)) for v in drawn]
        x = np.asarray(x, float)
        panels = []
        for mkey, label, scale in FIGURES[:2]:
            y = _values(ms, mkey) * scale
            panels.append({"kind": "scatter", "xlabel": f"{key}{_unit_of(drawn[0])}",
                           "ylabel": label, "completed": (x[ok], y[ok]),
                           "failed": (x[~ok], y[~ok])})  # fmt: skip
        series.append((f"Against {key}", panels))
    return series


def _history_rows(history):
    """The page's table of the commands that flew runs, and their totals."""
    rows = []
    for k, h in enumerate(history, start=1):
        per_core = h.get("flights_per_core_hour")
        rows.append(
            (k, h["ended_utc"], h["cluster"], h["flown"], f"{h['wall_s']:.1f}",
             f"{h['flying_wall_s']:.1f}",
             "-" if h.get("flights_per_minute") is None else f"{h['flights_per_minute']:.2f}",
             "-" if per_core is None else f"{per_core:.0f}")
        )  # fmt: skip
    flown = sum(h["flown"] for h in history)
    wall = sum(h["wall_s"] for h in history)
    flying = sum(h["flying_wall_s"] for h in history)
    rate = f"{60.0 * flown / flying:.2f}" if flying > 0 else "-"
    rows.append(("all", "", "", flown, f"{wall:.1f}", f"{flying:.1f}", rate, ""))
    return "\n".join(
        "<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in row) + "</tr>" for row in rows
    )


def _rate(s, key):
    if s.get(key) is None:
        return "-"
    lo, hi = s[f"{key}_95ci"]
    return f"{100 * s[key]:.1f} % (95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)"


def _summary_table(metrics, s):
    lo, hi = s["success_rate_95ci"]
    n_err = sum(m.get("max_position_error_m") is not None for m in metrics.values())
    rows = [
        ("runs", s["runs"]),
        ("completed", s["completed"]),
        (
            "success rate",
            f"{100 * s['success_rate']:.1f} % (95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)",
        ),
        ("failed, infeasible by construction (the draw)", s["infeasible"]),
        ("success rate of the feasible runs", _rate(s, "feasible_success_rate")),
        *(
            (f"max tracking error {k} (mm, n = {n_err} runs)", f"{v:.2f}")
            for k, v in s["max_position_error_mm_percentiles"].items()
        ),
    ]
    return "\n".join(
        f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>" for k, v in rows
    )


def _run_rows(prepared, runs, cell):
    """One row a run: its link, `cell(r)` (already HTML) and its drawn values."""
    return "\n".join(
        f'<tr><td><a href="runs/{r}/report.html">{r}</a></td><td>{cell(r)}</td>'
        f"<td>{html.escape(json.dumps(prepared.values[r]))}</td></tr>"
        for r in runs
    )


def _outcome_rows(metrics):
    return "\n".join(
        f"<tr><td>{html.escape(str(kind))}</td><td>{len(runs)}</td>"
        f"<td>{html.escape(', '.join(str(r) for r in runs[:40]))}"
        f"{' ...' if len(runs) > 40 else ''}</td></tr>"
        for kind, runs in outcomes(metrics)
    )


def _least_coverage(metrics):
    """The least corridor coverage of a completed flight, formatted ("-" if none)."""
    covered = [
        m["corridor_coverage_fraction"]
        for m in metrics.values()
        if m.get("mission_completed") and m.get("corridor_coverage_fraction") is not None
    ]
    return f"{min(covered):.3f}" if covered else "-"


def _constant_list(prepared):
    same = constant_keys(prepared)
    if not same:
        return ""
    items = "".join(
        f"<li><code>{html.escape(k)}</code> = {html.escape(json.dumps(v))}</li>"
        for k, v in same.items()
    )
    return f'<p>The same in every run:</p>\n<ul id="constant">{items}</ul>'


def base_field(prepared):
    """The base mission's field (its map and ground), for the failure map."""
    return load_field(parse_mission(prepared.campaign.base, prepared.campaign.mission_path))


def _failure_sections(prepared, metrics, field):
    """The page's failures: the real ones, those infeasible by construction, and their map."""
    infeasible = infeasible_runs(metrics)
    failed = [r for r in sorted(metrics)
              if not metrics[r].get("mission_completed") and r not in infeasible]  # fmt: skip
    fail_rows = _run_rows(prepared, failed, lambda r: html.escape(str(metrics[r].get("failure"))))
    infeasible_rows = _run_rows(
        prepared, infeasible, lambda r: html.escape(str(metrics[r].get("infeasible")))
    )
    return f"""<h2>Failures ({len(failed)})</h2>
<p>Flights that could have been completed, and were not.</p>
<table id="failures"><tr><td>run</td><td>reason</td><td>values</td></tr>
{fail_rows}
</table>
<h2>Infeasible by construction ({len(infeasible)})</h2>
<p>Failed flights that no flight could have completed as drawn (metrics' <code>infeasible</code>:
the start within the barrier of a post too tall to fly over); not counted against the
feasible runs' success rate.</p>
<table id="infeasible"><tr><td>run</td><td>why</td><td>values</td></tr>
{infeasible_rows}
</table>
<h2>Where flights failed</h2>
<p>Over the base mission's map (a run's own map, if the campaign varies it, is not drawn).</p>
{figures_html([("Failure map", failure_map(field, prepared, metrics))])}"""


def write_campaign_report(path, prepared, metrics: dict, s: dict, history=(), field=None):
    """`DIR/campaign.html`; `field`: the base mission's (loaded from its map when None)."""
    worst = sorted(
        (r for r in metrics if metrics[r].get("mission_completed")),
        key=lambda r: -(metrics[r].get("max_position_error_m") or 0.0),
    )[:WORST]
    worst_rows = _run_rows(
        prepared, worst, lambda r: f"{1e3 * metrics[r]['max_position_error_m']:.2f}"
    )
    name = html.escape(prepared.campaign.path.name)
    field = base_field(prepared) if field is None else field
    body = f"""<h1>Campaign {name}: {s["completed"]} of {s["runs"]} flights completed</h1>
<p>Base mission <code>{html.escape(str(prepared.campaign.mission_path))}</code>, campaign seed
{prepared.campaign.seed}; every run's values and metrics are in <code>runs.csv</code>.</p>
{_constant_list(prepared)}
<h2>Summary</h2>
<table id="summary">
{_summary_table(metrics, s)}
</table>
<h2>Commands that flew runs</h2>
<p>Each command that flew runs of this campaign (a resumed campaign adds one), from
<code>history.json</code>; the flying time is from the runs' submission to the last one's end.</p>
<table id="history"><tr><td>command</td><td>ended (UTC)</td><td>cluster</td><td>runs flown</td>
<td>wall time (s)</td><td>flying time (s)</td><td>flights per minute</td>
<td>flights per core-hour</td></tr>
{_history_rows(history)}
</table>
<h2>Outcomes by reason</h2>
<p>The least corridor coverage of a completed flight: {_least_coverage(metrics)}.</p>
<table id="outcomes"><tr><td>outcome</td><td>flights</td><td>runs</td></tr>
{_outcome_rows(metrics)}
</table>
{_failure_sections(prepared, metrics, field)}
<h2>Worst completed flights by tracking error</h2>
<table id="worst"><tr><td>run</td><td>max error (mm)</td><td>values</td></tr>
{worst_rows}
</table>
<h2>Figures</h2>
{figures_html(_draw_figures(figure_series(prepared, metrics)))}"""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(html_page(f"drake_gnc campaign: {prepared.campaign.path.name}", body, 72))
    tmp.replace(path)
