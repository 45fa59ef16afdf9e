"""The ``hocp`` command: run, show, validate, list, sweep.

Exit codes: 0 success, 2 bad spec or usage (a ``SpecError`` naming the key path or the
option), 3 a solver failed or a result failed its checks (results are still written, marked ``"failed": true``), 130
interrupted (SIGINT or SIGTERM at any moment: nothing is written; :mod:`hocp._interrupt`),
1 an unexpected internal error. No traceback unless ``--debug``. Output directories follow
:mod:`hocp.outdir`. Output into a closed pipe (``hocp list | head -1``) ends quietly.

A SPEC argument is a YAML file or the name of a bundled problem as ``hocp list`` prints it
(``hocp run fig6_arm_reaching --out fig6``; ``fig6_arm_reaching.yaml`` works too).
"""
if __name__ == "__main__":      # python -m hocp.cli: the handlers first, before heavy imports
    from hocp import _interrupt as _early
    _early.install_cli()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from . import _interrupt  # noqa: E402
from .cli_run import _run  # noqa: E402
from .cli_show import _show  # noqa: E402
from .errors import (EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_OK, EXIT_SOLVER, EXIT_SPEC,  # noqa: E402
                     INTERRUPTED, HocpError, SpecError)

__all__ = ["main", "resolve_spec", "bundled_problems"]

#: the bundled problems: problems/ of the checkout hocp is imported from (an editable install)
PROBLEMS_DIR = Path(__file__).resolve().parent.parent / "problems"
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


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hocp", description="Hierarchical, approximately optimal control "
                                 "of redundant systems (Todorov, Li & Pan 2005).")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = ap.add_subparsers(dest="command", required=True)
    spec_help = "a YAML spec file, or a bundled problem's name as `hocp list` prints it"
    run = sub.add_parser("run", help="run a study and write DIR/summary.json, trajectories.npz, figures")
    run.add_argument("spec", help=spec_help)
    run.add_argument("--out", required=True, help="output directory, checked before computing and "
                     "written whole or not at all (a new directory; see --force)")
    run.add_argument("--force", action="store_true", help="replace an existing hocp output directory "
                     "(one holding summary.json, or an empty one; nothing else is ever deleted)")
    run.add_argument("--quiet", action="store_true", help="no progress bar, no table")
    _add_parallel_args(run)
    run.add_argument("--save-controllers", action="store_true",
                     help="also write every designed controller to DIR/controllers/LABEL.npz (hocp.load_controller)")
    run.add_argument("--codegen", action="store_true",
                     help="compile the hierarchy's CasADi functions to C with the system compiler "
                          "(cached in $HOCP_CACHE_DIR); falls back to the CasADi VM with a note")
    show = sub.add_parser("show", help="derived quantities at the initial state (a paper study: its settings)")
    show.add_argument("spec", help=spec_help)
    show.add_argument("--json", action="store_true", help="print JSON")
    val = sub.add_parser("validate", help="check a spec without running it")
    val.add_argument("spec", help=spec_help)
    for p in (run, show, val):
        p.add_argument("--set", action="append", default=[], metavar="KEY.PATH=VALUE",
                       help="override a spec field (value parsed as YAML); repeatable")
    lst = sub.add_parser("list", help="list the bundled problems (names SPEC accepts)")
    from .sweep import add_sweep_parser
    swp = add_sweep_parser(sub)
    for p in (run, show, val, swp):
        p.add_argument("--models-dir", metavar="DIR", help="also allow the spec's model files (plant: {urdf: "
                       "...}) from DIR: absolute paths or '..' paths that resolve inside it (by default "
                       "a spec reads model files only below its own directory or from an installed package)")
    swp.set_defaults(spec_help=spec_help)
    _add_parallel_args(swp)
    for p in (run, show, val, lst, swp):
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    return ap


def _add_parallel_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, metavar="N", help="run independent units on a local Dask cluster "
                   'of N worker processes (pip install "hocp[dask]")')
    p.add_argument("--scheduler", metavar="ADDRESS", help="run them on an existing Dask cluster instead "
                   "(e.g. tcp://10.0.0.5:8786; its workers need the same hocp)")


