"""What the commands share: a spec argument resolved (a file or a bundled problem's name),
the spec loaded (every failure a SpecError), and one-line messages on stdout / stderr."""
from __future__ import annotations

import os
import re
import sys
from pathlib import Path

from .. import _interrupt
from ..errors import HocpError, SpecError

__all__ = ["bundled_problems", "resolve_spec", "load", "say", "err", "PROBLEMS_DIR"]

#: the bundled problems: problems/ of the checkout hocp is imported from (an editable install)
PROBLEMS_DIR = Path(__file__).resolve().parents[2] / "problems"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def bundled_problems() -> dict[str, Path]:
    """{name: file} of the bundled problems (``hocp list``; accepted as SPEC)."""
    if not PROBLEMS_DIR.is_dir():
        return {}
    files = sorted(list(PROBLEMS_DIR.glob("*.yaml")) + list(PROBLEMS_DIR.glob("*.yml")))
    return {f.stem: f for f in files if f.is_file() and _NAME.fullmatch(f.stem)}


def resolve_spec(spec: str) -> str:
    """A SPEC argument as a file path: an existing file as given, else a bundled problem's
    name (with or without .yaml); anything else is returned unchanged (the loader then
    reports it missing, exit 2)."""
    if os.path.isfile(spec) or os.sep in spec or (os.altsep and os.altsep in spec):
        return spec
    stem = re.sub(r"\.ya?ml$", "", spec)
    f = bundled_problems().get(stem)
    return str(f) if f is not None else spec


def load(args):
    """The Study of ``args.spec`` with ``args.set``; every failure to read it is a SpecError."""
    from ..spec import load_study
    try:
        return load_study(args.spec, args.set, models_dir=getattr(args, "models_dir", None))
    except (SpecError, KeyboardInterrupt):
        raise
    except HocpError as exc:
        raise SpecError("", str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - a spec or --set the loader could not handle
        if _interrupt.is_interrupt(exc) or getattr(args, "debug", False):
            raise
        where = "--set" if args.set else ""
        raise SpecError(where, f"cannot load {args.spec} ({type(exc).__name__}: {exc})") from None


def say(text: str) -> None:
    """``text`` on stdout (nothing when empty)."""
    if text:
        print(text, flush=True)


def err(text: str) -> None:
    """One line on stderr; a closed stderr is ignored."""
    try:
        print(f"hocp: {text}", file=sys.stderr, flush=True)
    except (BrokenPipeError, OSError, ValueError):
        pass
