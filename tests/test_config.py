"""mission.yaml's validation in process (config.load_mission): each bad value refused as an
InputError naming its file and key, and the value just inside each limit accepted. The same
cases as a user meets them (exit 2, one line) are in test_cli."""

import shutil
from pathlib import Path

import pytest
from bad_missions import BAD_VALUES, BASE

from drake_gnc.config import load_mission
from drake_gnc.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
FLAT = ROOT / "maps" / "flat_rectangle"


def _mission(tmp_path, text):
    d = tmp_path / "sc"
    if not d.exists():
        shutil.copytree(FLAT, d)
    (d / "mission.yaml").write_text(text)
    return d / "mission.yaml"


@pytest.mark.parametrize("text,key", BAD_VALUES)
def test_a_bad_value_is_refused_naming_its_key(tmp_path, text, key):
    path = _mission(tmp_path, text)
    with pytest.raises(InputError) as e:
        load_mission(path)
    assert (e.value.key, Path(e.value.file)) == (key, path), str(e.value)
    assert isinstance(e.value.message, str) and e.value.message


@pytest.mark.parametrize(
    "text",
    [
        BASE + "export: {max_items: 10}\n",
        BASE + "export: {max_items: 65535}\n",
        BASE + "verdict: {min_coverage: 1.0}\n",
        BASE + "verdict: {min_coverage: 0.0}\n",
        BASE + "export: {altitude_reference: terrain}\n",
        BASE + "replanner: {detour: none}\n",
        BASE + "log: {rate: 50.0}\n",
    ],
)
def test_the_value_at_each_limit_is_accepted(tmp_path, text):
    load_mission(_mission(tmp_path, text))


# Each rule of mission.yaml at its threshold: the value just past it refused, naming the
# mission file and the key exactly, with a message; the value at it (or just inside) taken
# as given. The limits are the documented ones (README's file formats, docs/contracts.md,
# the sections' docstrings): physical (a mass, a gain, a period > 0), the airframe's
# (four rotors lift 1.2 x its weight), the clocks' (whole ticks of the 500 Hz controller).
HOVER_MARGIN_N = 1.2 * 4.34 * 9.81 / 4.0  # each rotor's least top thrust: 12.77262 N
REALISTIC = BASE + "sensors: {model: realistic, "
REFUSED = [
    (BASE + "altitude_agl: .nan\n", "altitude_agl"),
    (BASE + "altitude_agl: .inf\n", "altitude_agl"),
    (BASE + "trajectory: 5\n", "trajectory."),
    (BASE + "vehicle: {mass: 4.34, wings: 2}\n", "vehicle.wings"),
    (BASE + "export: {max_items: true}\n", "export.max_items"),
    (BASE + "export: {max_items: 100.0}\n", "export.max_items"),
    (BASE + "vehicle: {inertia: [0.1, 0.1]}\n", "vehicle.inertia"),
    (BASE + "vehicle: {inertia: [0.1, 0.1, x]}\n", "vehicle.inertia[2]"),
    (BASE + "vehicle: {inertia: [0.0, 0.0845, 0.1377]}\n", "vehicle.inertia"),
    (BASE + f"vehicle: {{rotor_max_thrust: {HOVER_MARGIN_N - 1e-4:.5f}}}\n",
     "vehicle.rotor_max_thrust"),
    (BASE + "vehicle: {mass: 5.0, rotor_max_thrust: 14.7}\n", "vehicle.rotor_max_thrust"),
    (BASE + "vehicle: {mass: 5.0, gravity: 10.0, rotor_max_thrust: 15.0}\n",  # exactly 1.2 W
     "vehicle.rotor_max_thrust"),
    (BASE + "vehicle: {motor_time_constant: 0.000499}\n", "vehicle.motor_time_constant"),
    (BASE + "vehicle: {rotor_drag: [-0.1, 0.4, 0.1]}\n", "vehicle.rotor_drag"),
    (BASE + "controller: {rho: [0.0, 150.0]}\n", "controller.rho"),
    (BASE + "controller: {k_omega: [40.0, 0.0, 12.0]}\n", "controller.k_omega"),
    (BASE + "sensors: {model: fancy}\n", "sensors.model"),
    (BASE + "sensors: {magnetic_direction: [0.0, 0.0, 0.0]}\n", "sensors.magnetic_direction"),
    (BASE + "sensors: {gravity_direction: [0.0, 0.0, 0.0]}\n", "sensors.gravity_direction"),
    (BASE + "sensors: {magnetic_direction: [0.14072, 0.0, -0.9901]}\n",
     "sensors.magnetic_direction"),
    (BASE + "replanner: {range_rate: 30.0}\n", "replanner.range_rate"),
    (BASE + "replanner: {range_rate: 1000.0}\n", "replanner.range_rate"),
    (BASE + "wind: {rate: 300.0}\n", "wind.rate"),
    (REALISTIC + "gnss_rate: 30.0}\n", "sensors.gnss_rate"),
    (REALISTIC + "gnss_rate: 1000.0}\n", "sensors.gnss_rate"),
    (REALISTIC + "lidar_rate: 30.0}\n", "sensors.lidar_rate"),
    (REALISTIC + "lidar_channels: 8.5}\n", "sensors.lidar_channels"),
    (REALISTIC + "gnss_latency: 0.003}\n", "sensors.gnss_latency"),
    (REALISTIC + "gnss_rate: 10.0, gnss_latency: 0.1}\n", "sensors.gnss_latency"),
    (REALISTIC + "gnss_rate: 10.0}\ncontroller: {attitude_filter: mahony}\n",
     "controller.attitude_filter"),
    (BASE + "pointing_target: [1.0, 2.0]\n", "pointing_target"),
    (BASE + "seed: -1\n", "seed"),
    (BASE + "seed: true\n", "seed"),
    (BASE + "obstacles: {x: 1}\n", "obstacles"),
    (BASE + "obstacles: [5]\n", "obstacles[0]"),
    (BASE + "obstacles: [{x: 1, y: 2, radius: 0.3, height: 2, colour: red}]\n",
     "obstacles[0].colour"),
    (BASE + "obstacles: [{x: one, y: 2, radius: 0.3, height: 2}]\n", "obstacles[0].x"),
    (BASE + "obstacles: [{x: 1, y: 2, radius: 0.3, height: 0}]\n", "obstacles[0].height"),
    (BASE + "crs: EPSG:32632\norigin_lla: [45.0, 8.0, 200.0]\n", "origin_lla"),
    (BASE + "crs: ''\n", "crs"),
    (BASE + "crs: 32632\n", "crs"),
    (BASE + "origin_lla: [45.0, 8.0]\n", "origin_lla"),
    (BASE + "origin_lla: [90.0, 8.0, 0.0]\n", "origin_lla[0]"),
    (BASE + "origin_lla: [-90.0, 8.0, 0.0]\n", "origin_lla[0]"),
    (BASE + "origin_lla: [45.0, 180.000001, 0.0]\n", "origin_lla[1]"),
    (BASE + "origin_lla: [45.0, -180.000001, 0.0]\n", "origin_lla[1]"),
    (BASE + "field: rows.geojson\n", "field"),
    (BASE + "dem: 5\n", "dem"),
    (BASE + "dem: ''\n", "dem"),
    (BASE + "endurance: 0\n", "endurance"),
    (BASE + "endurance: fast\n", "endurance"),
    (BASE + "home: [1.0]\n", "home"),
]  # fmt: skip


