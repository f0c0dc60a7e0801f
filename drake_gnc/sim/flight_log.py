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
_NPZ_ROWS = 65_536  # rows copied at a time into log.npz
BLOCK_ROWS = 1 << 18  # rows read at a time to compute figures (an hour's log is 1.8 M)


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
        return self.read(key, 0, self.rows)

    def read(self, key, a, b):
        """Rows a..b of a key, read alone from its file."""
        path, dtype, row = self._files[key]
        per_row = int(np.prod(row, dtype=int))
        count, offset = (b - a) * per_row, a * per_row * np.dtype(dtype).itemsize
        return np.fromfile(path, dtype=dtype, count=count, offset=offset).reshape(b - a, *row)

    def __iter__(self):
        return iter(self._files)

    def __len__(self):
        return len(self._files)


def length(log) -> int:
    """The rows of a log (a mapping of arrays, or a StoredLog)."""
    return log.rows if isinstance(log, StoredLog) else len(log["t"])


def read_rows(log, key, a, b):
    """Rows a..b of a log's key: from a StoredLog's file those alone, from arrays a slice."""
    return log.read(key, a, b) if isinstance(log, StoredLog) else np.asarray(log[key][a:b])


def take(log, key, index):
    """Rows `index` (increasing) of a log's key; from a StoredLog's file a block at a time."""
    index = np.asarray(index, int)
    if not isinstance(log, StoredLog):
        return np.asarray(log[key])[index]
    parts, size = [log.read(key, 0, 0)], BLOCK_ROWS
    for a in range(0, log.rows, size):
        mine = index[(index >= a) & (index < a + size)]
        if len(mine):
            parts.append(log.read(key, a, min(a + size, log.rows))[mine - a])
    return np.concatenate(parts)


def sortie_rows(log):
    """{sortie number: (first row, row past its last)} of a log in sorties (each sortie's rows
    are one run), read a block at a time; a log without sorties is sortie 1 throughout."""
    if "sortie" not in log:
        return {1: (0, length(log))}
    out = {}
    for a, r in blocks(log, ("sortie",)):
        number = r["sortie"]
        starts = np.r_[0, np.flatnonzero(np.diff(number)) + 1]
        for first, stop in zip(starts, np.r_[starts[1:], len(number)], strict=True):
            s = int(number[first])
            out[s] = (out.get(s, (a + first,))[0], a + stop)
    return out


def rows_at(log, times):
    """np.searchsorted(log["t"], times) clipped to the last row, for increasing times, read a
    block at a time: the first row at or after each time."""
    times = np.asarray(times, float)
    out = np.full(len(times), length(log) - 1)
    before = -np.inf  # the last time of the blocks already read
    for a, r in blocks(log, ("t",)):
        t = r["t"]
        mine = (times > before) & (times <= t[-1])
        out[mine] = a + np.searchsorted(t, times[mine])
        before = t[-1]
    return out


def blocks(log, keys, size=None):
    """(first row, {key: its block of rows}) over the whole log, `size` (default BLOCK_ROWS)
    rows at a time: the figures of a flight of any length in bounded memory."""
    n, size = length(log), size or BLOCK_ROWS
    for a in range(0, n, size):
        b = min(a + size, n)
        yield a, {k: read_rows(log, k, a, b) for k in keys}


def stored_rows(n, period_s, rate_hz=None):
    """The rows of an n-row log (one a controller sample, `period_s` apart) kept at `rate_hz`:
    every k-th from the first, k = round(1 / (rate_hz * period_s)) >= 1, and the last (the
    flight's end); all of them when rate_hz is None."""
    if n == 0:
        return np.arange(0)
    k = 1 if rate_hz is None else max(1, round(1.0 / (rate_hz * period_s)))
    rows = np.arange(0, n, k)
    return rows if rows[-1] == n - 1 else np.append(rows, n - 1)


def save_log(path, log, frame_origin=(0.0, 0.0, 0.0), rows=None):
    """log.npz (compressed): the time series at the controller's sample times (or at `rows`
    of them, increasing: stored_rows), positions in the map frame. Written a key at a time,
    a block of rows at a time, so a log of any length (a StoredLog) passes through bounded
    memory; `np.load` reads it as any npz."""
    origin = np.asarray(frame_origin, float)
    # Deflate's fastest level: the noisy doubles of a log shrink little more at higher levels,
    # and an hour's log (a gigabyte raw) would take a minute to write.
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        total = length(log) if log else 0
        n = total if rows is None else len(rows)
        for key in log:
            first = read_rows(log, key, 0, 1)
            header = {"descr": npy.dtype_to_descr(first.dtype), "fortran_order": False,
                      "shape": (n, *first.shape[1:])}  # fmt: skip
            with zf.open(f"{key}.npy", "w", force_zip64=True) as f:
                npy.write_array_header_2_0(f, header)
                for a in range(0, n, _NPZ_ROWS):
                    b = min(a + _NPZ_ROWS, n)
                    block = read_rows(log, key, a, b) if rows is None else take(log, key, rows[a:b])
                    block = np.ascontiguousarray(block)
                    if key in POINT_KEYS:
                        block = block + origin
                    f.write(block.tobytes())