def load(args):
    """The Study of ``args.spec`` with ``args.set``; every failure to read it is a SpecError."""
    from .spec import load_study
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


def _validate(args) -> int:
    study = load(args)
    what = (f"study {study.paper_study[0]}" if study.paper_study else
            f"{len(study.problems)} target(s), {len(study.controllers)} controller(s)")
    _print(f"{args.spec}: ok ({study.name}: {what})")
    return EXIT_OK


def _description(f: Path) -> str:
    """The first line of a bundled spec's description (any type, any size, never raises);
    read with the spec reader (:func:`hocp.spec.safeyaml.read_yaml_file`: its size and
    structure limits)."""
    from .spec.safeyaml import read_yaml_file
    try:
        doc = read_yaml_file(f)
    except (SpecError, OSError, UnicodeDecodeError, RecursionError, ValueError):
        return "(unreadable)"
    desc = doc.get("description", "") if isinstance(doc, dict) else ""
    if not isinstance(desc, str):
        return "(description is not text)"
    lines = desc.strip().splitlines()
    return lines[0][:200] if lines else ""


def _list(_args) -> int:
    rows = [f"{name:<28} {_description(f)}".rstrip() for name, f in bundled_problems().items()]
    if not rows:
        print(f"hocp: no bundled problems found (looked in {PROBLEMS_DIR})", file=sys.stderr)
    _print("\n".join(rows))
    return EXIT_OK


def _print(text: str) -> None:
    if text:
        print(text, flush=True)


def _err(text: str) -> None:
    """One line on stderr; a closed stderr is ignored."""
    try:
        print(f"hocp: {text}", file=sys.stderr, flush=True)
    except (BrokenPipeError, OSError, ValueError):
        pass


def _silence_stdout() -> None:
    """After EPIPE: point stdout at /dev/null so the interpreter's final flush is quiet."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


def _interrupted_message(args) -> str:
    note = getattr(args, "interrupt_note", None) if args is not None else None
    return note or INTERRUPTED


def main(argv: list[str] | None = None, *, _installed: bool = False) -> int:
    """The ``hocp`` command (``argv`` without the program name); returns the exit code.
    Called in process, it installs the interrupt handlers for its duration only."""
    if argv is None and not _installed:      # an old console script (hocp.cli:main)
        from .__main__ import run
        run()
    if not _installed:
        _interrupt.install_cli()
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    args = None
    try:
        args = _parser().parse_args(argv)
        debug = args.debug
        if getattr(args, "spec", None) is not None:
            args.spec = resolve_spec(args.spec)
        if getattr(args, "models_dir", None) is not None:
            from .spec.modelpaths import check_models_dir
            args.models_dir = str(check_models_dir(args.models_dir))
        from .sweep import sweep_command
        handlers = {"run": _run, "show": _show, "validate": _validate, "list": _list, "sweep": sweep_command}
        code = handlers[args.command](args)
    except SystemExit as exc:          # argparse: usage error (2) or --help (0)
        code = exc.code if isinstance(exc.code, int) else EXIT_SPEC
    except KeyboardInterrupt:
        _err(_interrupted_message(args))
        code = EXIT_INTERRUPTED
    except BrokenPipeError:
        _silence_stdout()
        code = getattr(args, "exit_code", EXIT_OK)
    except Exception as exc:  # noqa: BLE001 - mapped to an exit code, one line, no traceback
        if _interrupt.is_interrupt(exc):
            _err(_interrupted_message(args))
            code = EXIT_INTERRUPTED
        elif debug:
            raise
        elif isinstance(exc, SpecError):
            _err(f"spec error: {exc}")
            code = EXIT_SPEC
        elif isinstance(exc, HocpError):
            _err(f"{type(exc).__name__}: {exc}")
            code = EXIT_SOLVER
        else:
            _err(f"internal error ({type(exc).__name__}: {exc}); rerun with --debug for a traceback")
            code = EXIT_INTERNAL
    finally:
        if _installed:
            _interrupt.hold()       # the outcome is decided
        else:
            _interrupt.uninstall_cli()
    return code


if __name__ == "__main__":  # pragma: no cover
    from hocp.__main__ import run as _run_command
    _run_command()
