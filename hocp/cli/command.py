"""``hocp``'s parser and dispatch: the subcommands, their exit codes, the messages of an
interrupt or an error (module docstring of :mod:`hocp.cli`)."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .. import _interrupt
from ..errors import HocpError, SpecError
from ..status import EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_OK, EXIT_SOLVER, EXIT_SPEC, INTERRUPTED
from . import common
from .common import bundled_problems, err, resolve_spec, say
from .run import run_command
from .show import show_command
from .sweep import add_sweep_parser, sweep_command

__all__ = ["main"]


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


def _validate(args) -> int:
    from ..spec import PaperStudy
    study = common.load(args)
    what = (f"study {study.type}" if isinstance(study, PaperStudy) else
            f"{len(study.problems)} target(s), {len(study.controllers)} controller(s)")
    say(f"{args.spec}: ok ({study.name}: {what})")
    return EXIT_OK


def _description(f: Path) -> str:
    """The first line of a bundled spec's description (any type, any size, never raises);
    read with the spec reader (:func:`hocp.spec.safeyaml.read_yaml_file`: its size and
    structure limits)."""
    from ..spec.safeyaml import read_yaml_file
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
        print(f"hocp: no bundled problems found (looked in {common.PROBLEMS_DIR})", file=sys.stderr)
    say("\n".join(rows))
    return EXIT_OK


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
            from ..spec.modelpaths import check_models_dir
            args.models_dir = str(check_models_dir(args.models_dir))
        handlers = {"run": run_command, "show": show_command, "validate": _validate, "list": _list,
                    "sweep": sweep_command}
        code = handlers[args.command](args)
    except SystemExit as exc:          # argparse: usage error (2) or --help (0)
        code = exc.code if isinstance(exc.code, int) else EXIT_SPEC
    except KeyboardInterrupt:
        err(_interrupted_message(args))
        code = EXIT_INTERRUPTED
    except BrokenPipeError:
        _silence_stdout()
        code = getattr(args, "exit_code", EXIT_OK)
    except Exception as exc:  # noqa: BLE001 - mapped to an exit code, one line, no traceback
        if _interrupt.is_interrupt(exc):
            err(_interrupted_message(args))
            code = EXIT_INTERRUPTED
        elif debug:
            raise
        elif isinstance(exc, SpecError):
            err(f"spec error: {exc}")
            code = EXIT_SPEC
        elif isinstance(exc, HocpError):
            err(f"{type(exc).__name__}: {exc}")
            code = EXIT_SOLVER
        else:
            err(f"internal error ({type(exc).__name__}: {exc}); rerun with --debug for a traceback")
            code = EXIT_INTERNAL
    finally:
        if _installed:
            _interrupt.hold()       # the outcome is decided
        else:
            _interrupt.uninstall_cli()
    return code
