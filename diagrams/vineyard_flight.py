"""Fly one scenario end to end: `python diagrams/vineyard_flight.py MISSION.yaml [--out DIR]
[--seed N]`, the same code as `drake-gnc fly` (DIR defaults to reports/<scenario>)."""

import sys
from pathlib import Path

from drake_gnc.cli import main

if __name__ == "__main__":
    args = sys.argv[1:]
    if args and "--out" not in args:
        args += ["--out", str(Path("reports") / Path(args[0]).resolve().parent.name)]
    sys.exit(main(["fly", *args]))
