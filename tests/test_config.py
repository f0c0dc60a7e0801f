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