@pytest.mark.parametrize("text,key", REFUSED)
def test_each_rule_refuses_just_past_its_limit_naming_file_and_key(tmp_path, text, key):
    path = _mission(tmp_path, text)
    with pytest.raises(InputError) as e:
        load_mission(path)
    assert (e.value.key, Path(e.value.file)) == (key, path), str(e.value)
    assert isinstance(e.value.message, str) and e.value.message


ACCEPTED = [  # (text, what the mission then holds)
    (BASE + f"vehicle: {{rotor_max_thrust: {HOVER_MARGIN_N + 1e-4:.5f}}}\n",
     lambda m: m.vehicle.rotor_max_thrust_n == pytest.approx(HOVER_MARGIN_N, abs=2e-4)),
    (BASE + "vehicle: {motor_time_constant: 0.0005}\n",
     lambda m: m.vehicle.motor_time_constant_s == 0.0005),
    (BASE + "vehicle: {inertia: [0.09, 0.09, 0.15], rotor_drag: [0, 0, 0]}\n",
     lambda m: (m.vehicle.inertia_kg_m2, m.vehicle.rotor_drag_n_s_m)
     == ((0.09, 0.09, 0.15), (0.0, 0.0, 0.0))),
    (BASE + "controller: {rho: [0.5, 150.0], k_omega: [0.5, 40.0, 12.0]}\n",
     lambda m: (m.controller.rho, m.controller.k_omega) == ((0.5, 150.0), (0.5, 40.0, 12.0))),
    (BASE + "sensors: {magnetic_direction: [0.14213, 0.0, -0.9899]}\n",
     lambda m: m.sensors.magnetic_direction == (0.14213, 0.0, -0.9899)),
    (BASE + "replanner: {range_rate: 500.0}\nwind: {rate: 500.0}\n",
     lambda m: (m.replanner.range_rate_hz, m.wind.rate_hz) == (500.0, 500.0)),
    (BASE + "sensors: {lidar_rate: 30.0, gnss_rate: 30.0}\n",  # the paper's sensors use neither
     lambda m: m.sensors.lidar_rate_hz == 30.0),
    (REALISTIC + "gnss_rate: 500.0, gnss_latency: 0.0}\n",
     lambda m: (m.sensors.gnss_rate_hz, m.controller.attitude_filter) == (500.0, "ekf")),
    (REALISTIC + "gnss_rate: 10.0, gnss_latency: 0.098, lidar_channels: 16}\n",
     lambda m: (m.sensors.gnss_latency_s, m.sensors.lidar_channels) == (0.098, 16.0)),
    (REALISTIC + "gnss_rate: 10.0}\ncontroller: {attitude_filter: ekf, k_i: 5.0}\n",
     lambda m: (m.controller.attitude_filter, m.controller.k_i) == ("ekf", 5.0)),
    (BASE + "pointing_target: [1, 2, 3]\nseed: 0\n",
     lambda m: (m.pointing_target, m.seed) == ((1.0, 2.0, 3.0), 0)),
    (BASE + "seed: 7\n", lambda m: m.seed == 7 and m.with_seed(9).seed == 9),
    (BASE + "pointing_target: centroid\n", lambda m: m.pointing_target == "centroid"),
    (BASE + "sensors: {gravity_direction: [0, 0, 2], magnetic_direction: [0.28426, 0, -1.9798]}\n",
     lambda m: m.sensors.magnetic_direction == (0.28426, 0.0, -1.9798)),  # 0.9899 once unit
    (BASE + "obstacles: [{x: 1, y: 2, radius: 0.01, height: 0.5}]\n",
     lambda m: [(o.x, o.y, o.radius, o.height) for o in m.obstacles] == [(1, 2, 0.01, 0.5)]),
    (BASE + "crs: EPSG:32632\n", lambda m: m.crs == "EPSG:32632" and m.origin_lla is None),
    (BASE + "origin_lla: [89.9, -180.0, 12.5]\n", lambda m: m.origin_lla == (89.9, -180.0, 12.5)),
    (BASE + "origin_lla: [-89.9, 180.0, 0]\n", lambda m: m.origin_lla == (-89.9, 180.0, 0.0)),
    (BASE + "endurance: 0.5\nhome: [1, 2]\n",
     lambda m: (m.endurance_s, m.home, m.sorties) == (0.5, (1.0, 2.0), True)),
    (BASE + "dem: null\n", lambda m: m.dem is None and m.map.name == "ogm.yaml"),
    (BASE, lambda m: (m.map, m.dem) == (m.path.parent / "ogm.yaml", m.path.parent / "dem.tif")),
]  # fmt: skip


