"""Registered studies: the paper's experiments that are more than a controller comparison.

A spec with a top-level ``study: {type: NAME, ...options}`` runs ``STUDIES[NAME]``; its
numbers land under ``study`` in summary.json (names in docs/outputs.md). Each study type
declares its options with defaults; unknown options are spec errors with their key path.

Protocol: ``run(options, progress=None, executor=None, codegen=False) -> StudyOutput``
(``executor`` and ``codegen`` are optional in a study's signature). ``progress`` is a
:class:`hocp.progress.Progress` (``progress(n)`` advances the main bar, ``progress.reset``
sets its total, ``progress.sub(desc, total)`` opens a nested bar; wrap what you are given in
:func:`hocp.progress.as_progress`). ``executor`` (:mod:`hocp.parallel`, None = serial) maps a
module-level ``fn(context, item, progress)`` over the study's independent units (targets,
link counts, time steps) and returns their results in order; a unit rebuilds its CasADi
objects from data (``context``: the options), cached per worker with
:func:`hocp.parallel.cached`. ``headline(study_dict) -> rows`` (optional) gives the small
table printed at the end of a run (:mod:`hocp.studies.headlines` holds the bundled ones).
``codegen`` (``hocp run --codegen``): compile the study's CasADi Functions to C where it has
a compiled path.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

__all__ = ["StudyType", "StudyOutput", "STUDIES", "register_study", "call_run", "executor_or_serial", "MAX_WEIGHT"]

#: the largest control-cost weight a paper study accepts (R, r, w): far above any study's
#: (1e-5 to 1e-4), below where the weighted control cost swamps every other term to round-off
MAX_WEIGHT = 1e3


@dataclass
class StudyOutput:
    study: dict                                   # -> summary["study"]
    arrays: dict = field(default_factory=dict)    # -> trajectories.npz
    figures: dict = field(default_factory=dict)   # name -> matplotlib Figure -> NAME.png, NAME.pdf
    controllers: dict = field(default_factory=dict)   # optional per-controller summary entries
    failed: bool = False


@dataclass(frozen=True)
class StudyType:
    name: str
    description: str
    defaults: dict                        # option -> default value (type checked against it)
    run: Callable[..., StudyOutput]       # (options, progress=None, executor=None, codegen=False) -> StudyOutput
    validate: Callable[[dict], None] | None = None   # raises SpecError for bad values
    headline: Callable[[dict], list] | None = None   # study dict -> rows of the end-of-run table
    #: option -> a value of the kind its entries take, for a list option whose default is empty
    #: (a default's first entry says it otherwise)
    element_types: dict = field(default_factory=dict)


STUDIES: dict[str, StudyType] = {}


def register_study(st: StudyType) -> None:
    STUDIES[st.name] = st


def call_run(st: StudyType, options: dict, progress=None, executor=None, codegen: bool = False) -> StudyOutput:
    """Run a study; ``executor`` and ``codegen`` only reach a ``run`` that takes them (a study
    without an executor runs serially, one without ``codegen`` in the CasADi VM)."""
    import inspect
    params = inspect.signature(st.run).parameters
    kwargs = {}
    if executor is not None and "executor" in params:
        kwargs["executor"] = executor
    elif executor is not None and getattr(executor, "workers", 1) > 1:
        import warnings
        warnings.warn(f"study {st.name} takes no executor: it runs serially in this process", stacklevel=2)
    if codegen and "codegen" in params:
        kwargs["codegen"] = True
    return st.run(options, progress, **kwargs)


def executor_or_serial(executor):
    """The executor a study was given, or a serial one."""
    if executor is not None:
        return executor
    from ..parallel import SerialExecutor
    return SerialExecutor()


def _load_builtin() -> None:
    """Import the modules that register the bundled studies (each is optional at import)."""
    import importlib
    for mod in ("fig4", "fig5", "fig6", "fig7"):
        try:
            importlib.import_module(f"{__name__}.{mod}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{mod}":
                raise


_load_builtin()
