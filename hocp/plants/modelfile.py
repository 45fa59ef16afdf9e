"""What the model-file plants (URDF, bioMod) share: bounded, checked reading of a model file,
the optional-dependency import with its install hint, the errors, and :class:`ModelPlant`.

Model files are untrusted input when a YAML spec names them: :func:`read_model_text` refuses
anything that is not a regular file, checks the size *before* reading and reads at most
:data:`MAX_MODEL_BYTES` + 1 bytes, so a FIFO, a device or a sparse 10 GB file is refused
without being read. Where a file is resolved from (the spec's directory) is the spec layer's
business (``hocp.spec.models``).

Model parsers talk: urdf_parser_py writes every attribute it does not know to stderr, adam
prints, libraries warn. :func:`captured_output` collects all of it (Python-level stdout and
stderr, :mod:`warnings`, the named loggers) instead of letting it reach the terminal; the
plant keeps the lines (``ModelPlant.messages``) and they are logged at DEBUG level on the
``hocp.plants`` logger.
"""
from __future__ import annotations

import importlib
import io
import logging
import os
import re
import stat
import warnings
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from pathlib import Path
from types import ModuleType
from typing import Iterator, Sequence

import numpy as np

from ..errors import HocpError
from ..model import Plant

__all__ = ["MAX_MODEL_BYTES", "INSTALL_HINT", "ModelFileError", "MissingDependencyError",
           "ModelPlant", "read_model_text", "import_optional", "signal_prefix", "captured_output"]

LOG = logging.getLogger("hocp.plants")

#: largest model file read (bytes); the shipped models are a few kB
MAX_MODEL_BYTES = 2_000_000
INSTALL_HINT = 'pip install "hocp[models]"'


class ModelFileError(HocpError, ValueError):
    """A model file is missing, too large, malformed, or names unknown joints / frames.

    ``file`` is the file, ``key`` the argument (or YAML key under ``plant``) at fault:
    ``path`` (the file itself), ``joints``, ``frame``, ``actuators``, ``damping``, ...
    """

    def __init__(self, file: str | Path, key: str, message: str):
        self.file, self.key, self.detail = str(file), key, message
        super().__init__(f"{file}: {message}")


class MissingDependencyError(HocpError, ImportError):
    """An optional dependency (``hocp[models]``) is not installed."""

    def __init__(self, package: str, feature: str, reason: str = ""):
        self.package, self.feature = package, feature
        why = f" ({reason})" if reason else ""
        super().__init__(f"{feature} needs the optional package {package!r}, which cannot be "
                         f"imported{why}; install it with: {INSTALL_HINT}")


