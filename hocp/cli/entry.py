"""The ``hocp`` command's entry point (the console script, ``python -m hocp`` and
``python -m hocp.cli``).

The SIGINT/SIGTERM handlers are installed first, before numpy, CasADi or Dask are imported
(``import hocp`` is lazy), so an interrupt in the first second - while those imports run -
ends like any other: exit 130, "interrupted; no output written", no traceback.
"""
from __future__ import annotations

import os
import sys

# the early handlers are installed by hocp/__init__.py, which runs first (``python -m hocp``
# while it resolves its target; the console script ``hocp`` by its name)


def reap_children(timeout: float = 3.0) -> None:
    """End the processes this one started and left behind (Dask workers and nannies of an
    interrupted cluster start-up): SIGTERM, then SIGKILL after ``timeout`` seconds."""
    try:
        import psutil
    except ImportError:        # Dask is not installed either: no workers to end
        return
    try:
        kids = psutil.Process().children(recursive=True)
    except psutil.Error:
        return
    for k in kids:
        try:
            k.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(kids, timeout=timeout)
    for k in alive:
        try:
            k.kill()
        except psutil.Error:
            pass


def finish(code: int) -> None:
    """End the process with ``code`` once the outcome is decided: streams flushed, worker
    processes of an interrupted run ended, and no interpreter shutdown for a late signal to
    land in (CPython restores the default handlers there, so a Ctrl-C then would turn the
    decided exit code into death by SIGINT - and an import that saw a KeyboardInterrupt makes
    CPython exit by SIGINT too)."""
    if code == 130:
        reap_children()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):
            pass
    os._exit(code if isinstance(code, int) and 0 <= code < 256 else 1)


def entry(argv: list[str] | None = None) -> int:
    """The command with the handlers installed first; returns the exit code (:func:`run`
    then ends the process with it)."""
    code = 130
    _interrupt = None
    try:
        from hocp import _interrupt
        _interrupt.install_cli()
        _interrupt.check()         # a signal while the command was starting
        from hocp.cli.command import main
        code = main(argv, _installed=True)
    except KeyboardInterrupt:
        print("hocp: interrupted; no output written", file=sys.stderr)
    except BaseException as exc:  # noqa: BLE001 - an import failing under an interrupt
        if isinstance(exc, SystemExit) or _interrupt is None or not _interrupt.is_interrupt(exc):
            raise
        print("hocp: interrupted; no output written", file=sys.stderr)
    if _interrupt is not None:
        _interrupt.hold()          # the outcome is decided: a late signal changes nothing
    return code


def run() -> None:
    """The console script ``hocp ...``: runs the command and ends the process."""
    finish(entry())