@pytest.mark.parametrize("case", range(len(ACCEPTED)))
def test_each_rule_takes_the_value_at_its_limit_as_given(tmp_path, case):
    text, holds = ACCEPTED[case]
    mission = load_mission(_mission(tmp_path, text))
    assert holds(mission), text


@pytest.mark.parametrize(
    "text,k_i",
    [
        (BASE, 0.0),  # the paper's world: its controller, no integral action
        (BASE + "wind: {mean: [1.0, 0.0, 0.0]}\n", 40.0),  # in air: docs/controller.md
        (BASE + "wind: {mean: [1.0, 0.0, 0.0]}\ncontroller: {k_i: 0.0}\n", 0.0),  # as given
        (BASE + "wind: {mean: [1.0, 0.0, 0.0]}\ncontroller: {k_v: 30.0}\n", 40.0),
        (REALISTIC + "gnss_rate: 10.0}\n", 40.0),  # mass error and rotor lag: also on
        (REALISTIC + "gnss_rate: 10.0}\ncontroller: {k_i: 12.5}\n", 12.5),
    ],
)
def test_integral_action_is_on_by_default_in_air_and_in_the_realistic_world(tmp_path, text, k_i):
    mission = load_mission(_mission(tmp_path, text))
    assert mission.controller.k_i == k_i
    assert mission.controller.k_x == 70.0  # the rest of the section kept


def test_a_missing_unreadable_or_shapeless_file_is_refused_naming_it(tmp_path):
    """The mission file itself: absent, not YAML (the line named), not a mapping, no map."""
    cases = [
        (None, "(file)", "cannot read"),
        ("map: [ogm.yaml\n", "line 2", "not valid YAML"),
        ("- map: ogm.yaml\n", "(top level)", "expected a mapping"),
        ("dem: dem.tif\n", "map", "missing"),
        (BASE + "obstacles: [{x: 1, y: 2, radius: 0.3}]\n", "obstacles[0].height", "missing"),
    ]
    for k, (text, key, says) in enumerate(cases):
        path = tmp_path / f"m{k}" / "mission.yaml" if text is None else _mission(tmp_path, text)
        with pytest.raises(InputError) as e:
            load_mission(path)
        assert (e.value.key, Path(e.value.file)) == (key, path)
        assert says in e.value.message, e.value.message


@pytest.mark.parametrize(
    "text,says",
    [
        (BASE + "cruise_speed: 0\n", "must be > 0.0"),  # an open bound
        (BASE + "safety_radius: -0.1\n", "must be >= 0.0"),  # a closed one
        (BASE + "verdict: {min_coverage: 1.01}\n", "must be <= 1.0"),
        # the figures the user needs: each rotor's least top thrust, the control period
        (BASE + "vehicle: {rotor_max_thrust: 12.0}\n", f"need over {HOVER_MARGIN_N:.1f} N each"),
        (BASE + "vehicle: {motor_time_constant: 0.0001}\n", "control period (2 ms)"),
    ],
)
def test_a_refusal_says_the_limit(tmp_path, text, says):
    with pytest.raises(InputError) as e:
        load_mission(_mission(tmp_path, text))
    assert says in e.value.message, e.value.message
