"""Ctrl-C while Drake simulates or loads: caught between simulation chunks, or after the
import or numba's compile, never inside a system's callback, an extension module's
initialisation or the compiler (there, a KeyboardInterrupt in an LLVM callback is ignored and
leaves the compile broken: "no compiled object yet"). The systems compile when they are built,
inside `deferred_sigint`; the planner's functions compile where it first calls them, which
`hold_sigint_while_compiling` covers.

Python runs a signal handler at the next bytecode it executes; during `Simulator.AdvanceTo`
that is inside one of our systems' callbacks, called from C++, where a KeyboardInterrupt
comes back out of pybind11 as an unrelated TypeError. So while a simulation runs, SIGINT only
sets a flag, and the simulation loop raises KeyboardInterrupt between chunks (`check`), in
plain Python, where the atomic output folder cleans up as for any other exception.
"""

from __future__ import annotations

import functools
import signal
import threading
from contextlib import contextmanager

from numba.core import event as numba_event


@contextmanager
def deferred_sigint():
    """Hold SIGINT back for the block; yields `check()`, which raises KeyboardInterrupt once
    one has arrived. One still pending when the block ends is raised there. Off the main
    thread (where signals are not delivered) this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    caught = []

    def check():
        if caught:
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield check
    finally:
        signal.signal(signal.SIGINT, previous)
    check()


class _HoldWhileCompiling(numba_event.Listener):
    """SIGINT held back while numba compiles on the main thread (compiles nest: a function's
    compile compiles its callees), and sent again once the outermost compile is done, to the
    handler it would have met."""

    def __init__(self):
        self.depth, self.previous, self.caught = 0, None, False

    def on_start(self, event):
        if threading.current_thread() is not threading.main_thread():
            return
        if self.depth == 0:
            self.caught = False
            self.previous = signal.signal(signal.SIGINT, self._catch)
        self.depth += 1

    def on_end(self, event):
        if threading.current_thread() is not threading.main_thread():
            return
        self.depth -= 1
        if self.depth == 0:
            signal.signal(signal.SIGINT, self.previous)
            if self.caught:
                signal.raise_signal(signal.SIGINT)

    def _catch(self, signum, frame):
        self.caught = True


@functools.cache
def hold_sigint_while_compiling():
    """From now on, in this process, a Ctrl-C that comes while numba compiles on the main
    thread (a first run's planner, wherever it first calls a compiled function) takes effect
    once the compile is done."""
    numba_event.register("numba:compile", _HoldWhileCompiling())
