"""drake_gnc: guidance, navigation and control of a vineyard-covering quadrotor in Drake.

The pipeline of Mokrane et al., Sensors 22 (2022) 8865, one subpackage a stage, in the order
the data flows (docs/architecture.md); a module imports its own floor or those below:

- `errors`, `signals`, `interrupts`, `math/`: the vocabulary every stage shares (the errors
  users see, the signals' layouts, Ctrl-C handling, rotations and small kernels);
- `world/`: the field as given (occupancy grid, DEM, vector fields, CRS, obstacles);
- `config`: mission.yaml as typed, validated configuration;
- `planning/`: ISOA coverage, way-points, the Riccati trajectory, sorties, the re-planner's
  math;
- `systems/`: the Drake LeafSystems (reference, re-planner, controller, plant, sensors,
  estimator, perception, air);
- `sim/`: the diagram, its simulation and the verdict's rules;
- `outputs/`: metrics, report, replay, exports and the files `plan` and `fly` write;
- `campaign/`: Monte Carlo campaigns on dask.distributed;
- `cli`: the `drake-gnc` command.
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
    file does: an edit to math/rotations.py would leave the controller's cached code calling
    the old rotate_to_body. So the folder is named by a digest of every source file of the
    package, in every subfolder, each with its path. Under $NUMBA_CACHE_DIR if set
    (processes started from this one inherit the folder), else in drake_gnc/__pycache__/numba,
    where older versions' are removed."""
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(here.rglob("*.py"), key=lambda p: p.relative_to(here).as_posix()):
        digest.update(path.relative_to(here).as_posix().encode() + b"\0" + path.read_bytes())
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
