"""The ``hocp`` command's entry point (``python -m hocp`` and the console script).

It installs the SIGINT/SIGTERM handlers first, before numpy, CasADi or Dask are imported
(``import hocp`` is lazy), so an interrupt in the first second - while those imports run -
ends like any other: exit 130, "interrupted; no output written", no traceback.
"""
from __future__ import annotations

import os
import sys


def reap_children(timeout: float = 5.0) -> None:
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


def finish(code: int) -> int:
    """After an interrupt (130) exit at once with 130: no stray worker process, and no
    exit by SIGINT that CPython chooses when an import saw the KeyboardInterrupt; otherwise
    return ``code`` for ``sys.exit``."""
    if code != 130:
        return code
    reap_children()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):
            pass
    os._exit(130)


def entry(argv: list[str] | None = None) -> int:
    from hocp import _interrupt
    _interrupt.install_cli()
    code = 130
    try:
        from hocp.cli import main
        code = main(argv, _installed=True)
    except KeyboardInterrupt:
        print("hocp: interrupted; no output written", file=sys.stderr)
    except BaseException as exc:  # noqa: BLE001 - an import failing under an interrupt
        if isinstance(exc, SystemExit) or not _interrupt.is_interrupt(exc):
            raise
        print("hocp: interrupted; no output written", file=sys.stderr)
    _interrupt.hold()          # the outcome is decided: a late signal changes nothing
    return finish(code)


def run() -> None:
    """The console script: ``hocp ...``."""
    sys.exit(entry())


if __name__ == "__main__":
    run()
