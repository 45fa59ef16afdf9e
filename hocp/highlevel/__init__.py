"""The high level of the hierarchy (Sections 3.3-3.4): models of the y dynamics
y' = f(y) + G(y) v (:mod:`hocp.interface`: trivial, prescribed, implicit; :mod:`.fitting`: fitted
from data, eq. 32-34 / 58), and the high-level controller designs: the reduced LQ of eq. 59
(:mod:`.lq`) and trajectory optimisation of v through the augmented plant (:mod:`.trajopt`)."""
from __future__ import annotations

from .fitting import (FitHistory, FitReport, fit_highlevel, fit_rollouts, iterate_fit,
                      passive_compatibility)
from .lq import design_reduced_lq, quadratic_cost_on_y
from ..interface import AffinePolicy, HighLevelModel
from .trajopt import HighLevelTrajOpt, TrajOptResult, design_trajopt, solve_trajopt

__all__ = ["HighLevelModel", "AffinePolicy", "FitHistory", "FitReport", "fit_highlevel",
           "fit_rollouts", "iterate_fit", "passive_compatibility", "design_reduced_lq",
           "quadratic_cost_on_y", "HighLevelTrajOpt", "TrajOptResult", "design_trajopt",
           "solve_trajopt"]
