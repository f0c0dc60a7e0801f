"""Ctrl-C while Drake simulates or loads: caught between simulation chunks, or after the
import or numba's compile, never inside a system's callback, an extension module's
initialisation or the compiler (there, a KeyboardInterrupt in an LLVM callback is ignored and
leaves the compile broken: "no compiled object yet"). The systems compile when they are built,
inside `deferred_sigint`; the planner's functions compile or load where it first calls them,
so `plan` and `fly` plan inside it too (a Ctrl-C then takes effect once the plan is made).

Python runs a signal handler at the next bytecode it executes; during `Simulator.AdvanceTo`
that is inside one of our systems' callbacks, called from C++, where a KeyboardInterrupt
comes back out of pybind11 as an unrelated TypeError. So while a simulation runs, SIGINT only
sets a flag, and the simulation loop raises KeyboardInterrupt between chunks (`check`), in
plain Python, where the atomic output folder cleans up as for any other exception.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager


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
