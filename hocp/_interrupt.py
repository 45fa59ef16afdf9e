"""Interrupts (SIGINT, SIGTERM) that end a run cleanly, wherever they land.

CasADi catches a ``KeyboardInterrupt`` raised while IPOPT runs and returns the status
``NonIpopt_Exception_Thrown`` instead; a ``KeyboardInterrupt`` raised while a CasADi
Function call returns becomes a ``SystemError`` ("returned a result with an exception
set", caused by the ``KeyboardInterrupt``). So an interrupt is never trusted to propagate
by itself: the handler first *records* it, and :func:`check` - called in every long Python
loop (rollouts and steps, trajectory-optimisation and iLQR iterations, study targets, work
units) - raises it again. :func:`is_interrupt` tells whether an exception came from one.

Two modes:

- library (default): :func:`guard` installs the recording handler for SIGINT around an
  IPOPT solve only; a recorded interrupt is raised once and then consumed, so the next
  solve (the next notebook cell) starts clean.
- command line (:func:`install_cli`, done by ``hocp``'s entry point before any heavy import):
  SIGINT and SIGTERM both record and raise ``KeyboardInterrupt`` - the *first* signal only.
  Later signals (a double Ctrl-C) are recorded but raise nothing, so the clean-up that the
  first one started (temporary directories, the Dask cluster) is never cut short; every
  :func:`check` raises again while the record stands.

:func:`deferred` is a critical section (the final rename of an output directory): signals
arriving in it are recorded and act only when the caller looks at :func:`requested`.
"""
from __future__ import annotations

import signal
import threading

__all__ = ["check", "requested", "reset", "guard", "deferred", "install_cli", "uninstall_cli",
           "is_interrupt", "hold"]

_requested = False      # a signal arrived (and was not consumed by a library-mode check)
_raised = False         # command line: the KeyboardInterrupt of this run was raised already
_deferred = 0           # depth of deferred() sections (and hold())
_cli = False            # install_cli() is in effect
_saved: dict = {}       # the handlers install_cli() replaced
SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _record(signum, frame):
    global _requested, _raised
    _requested = True
    if _deferred or (_cli and _raised):
        return
    _raised = True
    raise KeyboardInterrupt


def requested() -> bool:
    """Whether an interrupt arrived (and, in library mode, has not been consumed)."""
    return _requested


def reset() -> None:
    global _requested, _raised
    _requested = False
    _raised = False


def check() -> None:
    """Raise ``KeyboardInterrupt`` if an interrupt arrived, also one a solver swallowed.
    Cheap (a global read): call it in every loop that may run for more than ~0.1 s.
    In library mode the record is consumed (the next solve starts clean); on the command
    line it stands, so every later check raises again. Nothing is raised inside
    :func:`deferred`."""
    if _requested and not _deferred:
        if not _cli:
            reset()
        raise KeyboardInterrupt


def is_interrupt(exc: BaseException | None) -> bool:
    """True for a ``KeyboardInterrupt``, or an exception caused by one (CasADi's
    ``SystemError``), or any exception while an interrupt is recorded."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return _requested


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def install_cli() -> None:
    """Command-line mode: SIGINT and SIGTERM record and raise KeyboardInterrupt once. Called
    first thing by the entry point (before numpy, CasADi, Dask are imported) and again by
    :func:`hocp.cli.main`; the replaced handlers are restored by :func:`uninstall_cli`.
    A SIGINT that the parent ignored (a background job of a script) is handled too: hocp
    promises the same clean exit 130 for every interrupt."""
    global _cli
    if not _main_thread():
        return
    if not _cli:
        for s in SIGNALS:
            _saved[s] = signal.getsignal(s)
    _cli = True
    reset()
    for s in SIGNALS:
        signal.signal(s, _record)
    import hocp
    if hocp._EARLY:             # arrived while the command was starting: the next check raises
        global _requested, _raised
        _requested = _raised = True


def uninstall_cli() -> None:
    """Leave command-line mode (``hocp.cli.main`` called in process, e.g. by tests)."""
    global _cli, _deferred
    if not _cli or not _main_thread():
        return
    for s in SIGNALS:
        prev = _saved.pop(s, signal.SIG_DFL)
        signal.signal(s, prev if prev is not None else signal.SIG_DFL)
    _cli = False
    _deferred = 0
    reset()


def hold() -> None:
    """From now on signals are recorded only (the results are in place: the run is over)."""
    global _deferred
    _deferred += 1


class _Recording:
    """Base of :class:`deferred` and :class:`guard`: for the section's duration, SIGINT goes
    to the recording handler (main thread only, and only when another handler is in place;
    ``library_only``: not on the command line, whose handlers record already)."""

    library_only = False

    def __enter__(self):
        self.own = (_main_thread() and not (self.library_only and _cli)
                    and signal.getsignal(signal.SIGINT) is not _record)
        self.previous = signal.getsignal(signal.SIGINT) if self.own else None
        self._enter()
        if self.own:
            signal.signal(signal.SIGINT, _record)
        return self

    def __exit__(self, typ, exc, tb):
        if self.own:
            signal.signal(signal.SIGINT, self.previous)
        return self._exit(typ)

    def _enter(self) -> None:
        pass


class deferred(_Recording):
    """A critical section (``with deferred(): ...``): a signal arriving inside it raises
    nothing (it is recorded; look at :func:`requested` afterwards). In library mode the
    recording handler is installed for SIGINT for the section's duration and a recorded
    interrupt is raised at its end. (A class, not contextlib: this module is imported in
    the command's first milliseconds.)"""

    library_only = True

    def _enter(self) -> None:
        global _deferred
        _deferred += 1

    def _exit(self, typ) -> bool:
        global _deferred
        _deferred -= 1
        if self.own and typ is None:
            check()
        return False


class guard(_Recording):
    """Run a CasADi solve (``with guard(): ...``) so that an interrupt during it is raised
    after it returns."""

    def _exit(self, typ) -> bool:
        if typ is not None and issubclass(typ, KeyboardInterrupt):
            if not _cli:        # it got out by itself: nothing left to re-raise later
                reset()
            return False
        if typ is None:
            check()
        return False
