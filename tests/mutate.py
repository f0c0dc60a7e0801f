"""`make mutate`: mutation testing (mutmut 3) of the modules that decide or report.

Each module is mutated alone, in a copy of the package under build/mutate/<module>, against
the in-process tests that guard it (TARGETS: the fast ones; a test that starts a process,
a browser or a cluster is left to the suite). mutmut runs, for each mutant, only the tests
that reach the mutated function, forked from one process that has compiled the kernels once.
Message text is not mutated (docs/testing.md [mutation]). Prints the kill rate per module.

    python tests/mutate.py [MODULE ...]     # e.g. sim/verdict.py; default: all TARGETS
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "build" / "mutate"

# Module (under drake_gnc/) -> the tests that guard it, as pytest node ids.
TARGETS = {
    "sim/verdict.py": [
        "tests/test_verdict.py::test_checks_name_every_other_failure",
        "tests/test_verdict.py::test_the_rotors_range_is_judged_at_both_of_its_ends",
        "tests/test_verdict.py::test_surroundings_against_brute_force",
        "tests/test_verdict.py::test_flight_into_a_vine_row_ends_as_a_collision",
        "tests/test_verdict.py::test_flight_into_the_ground_ends_as_a_collision",
        "tests/test_verdict.py::test_flight_into_an_obstacle_ends_as_a_collision",
        "tests/test_verdict.py::test_what_no_flight_can_reach_is_the_barrier_of_a_post_too_tall",
        "tests/test_verdict.py::test_the_end_out_of_reach_begins_where_the_path_meets_the_posts_barrier",
        "tests/test_verdict.py::test_the_end_of_a_flight_is_judged_at_its_tolerances",
        "tests/test_verdict.py::test_the_reports_evidence_judges_each_rule_at_its_limit",
        "tests/test_verdict.py::test_a_flights_checks_are_the_missions_own_limits",
        "tests/test_corridors.py::test_the_coverage_rule_refuses_a_plan_just_under_its_threshold",
        "tests/test_corridors.py::test_the_coverage_rule_of_a_flight_at_its_threshold",
        "tests/test_sorties.py::test_a_sortie_over_its_endurance_is_not_completed",
    ],
    "campaign/report.py": [
        "tests/test_campaign.py::test_wilson_interval_against_its_formula",
        "tests/test_campaign.py::test_the_page_counts_the_flights_by_outcome",
        "tests/test_campaign.py::test_the_success_interval_is_the_completed_flights",
        "tests/test_campaign.py::test_each_cdf_reaches_one_and_counts_its_own_runs",
        "tests/test_campaign.py::test_the_page_lists_constant_keys_once_and_counts_its_percentiles",
        "tests/test_campaign.py::test_the_campaigns_figures_are_those_of_its_runs",
        "tests/test_campaign.py::test_a_failures_kind_is_its_head_without_its_numbers",
        "tests/test_campaign.py::test_the_page_sets_the_infeasible_failures_apart_and_maps_where_flights_failed",
        "tests/test_campaign.py::test_the_figures_show_each_groups_distribution_and_each_varied_key",
        "tests/test_campaign.py::test_the_failure_map_shows_where_each_failed_run_ended_with_its_posts",
        "tests/test_campaign.py::test_the_pages_tables_say_what_the_runs_and_the_commands_did",
    ],
    "planning/corridors.py": [
        "tests/test_corridors.py::test_the_same_field_at_three_cell_sizes_plans_the_same_corridors",
        "tests/test_corridors.py::test_a_corridors_width_is_the_drawn_one_to_a_cell",
        "tests/test_corridors.py::test_a_post_on_the_map_cuts_its_corridor_into_parts",
        "tests/test_corridors.py::test_no_corridor_that_fits_is_refused_naming_widths_and_keys",
        "tests/test_corridors.py::test_the_cheap_clearance_bound_never_exceeds_the_clearance",
    ],
    "planning/sorties.py": [
        "tests/test_sorties.py::test_split_is_the_best_of_all_splits",
        "tests/test_sorties.py::test_sorties_cover_every_corridor_once_from_home",
        "tests/test_sorties.py::test_bad_endurance_or_home_exits_2",
    ],
    "outputs/exports.py": [  # in process, each mission planned once (fields.planned)
        "tests/test_exports.py::test_corners_keep_every_dropped_vertex_within_the_tolerance",
        "tests/test_exports.py::test_roi_lands_on_the_known_target",
        "tests/test_exports.py::test_max_items_is_a_limit_at_the_count",
        "tests/test_exports.py::test_mission_plan_has_qgroundcontrols_fields",
        "tests/test_exports.py::test_no_return_to_launch_home_at_mission_height_and_land",
        "tests/test_exports.py::test_files_agree_item_by_item",
        "tests/test_exports.py::test_items_are_the_plans_corners_within_a_centimetre",
        "tests/test_exports.py::test_altitude_reference_on_a_curved_field",
        "tests/test_exports.py::test_sorties_export_one_autopilot_mission_a_battery",
        "tests/test_exports.py::test_the_geojson_path_and_way_points_are_the_plans",
        "tests/test_exports.py::test_each_item_is_what_docs_flying_md_says",
        "tests/test_exports.py::test_a_vertex_exactly_at_the_tolerance_is_left_out",
        "tests/test_exports.py::test_a_speed_item_comes_where_a_long_enough_leg_changes_the_speed_enough",
    ],
    "config.py": [
        "tests/test_config.py",  # in process: test_cli's bad-input cases run a process each
    ],
    "outputs/metrics.py": [
        "tests/test_metrics.py",  # on one flown log, DRAKE_GNC_FLOWN's
        "tests/test_verdict.py::test_corridor_excursion_and_coverage_can_fail",
    ],
}
# Messages are checked by their own tests for the facts they carry, not word for word.
NOT_MUTATED = ["string"]
COPIED = ("drake_gnc", "tests", "maps")


def _config(module, tests):
    quoted = ", ".join(json.dumps(t) for t in tests)
    return (
        "[tool.mutmut]\n"
        'source_paths = ["drake_gnc"]\n'
        f'only_mutate = ["drake_gnc/{module}"]\n'
        f"pytest_add_cli_args_test_selection = [{quoted}]\n"
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "-x"]\n'
        f"disable_mutation_types = {json.dumps(NOT_MUTATED)}\n"
        'also_copy = ["maps"]\n'
        # A mutant that loops for ever is stopped at 6x its tests' time (mutmut: 2 x this x
        # (time + 1 s) of CPU); its default 15 held a looping mutant of `corners` 6 minutes.
        "timeout_multiplier = 3.0\n"
    )


def _workdir(module):
    work = WORK / module.replace("/", "_").removesuffix(".py")
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in COPIED:
        shutil.copytree(ROOT / name, work / name, ignore=ignore)
    (work / "pyproject.toml").write_text(_config(module, TARGETS[module]))
    return work


def _statuses(work, module):
    """{mutant: status} from mutmut's record of the module's mutants."""
    from mutmut.stats import status_by_exit_code

    meta = json.loads((work / "mutants" / "drake_gnc" / f"{module}.meta").read_text())
    return {k: status_by_exit_code[v] for k, v in meta["exit_code_by_key"].items()}


def _flown():
    """maps/flat_rectangle flown once by the unmutated package, for tests/test_metrics."""
    out = WORK / "flown"
    if not (out / "log.npz").is_file():
        cmd = [sys.executable, "-m", "drake_gnc", "fly", "maps/flat_rectangle/mission.yaml"]
        subprocess.run([*cmd, "--out", str(out)], cwd=ROOT, check=True, capture_output=True)
    return out


def mutate(module, children):
    work = _workdir(module)
    t0 = time.perf_counter()
    run = subprocess.run(
        [sys.executable, "-m", "mutmut", "run", "--max-children", str(children)],
        cwd=work,
        capture_output=True,
        text=True,
        env=dict(os.environ, PYTHONDONTWRITEBYTECODE="1", DRAKE_GNC_FLOWN=str(_flown())),
    )
    wall = time.perf_counter() - t0
    if run.returncode != 0:
        tail = (run.stdout + run.stderr).strip().splitlines()[-5:]
        raise SystemExit(f"mutmut failed on {module}:\n" + "\n".join(tail))
    statuses = _statuses(work, module)
    survivors = sorted(k for k, s in statuses.items() if s != "killed" and s != "timeout")
    (work / "survivors.txt").write_text("".join(f"{k} {statuses[k]}\n" for k in survivors))
    counts = {s: list(statuses.values()).count(s) for s in set(statuses.values())}
    return wall, counts


def main(argv):
    modules = argv or list(TARGETS)
    unknown = [m for m in modules if m not in TARGETS]
    if unknown:
        raise SystemExit(f"error: not a mutation target: {', '.join(unknown)} (see TARGETS)")
    children = max(os.cpu_count() or 1, 1)
    shutil.rmtree(WORK / "flown", ignore_errors=True)  # flown again by this package
    print(f"{'module':>24} {'mutants':>8} {'killed':>7} {'survived':>9} {'no test':>8} "
          f"{'other':>6} {'kill rate':>10} {'wall s':>7}", flush=True)  # fmt: skip
    total = killed = 0
    for module in modules:
        wall, c = mutate(module, children)
        n = sum(c.values())
        k = c.get("killed", 0) + c.get("timeout", 0)
        other = n - k - c.get("survived", 0) - c.get("no tests", 0)
        total, killed = total + n, killed + k
        print(f"{module:>24} {n:>8} {k:>7} {c.get('survived', 0):>9} {c.get('no tests', 0):>8} "
              f"{other:>6} {k / max(n, 1):>10.1%} {wall:>7.0f}", flush=True)  # fmt: skip
    print(f"{'all':>24} {total:>8} {killed:>7} {'':>9} {'':>8} {'':>6} "
          f"{killed / max(total, 1):>10.1%}")  # fmt: skip
    print(f"survivors of each module: {WORK}/<module>/survivors.txt (mutmut show NAME there)")


if __name__ == "__main__":
    main(sys.argv[1:])
