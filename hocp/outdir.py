"""Output directories of ``hocp run`` and ``hocp sweep``: checked before computing, written
whole or not at all, never deleting data that is not hocp's.

:class:`OutputDir` checks ``--out`` before anything is computed (:meth:`OutputDir.check`,
every refusal a :class:`~hocp.errors.SpecError` on ``--out``, exit 2) and writes it at the
end (:meth:`OutputDir.write`): into a temporary sibling ``.NAME.XXXXXXXX``, then renamed into
place with signals deferred, so an interrupt leaves either the old state or the complete new
one - never a mixture, never a temporary directory.

The rules (the same before computing and again just before the rename):

- ``--out ''``, a path that is the filesystem root, the current directory or one of its
  parents (``.``, ``..``, ``/``), or a directory holding the spec file itself (``--out``
  equal to the spec's directory) is refused, with or without ``--force``.
- a symbolic link at ``--out`` (dangling or not) is refused: hocp neither follows nor
  replaces links (give the link's target, or a new name).
- an existing non-directory (a file) is refused, with or without ``--force``.
- an existing directory is refused without ``--force``; with ``--force`` it is replaced only
  if it is a hocp output directory (``summary.json`` in it, or ``marker``) or empty -
  ``--force`` never deletes someone else's data.
- the nearest existing ancestor must be a directory hocp can create entries in (probed by
  creating and removing the temporary directory): an unwritable destination is exit 2 at
  once, before any computation. Missing parents are created at the end (and removed again
  if the write fails).
- if ``--out`` appeared (or changed so that it is no longer replaceable) while hocp ran, it
  is left untouched and the finished results are written to the first free sibling
  ``NAME.1``, ``NAME.2``, ... instead; :meth:`OutputDir.write` then raises
  :class:`OutputMoved` (the CLI: a message naming both, exit 2).

Permissions follow the user's umask: the run directory and every file in it get the modes a
plain ``mkdir`` / ``open`` would give (0o777 / 0o666 less the umask: 755 / 644 under umask
022, 700 / 600 under 077). :func:`temp_dir` and :func:`temp_file` are ``tempfile.mkdtemp`` /
``mkstemp`` without their fixed 0o700 / 0o600 modes, which the final rename would otherwise
carry into place; files are written whole under a temporary name and renamed
(:func:`write_atomic`).
"""
from __future__ import annotations

import os
import secrets
import shutil
import time
from pathlib import Path
from typing import Callable

from . import _interrupt
from .errors import SpecError

__all__ = ["OutputDir", "OutputMoved", "is_hocp_dir", "temp_dir", "temp_file", "write_atomic"]

#: the environment variable of a test hook: seconds to pause inside the final rename
PAUSE_ENV = "HOCP_TEST_PAUSE_AT_SWAP"
MAX_SIBLINGS = 999
_TEMP_TRIES = 100


def _temp_names(prefix: str, suffix: str, folder):
    for _ in range(_TEMP_TRIES):
        yield Path(folder) / f"{prefix}{secrets.token_hex(4)}{suffix}"


def temp_dir(prefix: str, folder) -> Path:
    """A new empty directory ``folder/PREFIXxxxxxxxx`` created with mode 0o777 less the umask
    (``tempfile.mkdtemp`` always makes it 0o700)."""
    for p in _temp_names(prefix, "", folder):
        try:
            os.mkdir(p, 0o777)
        except FileExistsError:
            continue
        return p
    raise FileExistsError(f"no free temporary name {prefix}... in {folder} after {_TEMP_TRIES} tries")


def temp_file(prefix: str, folder, suffix: str = "") -> tuple[int, Path]:
    """(fd, path) of a new file ``folder/PREFIXxxxxxxxxSUFFIX`` opened for writing, with mode
    0o666 less the umask (``tempfile.mkstemp`` always makes it 0o600)."""
    flags = os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
    for p in _temp_names(prefix, suffix, folder):
        try:
            return os.open(p, flags, 0o666), p
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name {prefix}...{suffix} in {folder} after {_TEMP_TRIES} tries")


