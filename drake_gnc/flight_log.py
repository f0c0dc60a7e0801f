"""Where a flight's log goes as it flies: held in memory (a test's short flight) or streamed
to disk (`fly`: hours of flight in bounded memory), and written as `log.npz`.

A log is a mapping of arrays with one row per controller sample (diagram.collect_log's
keys). `Flight.run` hands it over a chunk (about a second) at a time; both sinks give back the
same mapping, the streamed one reading a key's file each time the key is asked for (not
memory maps: the pages of a map stay resident as it is read, and an hour's log would fill
the memory after all).
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.lib import format as npy

# The log's map-frame points: the simulation's local frame is shifted back for the file.
POINT_KEYS = ("position", "reference_position", "estimated_position", "filter_position")
_BLOCK_ROWS = 65_536  # rows copied at a time into log.npz


class MemoryLog:
    """The chunks in memory, joined on `result`."""

    def __init__(self):
        self._chunks = []

    def append(self, chunk: dict):
        self._chunks.append(chunk)

    def result(self) -> dict:
        if not self._chunks:
            return {}
        keys = self._chunks[0].keys()
        return {k: np.concatenate([c[k] for c in self._chunks]) for k in keys}


class StreamedLog:
    """Each key's rows appended to a raw file in `folder` as they come; `result` reads them
    back a key at a time (StoredLog), so reading a figure off an hour's log loads one key."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._layout = {}  # key -> (dtype, shape of a row)
        self.rows = 0

    def _file(self, key):
        return self.folder / f"{key}.bin"

    def append(self, chunk: dict):
        n = len(chunk["t"])
        if not self._layout:
            self._layout = {k: (np.asarray(v).dtype, np.shape(v)[1:]) for k, v in chunk.items()}
        if set(chunk) != set(self._layout):
            raise ValueError(f"a chunk's keys changed: {sorted(set(chunk) ^ set(self._layout))}")
        for k, v in chunk.items():
            dtype, row = self._layout[k]
            with open(self._file(k), "ab") as f:
                f.write(np.ascontiguousarray(v, dtype=dtype).tobytes())
        self.rows += n

    def result(self):
        if not self.rows:
            return {}
        return StoredLog({k: (self._file(k), *v) for k, v in self._layout.items()}, self.rows)


class StoredLog(Mapping):
    """A StreamedLog's keys, each read from its file when asked for (a fresh array)."""

    def __init__(self, files, rows):
        self._files, self.rows = files, rows  # key -> (path, dtype, shape of a row)

    def __getitem__(self, key):
        path, dtype, row = self._files[key]
        return np.fromfile(path, dtype=dtype).reshape(self.rows, *row)

    def __iter__(self):
        return iter(self._files)

    def __len__(self):
        return len(self._files)


def save_log(path, log, frame_origin=(0.0, 0.0, 0.0)):
    """log.npz (compressed): the time series at the controller's sample times, positions in
    the map frame. Written a key at a time, a block of rows at a time, so a log of any length
    (a StoredLog) passes through bounded memory; `np.load` reads it as any npz."""
    origin = np.asarray(frame_origin, float)
    # Deflate's fastest level: the noisy doubles of a log shrink little more at higher levels,
    # and an hour's log (a gigabyte raw) would take a minute to write.
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for key in log:
            value = np.asarray(log[key])
            header = {"descr": npy.dtype_to_descr(value.dtype), "fortran_order": False,
                      "shape": value.shape}  # fmt: skip
            with zf.open(f"{key}.npy", "w", force_zip64=True) as f:
                npy.write_array_header_2_0(f, header)
                for a in range(0, max(len(value), 1), _BLOCK_ROWS):
                    block = np.ascontiguousarray(value[a : a + _BLOCK_ROWS])
                    if key in POINT_KEYS:
                        block = block + origin
                    f.write(block.tobytes())
