"""hocp: hierarchical, approximately optimal control of redundant systems.

Implements Todorov, Li & Pan, "From task parameters to motor synergies" (2005).
"""
from __future__ import annotations

from .analysis import cosine, gain_synergies, gap, ucm_variance
from .controllers import HierarchicalController, StateFeedback, design_state_lq
from .derive import CompatibilityReport, Derivation, phi1, phi1_sx
from .errors import DimensionError, HocpError, SolverError, SpecError
from .highlevel import (AffinePolicy, FitHistory, FitReport, HighLevelModel, HighLevelTrajOpt,
                        TrajOptResult, design_reduced_lq, design_trajopt, fit_highlevel,
                        fit_rollouts, iterate_fit, passive_compatibility, solve_trajopt)
from .lowlevel import (LowLevelController, LowLevelSensitivity, LowLevelStep, Sensitivity,
                       lowlevel_sensitivity)
from .lqr import tvlqr
from .model import Cost, CostBreakdown, Plant, Problem, Symbols, Task, discretize, symbols
from .optimal import OptimalControl, OptimalResult, optimal_feedback, solve_optimal
from .simulate import Rollouts, simulate
from .plants import from_biomod, from_urdf
from .spec import load_study
from .runner import run_study
from .parallel import DaskExecutor, SerialExecutor, UnitError, open_executor
from .persist import load_controller, load_model, save_controller, save_model
from .results import Run, Trajectory, load_run
from .sweep import run_sweep

__version__ = "0.1.0"

__all__ = [
    "AffinePolicy", "CompatibilityReport", "Cost", "CostBreakdown", "Derivation",
    "DimensionError", "HierarchicalController", "HighLevelModel", "HocpError",
    "LowLevelController", "LowLevelStep", "OptimalControl", "OptimalResult", "Plant", "Problem", "Rollouts", "SolverError",
    "SpecError", "StateFeedback", "Symbols", "Task", "cosine", "design_reduced_lq",
    "design_state_lq", "discretize", "optimal_feedback", "solve_optimal", "gain_synergies", "gap", "phi1", "phi1_sx", "simulate",
    "symbols", "tvlqr", "ucm_variance", "load_study", "run_study", "__version__",
    "FitHistory", "FitReport", "fit_highlevel", "fit_rollouts", "iterate_fit", "passive_compatibility",
    "HighLevelTrajOpt", "TrajOptResult", "design_trajopt", "solve_trajopt",
    "LowLevelSensitivity", "Sensitivity", "lowlevel_sensitivity", "from_urdf", "from_biomod",
    "load_run", "Run", "Trajectory", "load_controller", "save_controller", "load_model", "save_model",
    "run_sweep", "open_executor", "SerialExecutor", "DaskExecutor", "UnitError",
]
