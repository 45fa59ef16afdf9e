"""The ``hocp`` command: run, show, validate, list, sweep.

The wing's modules: :mod:`.entry` (the console script and ``python -m hocp``: signal handlers
first, then the command), :mod:`.command` (parser, dispatch, exit codes; :func:`main`), :mod:`.common` (a spec
argument resolved and loaded, messages), :mod:`.run`, :mod:`.show`, :mod:`.sweep` (the
subcommands' handlers).

Exit codes: 0 success, 2 bad spec or usage (a ``SpecError`` naming the key path or the
option), 3 a solver failed or a result failed its checks (results are still written, marked ``"failed": true``), 130
interrupted (SIGINT or SIGTERM at any moment: nothing is written; :mod:`hocp._interrupt`),
1 an unexpected internal error. No traceback unless ``--debug``. Output directories follow
:mod:`hocp.outdir`. Output into a closed pipe (``hocp list | head -1``) ends quietly.

A SPEC argument is a YAML file or the name of a bundled problem as ``hocp list`` prints it
(``hocp run fig6_arm_reaching --out fig6``; ``fig6_arm_reaching.yaml`` works too).
"""
from __future__ import annotations

__all__ = ["main", "resolve_spec", "bundled_problems"]


def __getattr__(name: str):
    """``main`` / ``resolve_spec`` / ``bundled_problems`` on first use (the entry point imports
    this package before its signal handlers are in place: nothing heavy here)."""
    if name == "main":
        from .command import main
        return main
    if name in ("resolve_spec", "bundled_problems"):
        from . import common
        return getattr(common, name)
    raise AttributeError(f"module 'hocp.cli' has no attribute {name!r}")
