"""The ``hocp`` command: run, show, validate, list.

Exit codes: 0 success, 2 bad spec or usage, 3 solver failure (results are still written,
marked ``"failed": true``), 1 unexpected internal error. No traceback unless ``--debug``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import threading
import tempfile
from pathlib import Path

import numpy as np

from . import _interrupt
from .errors import HocpError, SpecError

__all__ = ["main"]

EXIT_OK, EXIT_INTERNAL, EXIT_SPEC, EXIT_SOLVER = 0, 1, 2, 3
PROBLEMS_DIR = Path(__file__).resolve().parent.parent / "problems"


def _versions() -> dict:
    import casadi
    import clarabel
    from . import __version__
    return {"hocp": __version__, "casadi": casadi.__version__, "clarabel": clarabel.__version__,
            "numpy": np.__version__}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hocp", description="Hierarchical, approximately optimal control "
                                 "of redundant systems (Todorov, Li & Pan 2005).")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a study and write DIR/summary.json, trajectories.npz, figures")
    run.add_argument("spec")
    run.add_argument("--out", required=True, help="output directory (written whole or not at all)")
    run.add_argument("--force", action="store_true", help="replace an existing output directory")
    run.add_argument("--quiet", action="store_true", help="no progress bar, no table")
    _add_parallel_args(run)
    run.add_argument("--save-controllers", action="store_true",
                     help="also write every designed controller to DIR/controllers/LABEL.npz (hocp.load_controller)")
    show = sub.add_parser("show", help="derived quantities at the initial state")
    show.add_argument("spec")
    show.add_argument("--json", action="store_true", help="print JSON")
    val = sub.add_parser("validate", help="check a spec without running it")
    val.add_argument("spec")
    for p in (run, show, val):
        p.add_argument("--set", action="append", default=[], metavar="KEY.PATH=VALUE",
                       help="override a spec field (value parsed as YAML); repeatable")
    lst = sub.add_parser("list", help="list the bundled problems")
    from .sweep import add_sweep_parser
    swp = add_sweep_parser(sub)
    _add_parallel_args(swp)
    for p in (run, show, val, lst, swp):
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    return ap


def _add_parallel_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, metavar="N", help="run independent units on a local Dask cluster "
                   'of N worker processes (pip install "hocp[dask]")')
    p.add_argument("--scheduler", metavar="ADDRESS", help="run them on an existing Dask cluster instead "
                   "(e.g. tcp://10.0.0.5:8786; its workers need the same hocp)")


def _load(args):
    from .spec import load_study
    return load_study(args.spec, args.set)


def _show(args) -> int:
    from .derive import Derivation
    study = _load(args)
    if study.paper_study is not None:
        from .studies import STUDIES
        typ, opts = study.paper_study
        out = {"problem": study.name, "study_type": typ, "description": STUDIES[typ].description,
               "options": opts}
        print(json.dumps(out, indent=2) if args.json else "\n".join(f"{k:>12}: {v}" for k, v in out.items()))
        return EXIT_OK
    prob = study.problems[0]
    der = Derivation(prob.task, prob.dt, x_ref=prob.x0, p_ref=prob.p)
    d = der.at(prob.x0, prob.p)
    mode = study.lowlevel.get("predictive", "auto")
    rep = der.compatibility(prob.x0, prob.p, mode)
    form = study.lowlevel.get("form") or ("qp" if prob.plant.bounded else "explicit")
    out = {"problem": study.name, "n_x": prob.plant.n_x, "n_u": prob.plant.n_u, "n_y": prob.task.n_y,
           "states": list(prob.plant.sym.states), "controls": list(prob.plant.sym.controls),
           "outputs": list(prob.task.outputs), "x0": prob.x0.tolist(), "dt": prob.dt,
           **{k: d[k].tolist() for k in ("H", "HB", "T", "B_tilde", "HB_tilde")},
           "compatibility": rep.as_dict(), "lowlevel_form": form,
           "condition_35": _condition_35(prob),
           "highlevel_model": study.models[0].name, "T_squarings": der.squarings}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k:>16}: {v}")
    return EXIT_OK


def _validate(args) -> int:
    study = _load(args)
    what = (f"study {study.paper_study[0]}" if study.paper_study else
            f"{len(study.problems)} target(s), {len(study.controllers)} controller(s)")
    print(f"{args.spec}: ok ({study.name}: {what})")
    return EXIT_OK


def _condition_35(prob) -> dict:
    """Condition 35/36 (does an exact f(y) = H a exist?) on states sampled around x0."""
    from .highlevel.fitting import passive_compatibility
    try:
        return passive_compatibility(prob, samples=50, rng=np.random.default_rng(0))
    except HocpError as exc:
        return {"error": str(exc)}


def _list(_args) -> int:
    import yaml
    for f in sorted(PROBLEMS_DIR.glob("*.yaml")):
        try:
            desc = (yaml.safe_load(f.read_text()) or {}).get("description", "")
        except yaml.YAMLError:
            desc = "(unreadable)"
        print(f"{f.name:<28} {str(desc).strip().splitlines()[0] if desc else ''}")
    return EXIT_OK


def _write_outputs(tmp: Path, study, result) -> None:
    from .results import write_run_extras
    with open(tmp / "summary.json", "w", encoding="utf-8") as fh:
        json.dump(result.summary, fh, indent=2, allow_nan=False)
    write_run_extras(tmp, result)          # results.csv, controllers/*.npz
    if study.outputs["trajectories"]:
        np.savez_compressed(tmp / "trajectories.npz", **result.arrays)
    if study.outputs["figures"]:
        import matplotlib.pyplot as plt
        from .plotting import run_figures, save_figure
        for name, fig in {**result.figures, **run_figures(study, result)}.items():
            save_figure(fig, tmp / name)     # NAME.png and NAME.pdf
            plt.close(fig)


def _run(args) -> int:
    import matplotlib
    matplotlib.use("Agg")      # figures go to files; no screen needed
    from .runner import run_study
    study = _load(args)
    out = Path(args.out)
    if out.exists() and not args.force:
        raise SpecError("--out", f"{out} exists; pass --force to replace it")
    from .parallel import open_executor
    from .progress import run_progress
    bar = run_progress(study, quiet=args.quiet)
    try:
        with open_executor(args.workers, args.scheduler) as ex:
            result = run_study(study, progress=bar, executor=ex, save_controllers=args.save_controllers,
                               base_dir=Path(args.spec).resolve().parent)
        _interrupt.check()     # an interrupt a solver swallowed still stops the run
    finally:
        bar.close()
    result.summary.update({"versions": _versions(), "seed": study.noise["seed"],
                           "spec": json.loads(json.dumps(study.spec, default=str)),
                           "spec_dir": str(Path(args.spec).resolve().parent)})
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        _write_outputs(tmp, study, result)
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            os.replace(out, trash / out.name)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not args.quiet:
        _print_table(result.summary)
    if result.failed:
        print(f"hocp: a solver failed; results written to {out} marked failed", file=sys.stderr)
        return EXIT_SOLVER
    return EXIT_OK


#: ``hocp run`` notes a controller whose low-level X came closer than this to singular
SINGULAR_NOTE = 1e-2


def _print_table(summary: dict) -> None:
    from .results import PRINTED, format_rows, reference_label, summary_rows
    rows = summary_rows(summary)
    if not rows:
        study = summary.get("study", {})
        print(f"study {summary.get('study_type')}: " + ", ".join(f"{k}" for k in study))
        return
    print(format_rows(rows, None if summary.get("study_type") else PRINTED, reference_label(summary)))
    for label, e in summary.get("controllers", {}).items():
        ratio = (e.get("lowlevel") or {}).get("min_singular_ratio")
        if ratio is not None and ratio < SINGULAR_NOTE:
            print(f"note: {label}: the low-level constraint H B came within sigma_min / sigma_max = "
                  f"{ratio:.2g} of singular (a task singularity); u(v, x) is ill-conditioned there")


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt.terminate)   # as Ctrl-C: no partial output
    from .sweep import sweep_command
    handlers = {"run": _run, "show": _show, "validate": _validate, "list": _list, "sweep": sweep_command}
    try:
        return handlers[args.command](args)
    except SpecError as exc:
        if args.debug:
            raise
        print(f"hocp: spec error: {exc}", file=sys.stderr)
        return EXIT_SPEC
    except HocpError as exc:
        if args.debug:
            raise
        print(f"hocp: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_SOLVER
    except KeyboardInterrupt:
        print("hocp: interrupted; no output written", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - last resort: one line, no traceback
        if args.debug:
            raise
        print(f"hocp: internal error ({type(exc).__name__}: {exc}); rerun with --debug for a traceback",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
