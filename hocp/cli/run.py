"""``hocp run``: check --out, compute, write the run directory whole or not at all
(:func:`hocp.results.write_run`)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from .. import _interrupt
from ..errors import SpecError
from ..status import EXIT_OK, EXIT_SOLVER, EXIT_SPEC
from ..outdir import OutputDir, OutputMoved
from ..results import versions, write_run
from . import common

__all__ = ["run_command", "print_table", "apply_codegen"]


def apply_codegen(study, workers) -> str:
    """``--codegen``: compile the hierarchy's CasADi Functions to C. Returns a note for the
    user ('' when nothing to say). A paper study gets ``codegen`` set (Figure 6's trajectory
    optimisers are compiled, also on Dask workers); a spec's ``design: trajopt``
    controllers get ``trajopt.codegen`` (in this process: Dask workers rebuild the spec,
    which cannot ask for C code, and use the VM)."""
    from .._codegen import compiler
    from ..spec import PaperStudy
    if compiler() is None:
        return "--codegen: no C compiler found (cc, gcc or $CC); using the CasADi VM"
    if isinstance(study, PaperStudy):
        study.codegen = True
        return "" if study.type == "fig6_arm_reaching" else f"--codegen: study {study.type} has no compiled path; using the CasADi VM"
    from ..spec.loader import optimises_v
    hits = [c for c in study.controllers if c.type == "hierarchical" and optimises_v(c.options)]
    for c in hits:
        c.options["trajopt"] = {**(c.options.get("trajopt") or {}), "codegen": True}
    if not hits:
        return "--codegen: no controller with design: trajopt or auto; nothing to compile"
    if workers is not None:
        return "--codegen: applies in this process only; the Dask workers use the CasADi VM"
    return ""


def _run_progress(study, *, quiet: bool = False):
    """The bars of ``hocp run``: one unit per controller and target (with a nested bar over
    each unit's noisy rollouts in process), or a paper study's own units (it sets the total)."""
    from ..progress import terminal_progress
    from ..spec import PaperStudy
    if isinstance(study, PaperStudy):
        return terminal_progress(study.type, None, "unit", quiet=quiet)
    return terminal_progress(study.name, len(study.controllers) * len(study.problems), "design", quiet=quiet)


def run_command(args) -> int:
    """The ``hocp run`` handler (exit 0, 2 bad spec or --out, 3 a solver or a check failed)."""
    import matplotlib
    matplotlib.use("Agg")      # figures go to files; no screen needed
    from ..parallel import open_executor
    from ..runner import run_study
    spec_dir = Path(args.spec).resolve().parent
    dest = OutputDir(args.out, force=args.force, spec=args.spec, marker="summary.json", what="run")
    dest.check()                           # before the spec is even built: exit 2 at once
    study = common.load(args)
    if args.codegen:
        note = apply_codegen(study, args.workers)
        if note:
            common.err(note)
    bar = _run_progress(study, quiet=args.quiet)
    try:
        with open_executor(args.workers, args.scheduler, models_dir=args.models_dir) as ex:
            result = run_study(study, progress=bar, executor=ex, save_controllers=args.save_controllers,
                               base_dir=spec_dir)
        _interrupt.check()     # an interrupt a solver swallowed still stops the run
    finally:
        bar.close()
    result.summary.update({"versions": versions(), "seed": study.seed,
                           "spec": json.loads(json.dumps(study.spec, default=str)),
                           "spec_dir": str(spec_dir)})
    if args.models_dir is not None:
        result.summary["models_dir"] = args.models_dir     # the opt-in, for RunResult.built
    args.exit_code = EXIT_SOLVER if result.failed else EXIT_OK
    try:
        written = dest.write(lambda tmp: write_run(tmp, study, result), final=True)
    except OutputMoved as exc:
        common.err(f"spec error: {exc}")
        return EXIT_SPEC
    except OSError as exc:
        raise SpecError("--out", f"cannot write {args.out}: {exc.strerror or exc}") from None
    if _interrupt.requested():
        common.err(f"an interrupt arrived while the results were moved into place; they were written "
             f"completely to {written}")
    if not args.quiet:
        print_table(result.summary)
    if result.failed:
        common.err(f"a solver failed; results written to {written} marked failed")
        return EXIT_SOLVER
    return EXIT_OK


#: ``hocp run`` notes a controller whose low-level X came closer than this to singular
SINGULAR_NOTE = 1e-2


def print_table(summary: dict) -> None:
    """The run's table on stdout (:func:`hocp.results.summary_rows`), with a note per
    controller whose low level came near a task singularity."""
    from ..results import PRINTED, format_rows, reference_label, summary_rows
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
    sys.stdout.flush()
