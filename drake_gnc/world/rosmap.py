"""ROS map_server occupancy maps: the YAML (`image`, `resolution`, `origin`, `negate`,
`occupied_thresh`, `free_thresh`, `mode`) and its image, read with Pillow, as an
`OccupancyGrid`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError

from drake_gnc.errors import InputError
from drake_gnc.world.grid import OccupancyGrid


def _ros_key(data, file, key, kind):
    if key not in data:
        raise InputError(file, key, "missing")
    v = data[key]
    if kind == "number":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(file, key, f"expected a number, got {v!r}")
        return float(v)
    return v


def load_occupancy_map(yaml_path) -> OccupancyGrid:
    """Read a ROS map_server map: `image`, `resolution`, `origin`, `negate`, `occupied_thresh`,
    `free_thresh`, optional `mode` (trinary, scale or raw). Unknown cells are not free."""
    yaml_path = Path(yaml_path)
    try:
        data = yaml.safe_load(yaml_path.read_text())
    except OSError as e:
        raise InputError(yaml_path, "(file)", f"cannot read: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        raise InputError(yaml_path, "(file)", f"not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise InputError(yaml_path, "(top level)", "expected a mapping")
    known = {"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode"}
    for k in data:
        if k not in known:
            raise InputError(yaml_path, k, "unknown key of a ROS map")
    image = _ros_key(data, yaml_path, "image", "str")
    if not isinstance(image, str):
        raise InputError(yaml_path, "image", f"expected a file name, got {image!r}")
    res = _ros_key(data, yaml_path, "resolution", "number")
    if res <= 0:
        raise InputError(yaml_path, "resolution", "must be > 0")
    origin = data.get("origin")
    if (
        not isinstance(origin, list)
        or len(origin) != 3
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in origin)
    ):
        raise InputError(yaml_path, "origin", f"expected [x, y, yaw], got {origin!r}")
    if abs(origin[2]) > 1e-12:
        raise InputError(yaml_path, "origin", "a rotated map (yaw != 0) is not supported")
    negate = data.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise InputError(yaml_path, "negate", f"expected 0 or 1, got {negate!r}")
    occ_t = _ros_key(data, yaml_path, "occupied_thresh", "number")
    free_t = _ros_key(data, yaml_path, "free_thresh", "number")
    if not 0 <= free_t <= occ_t <= 1:
        raise InputError(yaml_path, "free_thresh", "need 0 <= free_thresh <= occupied_thresh <= 1")
    mode = data.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise InputError(yaml_path, "mode", f"expected trinary, scale or raw, got {mode!r}")
    img_path = yaml_path.parent / image
    try:
        with Image.open(img_path) as im:
            im.load()
            pixels = _grey_pixels(im)
    except FileNotFoundError:
        raise InputError(yaml_path, "image", f"file not found: {img_path}") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InputError(yaml_path, "image", f"not a readable image: {e}") from None
    if mode == "raw":
        free = pixels <= free_t * 100.0  # raw: the pixel value is the occupancy percentage
    else:
        # ROS: p = (255 - x) / 255 (x / 255 when negate); free if p < free_thresh.
        p = pixels / 255.0 if negate else (255.0 - pixels) / 255.0
        free = p < free_t
    # Image row 0 is the top of the map; our row 0 is the bottom.
    return OccupancyGrid(np.ascontiguousarray(free[::-1]), res, np.array(origin[:2], float))


def _grey_pixels(im):
    """Lightness 0-255 of each pixel as ROS map_server takes it (mean of colour channels)."""
    if im.mode in ("L", "P", "1", "I", "I;16", "F"):
        arr = np.asarray(im.convert("L") if im.mode in ("P", "1") else im, dtype=float)
        if im.mode.startswith("I;16") or im.mode == "I":
            arr = arr / 257.0
        return arr
    rgb = np.asarray(im.convert("RGB"), dtype=float)
    return rgb.mean(axis=2)