def import_optional(module: str, package: str, feature: str) -> ModuleType:
    """Import ``module`` (from PyPI ``package``) or raise :class:`MissingDependencyError`."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(package, feature, f"{type(exc).__name__}: {exc}"[:200]) from None


def read_model_text(path: str | Path, *, max_bytes: int = MAX_MODEL_BYTES) -> str:
    """The text of a model file: a regular file of at most ``max_bytes`` bytes, UTF-8."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ModelFileError(p, "path", "model file not found") from None
    except OSError as exc:
        raise ModelFileError(p, "path", f"cannot read the model file ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ModelFileError(p, "path", "not a regular file")
    if st.st_size > max_bytes:
        raise ModelFileError(p, "path", f"model file larger than {max_bytes} bytes ({st.st_size})")
    try:
        with open(p, "rb") as fh:
            raw = fh.read(max_bytes + 1)
    except OSError as exc:
        raise ModelFileError(p, "path", f"cannot read the model file ({exc.strerror})") from None
    if len(raw) > max_bytes:
        raise ModelFileError(p, "path", f"model file larger than {max_bytes} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelFileError(p, "path", f"not UTF-8 text (byte {exc.start})") from None


class _Collect(logging.Handler):
    def __init__(self, lines: list[str]):
        super().__init__(logging.DEBUG)
        self.lines = lines

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(f"{record.name}: {record.getMessage()}")


@contextmanager
def captured_output(loggers: Sequence[str] = (), what: str = "model parser") -> Iterator[list[str]]:
    """Collect what the code in the block prints to (Python's) stdout / stderr, warns through
    :mod:`warnings` or logs on ``loggers`` (not propagated further meanwhile). The yielded
    list is filled, one entry per line, when the block ends (also on an exception); each
    line is logged at DEBUG on ``hocp.plants``. Process-wide while it lasts (it swaps
    ``sys.stdout`` / ``sys.stderr``): for building a plant, not for long computations."""
    lines: list[str] = []
    out, err = io.StringIO(), io.StringIO()
    handler = _Collect(lines)
    saved = []
    for name in loggers:
        lg = logging.getLogger(name)
        saved.append((lg, lg.propagate))
        lg.addHandler(handler)
        lg.propagate = False
    try:
        with warnings.catch_warnings(record=True) as caught, redirect_stdout(out), redirect_stderr(err):
            warnings.simplefilter("always")
            yield lines
    finally:
        for lg, propagate in saved:
            lg.removeHandler(handler)
            lg.propagate = propagate
        lines.extend(line for text in (out.getvalue(), err.getvalue()) for line in text.splitlines() if line.strip())
        lines.extend(f"{w.category.__name__}: {w.message}" for w in caught)
        for line in lines:
            LOG.debug("%s: %s", what, line)


def signal_prefix(name: str) -> str:
    """A frame or marker name as the prefix of signal names: non-identifier characters
    become ``_`` (``tool-0`` -> ``tool_0``), a leading digit gets ``m`` before it."""
    s = re.sub(r"\W", "_", name)
    return s if s and not s[0].isdigit() else f"m{s}"


class ModelPlant(Plant):
    """A :class:`~hocp.model.Plant` built from a model file, with what the file declares
    beyond the dynamics: state bounds ``x_lb``, ``x_ub`` (joint ranges; pass them to
    :class:`hocp.OptimalControl`), the ``source`` file, the model's joint / coordinate
    names in state order (``joints``), the model's moving joints that are not states and
    are held fixed at 0 (``held_joints``), what the model's parser printed or warned
    while it was read (``messages``, one line each; see :func:`captured_output`), and the
    unit of each state, control and signal the file determines (``units``: name -> unit,
    e.g. ``q_j1: rad``; the axis labels of :mod:`hocp.plotting`)."""

    def __init__(self, sym, a, B, *, x_lb, x_ub, source: str, joints: tuple[str, ...],
                 u_lb=None, u_ub=None, name: str = "plant", signals=None,
                 held_joints: tuple[str, ...] = (), messages: tuple[str, ...] = (),
                 units: dict[str, str] | None = None):
        super().__init__(sym, a, B, u_lb=u_lb, u_ub=u_ub, name=name, signals=signals)
        self.units = dict(units or {})
        unknown = sorted(set(self.units) - set(sym.states) - set(sym.controls) - set(self.signals))
        if unknown:
            raise ModelFileError(source, "path", f"units given for {unknown}, which are not states, "
                                 "controls or signals of this plant")
        self.x_lb = np.asarray(x_lb, float).reshape(-1)
        self.x_ub = np.asarray(x_ub, float).reshape(-1)
        if self.x_lb.shape != (sym.n_x,) or self.x_ub.shape != (sym.n_x,):
            raise ModelFileError(source, "path", f"state bounds: expected {sym.n_x} entries")
        bad = np.nonzero(self.x_lb > self.x_ub)[0]
        if bad.size:
            i = int(bad[0])
            raise ModelFileError(source, "path", f"range of {sym.states[i]!r}: lower "
                                 f"{self.x_lb[i]} > upper {self.x_ub[i]}")
        self.source, self.joints = source, tuple(joints)
        self.held_joints, self.messages = tuple(held_joints), tuple(messages)

    def __repr__(self) -> str:
        return (f"ModelPlant({self.name!r}, n_x={self.n_x}, n_u={self.n_u}, "
                f"source={Path(self.source).name!r})")
