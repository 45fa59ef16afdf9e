"""The plant library. Each builtin is a factory ``name(extra_params=None, **params) -> Plant``;
``extra_params`` adds study parameters (targets, weights) to the plant's symbols so that
tasks and costs can use them. Plants from model files: :func:`from_urdf` (adam-robotics) and
:func:`from_biomod` (biorbd-casadi), both in the optional extra ``hocp[models]``."""
from __future__ import annotations

from typing import Callable

from ..model import Plant
from .arm import human_arm
from .basic import point_mass, redundant_sum
from .biomod import biomod_functions, from_biomod
from .manipulator import manipulator_functions, planar_manipulator
from .modelfile import MissingDependencyError, ModelFileError, ModelPlant
from .telescopic import telescopic_arm, telescopic_task_row
from .urdf import from_urdf, urdf_functions

__all__ = ["PLANTS", "make_plant", "register", "point_mass", "redundant_sum",
           "planar_manipulator", "manipulator_functions", "human_arm", "telescopic_arm",
           "telescopic_task_row", "from_urdf", "urdf_functions", "from_biomod", "biomod_functions",
           "ModelPlant", "ModelFileError", "MissingDependencyError"]

PLANTS: dict[str, Callable[..., Plant]] = {
    "point_mass": point_mass,
    "redundant_sum": redundant_sum,
    "planar_manipulator": planar_manipulator,
    "human_arm": human_arm,
    "telescopic_arm": telescopic_arm,
}


def register(name: str, factory: Callable[..., Plant]) -> None:
    """Add a builtin plant factory under ``name``."""
    PLANTS[name] = factory


def make_plant(name: str, params: dict | None = None, extra_params: dict | None = None) -> Plant:
    """Build a builtin plant by name; unknown names and parameters raise KeyError."""
    if name not in PLANTS:
        raise KeyError(f"unknown builtin plant {name!r}; available: {', '.join(sorted(PLANTS))}")
    return PLANTS[name](extra_params=extra_params, **(params or {}))
