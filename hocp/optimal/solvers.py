"""The NLP solvers of the reference optimum and their statuses: IPOPT and fatrop through casadi.

IPOPT status -> hocp status (DESIGN.md, house style 3) is the explicit map
:data:`IPOPT_STATUS`. ``Restoration_Failed`` maps to ``infeasible``: the restoration phase
is entered when IPOPT cannot reduce the constraint violation, and for hocp's problems (smooth
dynamics, box bounds, exact derivatives) its failure means it found no feasible point; the
IPOPT name is kept in ``message`` for anyone who wants to tell the two apart. Any status not
in the map is ``error``, and so is any non-finite solution, whatever IPOPT said.

Inaccurate but feasible: IPOPT stops with ``Search_Direction_Becomes_Too_Small`` (or
``Feasible_Point_Found``, ``Error_In_Step_Computation``) when it cannot improve any more,
typically at the optimum within round-off. Such a stop is ``optimal_inaccurate`` (usable,
like ``optimal``; :data:`OK_STATUSES`) when the returned point is finite and feasible: its
max constraint violation (dynamics, x0, bounds) is at most :data:`FEASIBLE_TOL` x (1 + max
|w|). The message then says so and gives the violation and IPOPT's last dual infeasibility.
Otherwise it stays ``error``.

fatrop (casadi's plugin, a Riccati-based interior point for the stage-wise problem) returns
an integer only: 0 converged, -1 an exception, 1 anything else. :data:`FATROP_STATUS` maps
them, and :func:`classify_fatrop` reads a 1 as IPOPT's statuses would be read: at the
iteration limit ``max-iterations``; before it at an infeasible point ``infeasible`` (fatrop
stops when its restoration phase cannot reduce the violation, IPOPT's Restoration_Failed);
at a feasible point ``optimal_inaccurate`` as above. fatrop has no objective scaling option:
its objective is the cost times 1 / dt (:func:`fatrop_objective_scale`, the reason of
:func:`ipopt_defaults`; ``obj_scaling_factor`` in ``fatrop=`` sets another factor, as in
``ipopt=``), divided out again in the result. Nor can casadi set its
``bound_relax_factor``: fatrop widens every bound b by 1e-8 max(1, |b|), and its optimum sits
that far outside an active bound (2e-8 on a torque limit of 2), below IPOPT's by ~1e-8
relative; hocp hands it bounds narrowed by the same amount (:func:`fatrop_bounds`), so the
returned point respects the declared bounds as IPOPT's does (to ~1e-15).
"""
from __future__ import annotations

from typing import Any, Mapping

import casadi as ca
import numpy as np

from .._codegen import compiled_nlpsol
from ..errors import SolverError
from ..status import OK_STATUSES
from ..model import Problem

__all__ = ["SOLVERS", "DEFAULT_SOLVER", "IPOPT_STATUS", "FATROP_STATUS", "OK_STATUSES", "INACCURATE_FEASIBLE",
           "FEASIBLE_TOL", "DEFAULT_IPOPT", "DEFAULT_FATROP", "ipopt_defaults", "fatrop_objective_scale",
           "fatrop_bounds",
           "classify_ipopt", "classify_fatrop", "solver_options", "build_solver"]

#: the NLP solvers of :class:`~hocp.optimal.OptimalControl`
SOLVERS = ("ipopt", "fatrop")
#: the default. fatrop reached IPOPT's optimum (within 1e-6, mostly 1e-12) from every start of the
#: bundled problems in 0.6-1.0x IPOPT's time (benchmarks/RESULTS.md, "IPOPT or fatrop"), but it is
#: not reliably better: it returns 0 / 1 / -1 only (infeasible and iteration-limited stops are
#: inferred here, not diagnosed by the solver), runs on without stopping from a start with an
#: infinite gradient (refused before it runs), widens bounds unless they are narrowed for it, and
#: needs its objective scaled by hand; the ``ipopt=`` options, the spec's ``ipopt:`` key and the
#: messages the runs report are IPOPT's. So IPOPT stays the default and fatrop is opt-in.
DEFAULT_SOLVER = "ipopt"

#: IPOPT ``return_status`` -> hocp status. Anything not listed is ``error``.
IPOPT_STATUS: dict[str, str] = {
    "Solve_Succeeded": "optimal",
    "Solved_To_Acceptable_Level": "inaccurate",
    "Infeasible_Problem_Detected": "infeasible",
    "Restoration_Failed": "infeasible",
    "Maximum_Iterations_Exceeded": "max-iterations",
    "Maximum_CpuTime_Exceeded": "max-iterations",
    "Maximum_WallTime_Exceeded": "max-iterations",
    "Search_Direction_Becomes_Too_Small": "error",
    "Diverging_Iterates": "error",
    "User_Requested_Stop": "error",
    "Feasible_Point_Found": "error",
    "Error_In_Step_Computation": "error",
    "Not_Enough_Degrees_Of_Freedom": "error",
    "Invalid_Problem_Definition": "error",
    "Invalid_Option": "error",
    "Invalid_Number_Detected": "error",
    "Unrecoverable_Exception": "error",
    "NonIpopt_Exception_Thrown": "error",
    "Insufficient_Memory": "error",
    "Internal_Error": "error",
}

