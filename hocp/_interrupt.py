"""Interrupts that land inside a CasADi solve.

CasADi catches a ``KeyboardInterrupt`` raised while IPOPT runs and returns the status
``NonIpopt_Exception_Thrown`` instead, so Ctrl-C (or the CLI's SIGTERM, which raises the
same exception) would be turned into an ordinary failed solve and the run would go on.
Every IPOPT call in hocp therefore runs under :func:`guard`: while it runs, SIGINT records
itself before raising, and once the solve returns, a recorded interrupt is raised again.
The CLI's SIGTERM handler records itself the same way (:func:`terminate`).
"""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

_requested = False


def _record(signum, frame):
    global _requested
    _requested = True
    raise KeyboardInterrupt


#: SIGTERM handler of the CLI: the same clean-up as Ctrl-C, and never lost in a solve
terminate = _record


def requested() -> bool:
    return _requested


def reset() -> None:
    global _requested
    _requested = False


def check() -> None:
    """Raise ``KeyboardInterrupt`` if an interrupt arrived and was swallowed by a solver
    (the record is consumed: the next solve starts clean)."""
    if _requested:
        reset()
        raise KeyboardInterrupt


@contextmanager
def guard():
    """Run a CasADi solve so that an interrupt during it is raised after it returns."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGINT) if main else None
    if main:
        signal.signal(signal.SIGINT, _record)
    try:
        yield
    except KeyboardInterrupt:       # it got out by itself: nothing left to re-raise later
        reset()
        raise
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    check()
