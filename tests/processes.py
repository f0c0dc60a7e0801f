"""`drake-gnc` run as a user runs it: a separate process, for tests that signal it."""

import os
import subprocess
import sys


def start_fly(mission, out, **env):
    """Start `python -m drake_gnc fly MISSION --out OUT`, its stderr unbuffered and piped, with
    `env` added to its environment."""
    return subprocess.Popen(
        [sys.executable, "-m", "drake_gnc", "fly", str(mission), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1", **env),
    )