#: fatrop's return code -> hocp status before :func:`classify_fatrop` reads a 1
FATROP_STATUS: dict[int, str] = {0: "optimal", 1: "error", -1: "error"}
#: the message of each fatrop return code
FATROP_MESSAGE: dict[int, str] = {0: "Fatrop_Converged", 1: "Fatrop_Not_Converged", -1: "Fatrop_Exception"}

#: IPOPT stops that are usable when the point is feasible (``optimal_inaccurate``)
INACCURATE_FEASIBLE = ("Search_Direction_Becomes_Too_Small", "Feasible_Point_Found", "Error_In_Step_Computation")
#: the relative constraint violation up to which such a point counts as feasible
FEASIBLE_TOL = 1e-6

#: hocp's IPOPT defaults; each is overridden by the same key in ``ipopt=``. A reference
#: optimum should be tighter than the controllers it judges: ``tol`` 1e-10 (IPOPT: 1e-8).
#: With ``bound_relax_factor`` 0 the iterates never leave the bounds, so the returned optimum
#: respects them exactly and no final projection separates IPOPT's objective from the cost
#: of the returned trajectory. See also :func:`ipopt_defaults` (objective scaling 1/dt).
DEFAULT_IPOPT = {"print_level": 0, "sb": "yes", "tol": 1e-10, "bound_relax_factor": 0.0}
#: hocp's fatrop defaults (overridden by ``fatrop=``): the same tolerance as IPOPT's
DEFAULT_FATROP = {"print_level": 0, "tol": 1e-10}


def ipopt_defaults(problem: Problem) -> dict:
    """:data:`DEFAULT_IPOPT` plus ``obj_scaling_factor`` = 1 / dt.

    Every running-cost term carries a factor dt, so gradients and bound multipliers are
    O(dt); an interior point then stops ~mu / multiplier away from an active bound, which at
    dt = 0.01 costs ~1e-7 relative accuracy. Scaling the objective by 1/dt (IPOPT unscales
    f and the multipliers it returns) gives O(1) multipliers per step.
    """
    return {**DEFAULT_IPOPT, "obj_scaling_factor": 1.0 / problem.dt}


def fatrop_objective_scale(problem: Problem, fatrop: Mapping[str, Any] | None = None) -> float:
    """The factor on fatrop's objective: ``obj_scaling_factor`` of the ``fatrop=`` dict (hocp's
    key, named after IPOPT's: fatrop has no such option), else 1 / dt as :func:`ipopt_defaults`
    scales IPOPT's."""
    value = (fatrop or {}).get("obj_scaling_factor", 1.0 / problem.dt)
    if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
        raise ValueError(f"fatrop obj_scaling_factor: expected a number > 0, got {value!r}")
    return float(value)


#: fatrop's bound relaxation factor (its option bound_relax_factor, which casadi cannot set)
FATROP_BOUND_RELAX = 1e-8


