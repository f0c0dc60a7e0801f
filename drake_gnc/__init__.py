"""drake_gnc: guidance, navigation and control of a vineyard-covering quadrotor in Drake.

The pipeline follows Mokrane et al., Sensors 22 (2022) 8865, one module a stage:
terrain (maps) -> coverage (ISOA) -> waypoints -> riccati (min-snap LQR) -> replanner (APF)
-> controller (vector-measurement SE(3)) -> plant + sensors -> diagram -> report.
"""

import hashlib
import os
import shutil
import sys
from pathlib import Path

__version__ = "0.1.0"


def _numba_cache_dir():
    """numba's on-disk cache, one folder per version of this package's sources. numba drops
    a cached function when its own file changes, not when a function it calls from another
    file does: an edit to sensors.py would leave the controller's cached code calling the old
    rotate_to_body. Under $NUMBA_CACHE_DIR if set (processes started from this one inherit
    the folder), else in drake_gnc/__pycache__/numba, where older versions' are removed."""
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(here.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    name = digest.hexdigest()[:16]
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given and Path(given).name == name:
        return Path(given)
    if given:
        return Path(given) / name
    base = here / "__pycache__" / "numba"
    if base.is_dir():
        for old in base.iterdir():
            if old.name != name:
                shutil.rmtree(old, ignore_errors=True)
    return base / name


os.environ["NUMBA_CACHE_DIR"] = str(_numba_cache_dir())
if "numba" in sys.modules:  # imported before us: it has read the variable already
    sys.modules["numba"].config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
