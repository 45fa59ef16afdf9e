"""Registered studies: the paper's experiments that are more than a controller comparison.

A spec with a top-level ``study: {type: NAME, ...options}`` runs ``STUDIES[NAME]``; its
numbers land under ``study`` in summary.json (names in docs/outputs.md). Each study type
declares its options with defaults; unknown options are spec errors with their key path.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

__all__ = ["StudyType", "StudyOutput", "STUDIES", "register_study"]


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
    run: Callable[[dict, Any], StudyOutput]   # (options, progress) -> StudyOutput
    validate: Callable[[dict], None] | None = None   # raises SpecError for bad values


STUDIES: dict[str, StudyType] = {}


def register_study(st: StudyType) -> None:
    STUDIES[st.name] = st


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
