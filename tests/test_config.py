"""mission.yaml's validation in process (config.load_mission): each bad value refused as an
InputError naming its file and key, and the value just inside each limit accepted. The same
cases as a user meets them (exit 2, one line) are in test_cli."""

import shutil
from pathlib import Path

import pytest

from drake_gnc.config import load_mission
from drake_gnc.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
FLAT = ROOT / "maps" / "flat_rectangle"
BASE = "map: ogm.yaml\ndem: dem.tif\n"


def _mission(tmp_path, text):
    d = tmp_path / "sc"
    if not d.exists():
        shutil.copytree(FLAT, d)
    (d / "mission.yaml").write_text(text)
    return d / "mission.yaml"


@pytest.mark.parametrize(
    "text,key",
    [
        ("map: [ogm.yaml\n", "line 2"),
        (BASE + "altitude_agl: high\n", "altitude_agl"),
        (BASE + "altitude_agl: -2\n", "altitude_agl"),
        (BASE + "cruise_speed: 0\n", "cruise_speed"),
        (BASE + "colour: red\n", "colour"),
        (BASE + "trajectory: {s_velocity: -1}\n", "trajectory.s_velocity"),
        (BASE + "seed: 1.5\n", "seed"),
        ("dem: dem.tif\n", "map"),
        (BASE + "obstacles: [{x: 1, y: 2, radius: -0.3, height: 2}]\n", "obstacles[0].radius"),
        (BASE + "obstacles: [{x: 1, y: 2, height: 2}]\n", "obstacles[0].radius"),
        (BASE + "log: {rate: 0}\n", "log.rate"),
        (BASE + "log: {rate: fast}\n", "log.rate"),
        (BASE + "log: {rates: 50}\n", "log.rates"),
        (BASE + "verdict: {min_coverage: 1.01}\n", "verdict.min_coverage"),
        (BASE + "export: {max_items: 9}\n", "export.max_items"),
        (BASE + "export: {max_items: 65536}\n", "export.max_items"),
        (BASE + "export: {altitude_reference: sea}\n", "export.altitude_reference"),
        (BASE + "replanner: {detour: maybe}\n", "replanner.detour"),
    ],
)
def test_a_bad_value_is_refused_naming_its_key(tmp_path, text, key):
    path = _mission(tmp_path, text)
    with pytest.raises(InputError) as e:
        load_mission(path)
    assert e.value.key == key or key in str(e.value), (e.value.key, str(e.value))
    assert Path(e.value.file) == path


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
