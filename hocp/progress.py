"""Progress bars of a run: tqdm on a terminal, nothing otherwise.

A :class:`Progress` is what runs and studies receive as ``progress``: calling it,
``progress(n)``, advances the main bar (so any ``callable(n)`` still works where a
Progress is expected); :meth:`Progress.reset` sets the main bar's total and name, and
:meth:`Progress.sub` opens a nested bar (controllers of a target, optimiser restarts)
that closes when its ``with`` block ends. A disabled Progress (``enabled=False``, or
:func:`as_progress` of ``None``) does nothing at all, so studies call it unconditionally.

The CLI enables the bars only when both stdout and stderr are terminals and ``--quiet``
is not given (:func:`terminal_progress`).
"""
from __future__ import annotations

import sys
from typing import Callable, TextIO

__all__ = ["Progress", "as_progress", "terminal_progress", "on_terminal"]


class Progress:
    """A main tqdm bar plus nested bars; every method is a no-op when disabled."""

    def __init__(self, desc: str = "", *, total: int | None = None, unit: str = "unit",
                 enabled: bool = True, file: TextIO | None = None, _level: int = 0,
                 _callback: Callable[[int], None] | None = None):
        self.enabled, self.file, self._level = enabled, file or sys.stderr, _level
        self._callback = _callback
        self._bar = None
        self.count = 0
        if enabled and _callback is None:
            from tqdm import tqdm
            self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.file, position=_level,
                             leave=_level == 0, dynamic_ncols=True)

    def __call__(self, n: int = 1) -> None:
        self.count += n
        if self._callback is not None:
            self._callback(n)
        elif self._bar is not None:
            self._bar.update(n)

    def reset(self, total: int | None, desc: str | None = None, unit: str | None = None) -> None:
        """Start the main bar again with a new total (and name / unit)."""
        if self._bar is None:
            return
        self._bar.reset(total=total)
        if desc is not None:
            self._bar.set_description_str(desc)
        if unit is not None:
            self._bar.unit = unit

    def sub(self, desc: str, total: int | None = None, unit: str = "unit") -> "Progress":
        """A nested bar below this one (use as ``with progress.sub(...) as p: p(1)``)."""
        return Progress(desc, total=total, unit=unit, enabled=self.enabled and self._callback is None,
                        file=self.file, _level=self._level + 1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def as_progress(progress) -> Progress:
    """A Progress from what a caller passed: a Progress, a plain ``callable(n)``, or None."""
    if isinstance(progress, Progress):
        return progress
    if progress is None:
        return Progress(enabled=False)
    return Progress(enabled=False, _callback=progress)


def on_terminal(quiet: bool = False) -> bool:
    """Bars are shown only on a terminal (stdout and stderr both TTYs) and without --quiet."""
    return (not quiet and hasattr(sys.stdout, "isatty") and sys.stdout.isatty()
            and hasattr(sys.stderr, "isatty") and sys.stderr.isatty())


def terminal_progress(desc: str, total: int | None, unit: str, *, quiet: bool = False) -> Progress:
    """The CLI's progress: tqdm on stderr when :func:`on_terminal`, else disabled."""
    return Progress(desc, total=total, unit=unit, enabled=on_terminal(quiet))
