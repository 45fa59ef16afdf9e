"""hocp: hierarchical, approximately optimal control of redundant systems.

Implements Todorov, Li & Pan, "From task parameters to motor synergies" (2005).

The public names are imported on first use (PEP 562), so ``import hocp`` - and the ``hocp``
command's first instant, when it installs its signal handlers - costs almost nothing;
``from hocp import simulate`` and ``hocp.simulate(...)`` work as if imported eagerly.
"""
from __future__ import annotations

import importlib
import sys
import types

__version__ = "0.1.0"

#: signals that arrived while the ``hocp`` command was starting (hocp/cli/entry.py)
_EARLY: list = []


def _early_signal(signum, frame) -> None:
    _EARLY.append(signum)


# `python -m hocp ...` (resolving its target) or the console script `hocp`: the command
# starts here; record a signal until hocp._interrupt takes over
if sys.argv[:1] == ["-m"] or sys.argv[:1] and sys.argv[0].rsplit("/", 1)[-1] == "hocp":
    import _signal
    for _s in (_signal.SIGINT, _signal.SIGTERM):   # (the C module: no Python-level import
        _signal.signal(_s, _early_signal)          # of signal.py inside the window)

#: submodule -> the public names it provides
_EXPORTS = {
    "analysis": ("cosine", "gain_synergies", "gap", "ucm_variance"),
    "controllers": ("HierarchicalController", "StateFeedback", "design_state_lq"),
    "derive": ("CompatibilityReport", "Derivation", "phi1", "phi1_sx"),
    "errors": ("DimensionError", "HocpError", "SolverError", "SpecError"),
    "highlevel": ("AffinePolicy", "FitHistory", "FitReport", "HighLevelModel", "HighLevelTrajOpt", "TrajOptResult", "design_reduced_lq", "design_trajopt", "fit_highlevel", "fit_rollouts", "iterate_fit", "passive_compatibility", "solve_trajopt"),
    "lowlevel": ("LowLevelController", "LowLevelSensitivity", "LowLevelStep", "Sensitivity", "lowlevel_sensitivity"),
    "lqr": ("tvlqr",),
    "model": ("Cost", "CostBreakdown", "Plant", "Problem", "Symbols", "Task", "discretize", "symbols"),
    "optimal": ("OptimalControl", "OptimalResult", "optimal_feedback", "solve_optimal"),
    "simulate": ("Rollouts", "simulate"),
    "plants": ("from_biomod", "from_urdf"),
    "spec": ("load_study",),
    "runner": ("run_study",),
    "parallel": ("DaskExecutor", "SerialExecutor", "UnitError", "open_executor"),
    "persist": ("load_controller", "load_model", "save_controller", "save_model"),
    "results": ("Run", "Trajectory", "load_run"),
    "sweep": ("run_sweep",),
    "plotting": ("plot_rollouts",),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}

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
    "run_sweep", "open_executor", "SerialExecutor", "DaskExecutor", "UnitError", "plot_rollouts",
]


def __getattr__(name: str):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'hocp' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    types.ModuleType.__setattr__(sys.modules[__name__], name, value)
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))


class _Package(types.ModuleType):
    """Keeps a public function that shares its submodule's name (``hocp.simulate``) from
    being replaced by the submodule when that is imported (the import system sets the
    package attribute of every submodule it loads)."""

    def __setattr__(self, name, value):
        if isinstance(value, types.ModuleType) and _WHERE.get(name) == name:
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
