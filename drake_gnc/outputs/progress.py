"""The terminal's progress bars, drawn by tqdm: redrawn in place on a terminal; in a log file
(stderr not a terminal) a line at most every LOG_INTERVAL_S of wall time, plain ASCII."""

from __future__ import annotations

import sys

from tqdm import tqdm

LOG_INTERVAL_S = 15.0
# No refresher thread: a bar is drawn only when its owner calls it (and closed by it before
# the command's last line, which a late redraw would otherwise follow).
tqdm.monitor_interval = 0


def _bar(total, stream, bar_format, postfix, initial=0):
    tty = stream.isatty()
    return tqdm(
        total=total,
        initial=initial,
        file=stream,
        bar_format=bar_format,
        postfix=postfix,
        mininterval=0.1 if tty else LOG_INTERVAL_S,
        ascii=not tty,
        dynamic_ncols=tty,
        ncols=None if tty else 100,
    )


class ProgressBar:
    """A flight's bar: simulated time of the flight, its real-time factor and the time left
    (called by the simulation with t and t_end, s of flight, and the wall time, s; the end
    may move, a detour's). Its owner closes it when the flight is over."""

    def __init__(self, stream=sys.stderr):
        self.stream, self._bar = stream, None

    def __call__(self, t, t_end, wall):
        if self._bar is None:
            fmt = "{l_bar}{bar}| t {n:.1f}/{total:.1f} s{postfix}  left {remaining}"
            self._bar = _bar(t_end, self.stream, fmt, "RTF     -")
        self._bar.total = t_end  # a detour moves the end
        rtf = t / wall if wall > 0 else float("inf")
        self._bar.set_postfix_str(f"RTF {rtf:5.1f}", refresh=False)
        self._bar.update(min(t, t_end) - self._bar.n)  # past its total tqdm drops the total

    def close(self):
        """The bar's last state and a newline (before the command's own last line)."""
        if self._bar is not None:
            self._bar.close()


class CampaignProgress:
    """A campaign's bar: runs done (this command's and those on disk before) and failed, of
    all, and the time left (called with done, failed, done in this command, to do in it)."""

    def __init__(self, total, stream=sys.stderr):
        self.total, self.stream, self._bar = total, stream, None

    def __call__(self, done, failed, todo_done, todo):
        if self._bar is None:
            fmt = "{l_bar}{bar}| runs {n_fmt}/{total_fmt}{postfix}  left {remaining}"
            self._bar = _bar(self.total, self.stream, fmt, "failed 0", initial=done - todo_done)
        self._bar.set_postfix_str(f"failed {failed}", refresh=False)
        self._bar.update(min(done, self.total) - self._bar.n)
        if done >= self.total:
            self.close()

    def close(self):
        """The bar's last state and a newline (before the command's own last line)."""
        if self._bar is not None:
            self._bar.close()
