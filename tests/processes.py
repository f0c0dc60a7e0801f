"""Separate processes the tests start: `drake-gnc` run as a user runs it (for tests that
signal it), and headless Chromium rendering our pages."""

import os
import shutil
import subprocess
import sys

import numpy as np
from PIL import Image

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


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


def _chromium(profile, size):
    return [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--enable-unsafe-swiftshader",
        "--use-angle=swiftshader",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--host-resolver-rules=MAP * ~NOTFOUND",  # offline: any network load would fail
        f"--user-data-dir={profile}",
        f"--window-size={size}",
    ]


def screenshot(page, png, size="1000,800"):
    """A headless, offline Chromium screenshot of `page` (RGB array)."""
    cmd = [
        *_chromium(png.parent / "chromium-profile", size),
        # No --virtual-time-budget: it renders every animation frame of the replay in software
        # (41 s idle, 175 s with both cores busy); the shot after the load already shows the scene.
        f"--screenshot={png}",
        page.as_uri(),
    ]
    subprocess.run(cmd, capture_output=True, timeout=180, check=True)
    return np.asarray(Image.open(png).convert("RGB")).astype(int)


def page_after(page, seconds, profile):
    """The DOM of `page` after `seconds` of its (virtual) time in headless, offline Chromium:
    what its scripts have made of it by then."""
    cmd = [
        *_chromium(profile, "800,600"),
        f"--virtual-time-budget={round(1e3 * seconds)}",
        "--dump-dom",
        page.as_uri(),
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, check=True).stdout