def fatrop_bounds(lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds that fatrop's relaxation widens back to (lb, ub): each finite bound moved inwards
    by 1e-8 max(1, |b|), unless that would cross the other (equal bounds are fixed
    variables, which fatrop does not relax)."""
    lb, ub = np.array(lb, float), np.array(ub, float)
    fin_l, fin_u = np.isfinite(lb), np.isfinite(ub)
    d_lb = np.where(fin_l, FATROP_BOUND_RELAX * np.maximum(1.0, np.abs(np.where(fin_l, lb, 0.0))), 0.0)
    d_ub = np.where(fin_u, FATROP_BOUND_RELAX * np.maximum(1.0, np.abs(np.where(fin_u, ub, 0.0))), 0.0)
    ok = ~(fin_l & fin_u) | (np.where(fin_l & fin_u, ub - lb, np.inf) > 2 * (d_lb + d_ub))
    lo = np.where(ok, lb + d_lb, lb)
    hi = np.where(ok, ub - d_ub, ub)
    return lo, hi


def classify_ipopt(message: str, w: np.ndarray, viol: np.ndarray, inf_du: float | None = None) -> tuple[str, str]:
    """(status, message) of an IPOPT stop in :data:`INACCURATE_FEASIBLE`: ``optimal_inaccurate``
    at a finite, feasible point (module docstring), else ``error``; the message says which."""
    v = float(np.max(viol)) if np.size(viol) else 0.0
    tol = FEASIBLE_TOL * (1.0 + (float(np.max(np.abs(w))) if np.size(w) else 0.0))
    du = "" if inf_du is None else f", last dual infeasibility {inf_du:.3g}"
    if np.isfinite(w).all() and np.isfinite(v) and v <= tol:
        return "optimal_inaccurate", (f"{message}: IPOPT stopped short of its tolerance at a feasible point "
                                      f"(max constraint violation {v:.3g}{du}); kept as optimal_inaccurate")
    return "error", f"{message} at an infeasible point (max constraint violation {v:.3g}{du})"


def classify_fatrop(code: int, iterations: int, max_iter: int, w: np.ndarray, viol: np.ndarray) -> tuple[str, str]:
    """(status, message) of fatrop's return ``code`` (module docstring)."""
    message = FATROP_MESSAGE.get(code, f"Fatrop_Return_{code}")
    status = FATROP_STATUS.get(code, "error")
    if code != 1 or not np.isfinite(w).all():
        return status, message
    if iterations >= max_iter:
        return "max-iterations", f"{message}: the iteration limit ({max_iter})"
    v = float(np.max(viol)) if np.size(viol) else 0.0
    if np.isfinite(v) and v <= FEASIBLE_TOL * (1.0 + float(np.max(np.abs(w), initial=0.0))):
        return "optimal_inaccurate", (f"{message}: fatrop stopped short of its tolerance at a feasible point "
                                      f"(max constraint violation {v:.3g}); kept as optimal_inaccurate")
    return "infeasible", (f"{message}: fatrop stopped after {iterations} iterations at an infeasible point "
                          f"(max constraint violation {v:.3g}; its restoration phase found no feasible point)")


def _user_dict(opts, name: str) -> dict:
    if opts is not None and not isinstance(opts, Mapping):
        raise TypeError(f"{name}: expected a dict of {name.upper()} options, got {type(opts).__name__}")
    return dict(opts or {})


def solver_options(solver: str, problem: Problem, n_g: int, *, expand: bool,
                   ipopt: Mapping[str, Any] | None = None, fatrop: Mapping[str, Any] | None = None) -> dict:
    """casadi's nlpsol options of ``solver`` with hocp's defaults, each overridden by the same
    key in the user's dict (``print_time``, casadi's own timing printout, goes to casadi)."""
    if solver not in SOLVERS:
        raise ValueError(f"solver: expected one of {', '.join(SOLVERS)}, got {solver!r}")
    mine, other = (ipopt, fatrop) if solver == "ipopt" else (fatrop, ipopt)
    if other is not None:
        given = "ipopt" if solver == "fatrop" else "fatrop"
        raise TypeError(f"{given}= options given with solver={solver!r}; pass them as {solver}= "
                        f"or choose solver={given!r}")
    user = _user_dict(mine, solver)
    opts = {"expand": bool(expand), "error_on_fail": False, "print_time": bool(user.pop("print_time", False))}
    if solver == "ipopt":
        for key, value in {**ipopt_defaults(problem), **user}.items():
            opts[f"ipopt.{key}"] = value
        return opts
    user.pop("obj_scaling_factor", None)          # hocp's, applied in the objective (fatrop_objective_scale)
    opts.update({"structure_detection": "auto", "equality": [True] * n_g,
                 "fatrop": {**DEFAULT_FATROP, **user}})
    return opts


def _check_fatrop_options(opts: dict) -> None:
    """casadi passes fatrop's options on at the first solve: try them on a two-stage problem
    now, so a bad one raises at construction like IPOPT's."""
    w = ca.MX.sym("w", 5)
    g = ca.vertcat(w[2] - w[0] - w[1], w[0] - 1, w[4] - w[2] - w[3])
    probe = ca.nlpsol("probe", "fatrop", {"x": w, "f": ca.sumsqr(w), "g": g},
                      {**opts, "equality": [True] * 3, "fatrop": {**opts["fatrop"], "print_level": 0}})
    probe(x0=0, lbg=0, ubg=0)


def build_solver(nlp: dict, solver: str, options: dict, *, codegen: bool = False) -> ca.Function:
    """The casadi nlpsol Function; with ``codegen`` its functions compiled to C
    (:func:`hocp._codegen.compiled_nlpsol`, the VM as fallback). Raises SolverError when
    casadi rejects the NLP or its options."""
    try:
        if solver == "fatrop":
            _check_fatrop_options(options)
        if codegen:
            hess = options.get("ipopt.hessian_approximation", options.get("fatrop", {}).get("hessian_approximation"))
            compiled = compiled_nlpsol("hocp_optimal", solver, nlp, options, key=f"hessian={hess}")
            if compiled is not None:
                return compiled
        return ca.nlpsol("hocp_optimal", solver, nlp, options)
    except RuntimeError as exc:
        raise SolverError(f"OptimalControl: casadi rejected the NLP or its {solver} options "
                          f"(check the {solver}= dict): {exc}") from None