def write_atomic(path, write: Callable[[Path], None], suffix: str = "") -> None:
    """``write(tmp)`` fills a new temporary file beside ``path`` (its mode from the umask),
    then it is renamed to ``path``: the file is there whole or not at all (an old one stays
    on failure). ``suffix``: the temporary name's ending, for writers that look at it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_file(f".{path.name}.", path.parent, suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class OutputMoved(SpecError):
    """``--out`` appeared while hocp ran; the results went to ``written`` instead."""

    def __init__(self, wanted: Path, written: Path, why: str):
        self.wanted, self.written = wanted, written
        super().__init__("--out", f"{why} while hocp ran; it was left untouched and the results "
                                  f"were written to {written} instead")


def is_hocp_dir(path: Path, marker: str = "summary.json") -> bool:
    """A directory hocp wrote (``marker`` in it), or an empty directory."""
    try:
        return (path / marker).is_file() or not any(path.iterdir())
    except OSError:
        return False


class OutputDir:
    """``--out`` of a run (``marker`` summary.json) or a sweep (``marker`` sweep.json)."""

    def __init__(self, out, *, force: bool = False, spec: str | Path | None = None,
                 marker: str = "summary.json", what: str = "run"):
        self.raw = "" if out is None else str(out)
        self.force = bool(force)
        self.marker, self.what = marker, what
        self.spec = Path(os.path.abspath(spec)) if spec else None
        self.path = Path(os.path.abspath(self.raw)) if self.raw.strip() else None

    # --- the checks -------------------------------------------------------------------------
    def check(self, *, exists_ok: bool = False) -> None:
        """Refuse (SpecError on ``--out``) what the rules above refuse. ``exists_ok``: an
        existing directory of this kind is fine without ``--force`` (``hocp sweep --resume``)."""
        why = self._problem(exists_ok=exists_ok)
        if why:
            raise SpecError("--out", why)
        self._probe_parent()

    def _problem(self, *, exists_ok: bool = False) -> str | None:
        raw = self.raw
        if self.path is None:
            return "empty path; give a directory to create, e.g. --out results/run1"
        if "\x00" in raw:
            return "the path contains a NUL character"
        p = self.path
        try:
            real = p.resolve()
            cwd = Path.cwd().resolve()
        except (OSError, RuntimeError) as exc:
            return f"cannot resolve {raw!r}: {exc}"
        if real == Path(real.anchor) or p == Path(p.anchor):
            return f"{raw!r} is the filesystem root; give a new directory such as {raw.rstrip('/')}/run1"
        if real == cwd or real in cwd.parents:
            return (f"{raw!r} is the current directory or one of its parents; give a new directory "
                    "such as ./run1")
        if self.spec is not None:
            spec_real = self.spec.resolve()
            if real == spec_real.parent or real in spec_real.parents:
                return (f"{raw!r} holds the spec file {self.spec.name}; give a new directory such as "
                        f"{os.path.join(raw, 'run1')}")
        if os.path.islink(p):
            return (f"{raw!r} is a symbolic link; hocp does not follow or replace links (give the "
                    f"link's target {os.path.realpath(p)} or another name)")
        if os.path.lexists(p):
            if not p.is_dir():
                return f"{raw!r} exists and is not a directory; hocp does not replace files"
            if exists_ok and is_hocp_dir(p, self.marker):
                return None
            if not self.force:
                return f"{raw!r} exists; pass --force to replace it (only a hocp {self.what} directory is replaced)"
            if not is_hocp_dir(p, self.marker):
                return (f"{raw!r} is not a hocp {self.what} directory (it has no {self.marker}); --force "
                        "replaces only hocp's own output: remove it yourself or choose another --out")
        return None

    def _nearest_existing(self) -> Path:
        q = self.path.parent
        while not os.path.lexists(q) and q != q.parent:
            q = q.parent
        return q

    def _probe_parent(self) -> None:
        q = self._nearest_existing()
        if not q.is_dir():
            raise SpecError("--out", f"cannot create {self.raw!r}: {q} is not a directory")
        try:
            os.rmdir(temp_dir(f".{self.path.name}.", q))
        except OSError as exc:
            raise SpecError("--out", f"cannot write in {q} ({exc.strerror or exc}); choose a writable "
                                     "location") from None

    # --- the write --------------------------------------------------------------------------
    def write(self, fill: Callable[[Path], None], *, final: bool = True) -> Path:
        """``fill(tmp)`` writes the files into a temporary directory, renamed into place at
        the end; returns where the results are. ``final``: the command ends after this write,
        so signals arriving during the rename are only recorded from then on (the results
        are complete; :func:`hocp._interrupt.requested` tells that one came)."""
        _interrupt.check()
        created = self._make_parents()
        tmp = None
        try:
            tmp = temp_dir(f".{self.path.name}.", self.path.parent)      # mode: the umask's
            fill(tmp)
            _interrupt.check()
            dest = self._commit(tmp, final)
            tmp = None
        except BaseException:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
            for d in reversed(created):
                try:
                    os.rmdir(d)
                except OSError:
                    pass
            raise
        if dest != self.path:
            raise OutputMoved(self.path, dest, self._changed)
        return dest

    def _make_parents(self) -> list[Path]:
        missing, q = [], self.path.parent
        while not os.path.lexists(q):
            missing.append(q)
            q = q.parent
        created = []
        try:
            for d in reversed(missing):
                os.mkdir(d)
                created.append(d)
        except OSError as exc:
            for d in reversed(created):
                os.rmdir(d)
            raise SpecError("--out", f"cannot create {d}: {exc.strerror or exc}") from None
        return created

    def _commit(self, tmp: Path, final: bool) -> Path:
        trash = None
        self._changed = ""
        with _interrupt.deferred():
            if _interrupt.requested():
                raise KeyboardInterrupt        # arrived before the rename: roll back
            why = self._problem()
            if why is None and self.force and os.path.isdir(self.path):
                trash = temp_dir(f".{self.path.name}.old.", self.path.parent)
                os.replace(self.path, trash / self.path.name)
                _pause()
                try:
                    os.replace(tmp, self.path)
                except OSError:
                    os.replace(trash / self.path.name, self.path)     # roll back
                    os.rmdir(trash)
                    raise
                dest = self.path
            else:
                if why is not None:
                    self._changed = f"{self.raw!r} appeared or changed ({why.split(';')[0]})"
                dest = self._claim(self.path if why is None else None)
                _pause()
                os.replace(tmp, dest)       # over the empty directory just claimed: atomic
            if final:
                _interrupt.hold()
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
        return dest

    def _claim(self, first: Path | None) -> Path:
        """Create an empty directory at ``first`` or the first free ``NAME.N`` (no race:
        ``mkdir`` fails when something is there)."""
        cands = ([first] if first is not None else []) + [
            self.path.with_name(f"{self.path.name}.{i}") for i in range(1, MAX_SIBLINGS + 1)]
        for c in cands:
            try:
                os.mkdir(c)
            except FileExistsError:
                if c == first:
                    self._changed = f"{self.raw!r} appeared"
                continue
            return c
        raise SpecError("--out", f"{self.raw!r} and its siblings .1 to .{MAX_SIBLINGS} all exist")


def _pause() -> None:
    """Test hook: pause inside the rename (``HOCP_TEST_PAUSE_AT_SWAP=seconds``)."""
    secs = os.environ.get(PAUSE_ENV)
    if secs:
        import sys
        print("hocp: test hook: pausing at the swap", file=sys.stderr, flush=True)
        time.sleep(float(secs))
