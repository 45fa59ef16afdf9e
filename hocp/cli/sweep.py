"""``hocp sweep``: the command's arguments and handler (the sweep itself: :mod:`hocp.sweep`)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .. import _interrupt
from ..sweep import after_interrupt, parse_grid, run_sweep, sweep_dir, sweep_points

__all__ = ["add_sweep_parser", "sweep_command"]


def add_sweep_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("sweep", help="run a spec over a grid of --grid values; DIR/sweep.csv")
    p.add_argument("spec")
    p.add_argument("--out", required=True, help="sweep directory: one run directory per point, sweep.csv")
    p.add_argument("--grid", action="append", default=[], metavar="KEY.PATH=V1,V2,...",
                   help="values of one spec field (YAML, as --set); repeat for a Cartesian product")
    p.add_argument("--set", action="append", default=[], metavar="KEY.PATH=VALUE",
                   help="override a spec field for every point; repeatable")
    p.add_argument("--resume", action="store_true", help="keep finished points, run the others")
    p.add_argument("--force", action="store_true", help="delete an existing sweep directory first")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    return p



def sweep_command(args) -> int:
    """The ``hocp sweep`` handler (exit 0, 2 bad input, 3 some point failed, 130 interrupted)."""
    import matplotlib
    matplotlib.use("Agg")
    from ..parallel import open_executor
    from ..progress import terminal_progress
    from ..spec.loader import load_spec
    state: dict = {}
    sweep_dir(args.out, resume=args.resume, force=args.force, spec=args.spec)   # exit 2 at once
    points = sweep_points(load_spec(args.spec), list(args.set), parse_grid(args.grid),
                          str(Path(args.spec).resolve().parent), args.models_dir)
    bar = terminal_progress("sweep", None, "point", quiet=args.quiet)
    try:
        with open_executor(args.workers, args.scheduler) as ex:
            res = run_sweep(args.spec, args.out, args.grid, sets=args.set, executor=ex, resume=args.resume,
                            force=args.force, progress=bar, state=state, points=points, models_dir=args.models_dir)
        _interrupt.check()
    except BaseException as exc:
        if _interrupt.is_interrupt(exc):
            args.interrupt_note = after_interrupt(state)
        raise
    finally:
        bar.close()
    if not args.quiet:
        print(f"sweep: {res['points']} point(s): {res['ran']} run, {res['kept']} kept, "
              f"{len(res['failed'])} failed; {Path(args.out) / 'sweep.csv'}")
    for name, msg in res["failed"].items():
        print(f"hocp: sweep point {name} failed: {msg}", file=sys.stderr)
    for name in res["solver_failed"]:
        print(f"hocp: sweep point {name}: a solver failed; results written marked failed", file=sys.stderr)
    return 3 if res["failed"] or res["solver_failed"] else 0
