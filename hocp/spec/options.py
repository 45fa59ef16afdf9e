"""Vetted solver options and controller option checks of a spec.

A spec is untrusted: its ``ipopt:`` (``optimal`` controllers), ``clarabel:`` (low level) and
``trajopt:`` (``design: trajopt``) mappings are checked against fixed allow-lists here —
known names only; numbers finite and in range; strings only from a fixed set of choices;
no paths, files, nested mappings or lists. IPOPT options that read or write files
(``output_file``, ``option_file_name``, ``print_options_documentation``, library paths such
as ``hsllib``/``pardisolib``) are not on the list, so a spec cannot name them.

The Python API (``OptimalControl(ipopt=...)``, ``LowLevelController(clarabel=...)``) stays
open: its caller is trusted code and may pass any option the solver knows.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import SpecError
from .safeyaml import brief

__all__ = ["IPOPT_OPTIONS", "CLARABEL_OPTIONS", "check_solver_options", "check_matrix", "check_vector",
           "MAX_SOLVER_ITER"]

MAX_SOLVER_ITER = 1_000_000

# kinds: ("int", lo, hi) inclusive; ("float", lo, hi, lo_open) ; ("enum", {...}); ("bool",)
_POS = ("float", 0.0, math.inf, True)          # > 0
_NONNEG = ("float", 0.0, math.inf, False)      # >= 0
_UNIT = ("float", 0.0, 1.0, True)              # (0, 1]
_YESNO = ("enum", {"yes", "no"})
_ITER = ("int", 0, MAX_SOLVER_ITER)

#: IPOPT options a spec may set (name -> kind); everything else is refused
IPOPT_OPTIONS: dict[str, tuple] = {
    "max_iter": _ITER, "acceptable_iter": _ITER, "print_level": ("int", 0, 12),
    "print_frequency_iter": ("int", 1, MAX_SOLVER_ITER), "limited_memory_max_history": ("int", 0, 1000),
    "max_soc": ("int", 0, 100), "watchdog_shortened_iter_trigger": ("int", 0, 1000),
    "max_refinement_steps": ("int", 0, 1000), "min_refinement_steps": ("int", 0, 1000),
    "tol": _POS, "acceptable_tol": _POS, "constr_viol_tol": _POS, "dual_inf_tol": _POS,
    "compl_inf_tol": _POS, "acceptable_constr_viol_tol": _POS, "acceptable_dual_inf_tol": _POS,
    "acceptable_compl_inf_tol": _POS, "acceptable_obj_change_tol": _NONNEG, "mu_init": _POS,
    "mu_min": _POS, "mu_max": _POS, "mu_target": _NONNEG, "bound_push": _POS, "bound_frac": ("float", 0.0, 0.5, True),
    "bound_relax_factor": _NONNEG, "max_cpu_time": _POS, "max_wall_time": _POS, "obj_scaling_factor": _POS,
    "nlp_scaling_max_gradient": _POS, "nlp_scaling_min_value": _NONNEG, "diverging_iterates_tol": _POS,
    "constr_mult_init_max": _NONNEG, "warm_start_bound_push": _POS, "warm_start_bound_frac": ("float", 0.0, 0.5, True),
    "warm_start_mult_bound_push": _POS, "warm_start_slack_bound_push": _POS,
    "warm_start_slack_bound_frac": ("float", 0.0, 0.5, True), "slack_bound_push": _POS,
    "slack_bound_frac": ("float", 0.0, 0.5, True), "kappa_d": _NONNEG, "mu_linear_decrease_factor": ("float", 0.0, 1.0, True),
    "mu_superlinear_decrease_power": ("float", 1.0, 2.0, True), "barrier_tol_factor": _POS, "tiny_step_tol": _NONNEG,
    "point_perturbation_radius": _NONNEG, "bound_mult_init_val": _POS, "mu_allow_fast_monotone_decrease": _YESNO,
    "mu_strategy": ("enum", {"monotone", "adaptive"}), "mu_oracle": ("enum", {"probing", "loqo", "quality-function"}),
    "nlp_scaling_method": ("enum", {"none", "user-scaling", "gradient-based", "equilibration-based"}),
    "hessian_approximation": ("enum", {"exact", "limited-memory"}), "linear_solver": ("enum", {"mumps"}),
    "warm_start_init_point": _YESNO, "honor_original_bounds": _YESNO, "check_derivatives_for_naninf": _YESNO,
    "sb": _YESNO, "print_user_options": _YESNO, "print_timing_statistics": _YESNO, "accept_every_trial_step": _YESNO,
    "mehrotra_algorithm": _YESNO, "hessian_constant": _YESNO, "jac_c_constant": _YESNO, "jac_d_constant": _YESNO,
    "expect_infeasible_problem": _YESNO, "start_with_resto": _YESNO, "recalc_y": _YESNO,
    "least_square_init_primal": _YESNO, "least_square_init_duals": _YESNO,
    "fixed_variable_treatment": ("enum", {"make_parameter", "make_parameter_nodual", "make_constraint", "relax_bounds"}),
    "adaptive_mu_globalization": ("enum", {"kkt-error", "obj-constr-filter", "never-monotone-mode"}),
    "bound_mult_init_method": ("enum", {"constant", "mu-based"}),
    "limited_memory_update_type": ("enum", {"bfgs", "sr1"}),
    "alpha_for_y": ("enum", {"primal", "bound-mult", "min", "max", "full", "min-dual-infeas", "safer-min-dual-infeas",
                             "primal-and-full", "dual-and-full", "acceptor"}),
    "derivative_test": ("enum", {"none"}),
    "print_time": ("bool",),          # casadi's own timing printout (hocp hands it to casadi)
}

#: Clarabel settings a spec may set (name -> kind); everything else is refused
CLARABEL_OPTIONS: dict[str, tuple] = {
    "max_iter": _ITER, "time_limit": _POS, "verbose": ("bool",), "max_step_fraction": _UNIT,
    "tol_gap_abs": _POS, "tol_gap_rel": _POS, "tol_feas": _POS, "tol_infeas_abs": _POS, "tol_infeas_rel": _POS,
    "tol_ktratio": _POS, "reduced_tol_gap_abs": _POS, "reduced_tol_gap_rel": _POS, "reduced_tol_feas": _POS,
    "reduced_tol_infeas_abs": _POS, "reduced_tol_infeas_rel": _POS, "reduced_tol_ktratio": _POS,
    "equilibrate_enable": ("bool",), "equilibrate_max_iter": ("int", 0, 1000), "equilibrate_min_scaling": _POS,
    "equilibrate_max_scaling": _POS, "linesearch_backtrack_step": ("float", 0.0, 1.0, True),
    "min_switch_step_length": _UNIT, "min_terminate_step_length": _UNIT, "direct_kkt_solver": ("bool",),
    "direct_solve_method": ("enum", {"auto", "qdldl"}), "static_regularization_enable": ("bool",),
    "static_regularization_constant": _NONNEG, "static_regularization_proportional": _NONNEG,
    "dynamic_regularization_enable": ("bool",), "dynamic_regularization_eps": _NONNEG,
    "dynamic_regularization_delta": _NONNEG, "iterative_refinement_enable": ("bool",),
    "iterative_refinement_reltol": _NONNEG, "iterative_refinement_abstol": _NONNEG,
    "iterative_refinement_max_iter": ("int", 0, 1000), "iterative_refinement_stop_ratio": _POS,
    "presolve_enable": ("bool",), "chordal_decomposition_enable": ("bool",),
    "chordal_decomposition_merge_method": ("enum", {"none", "parent_child", "clique_graph"}),
    "chordal_decomposition_compact": ("bool",), "chordal_decomposition_complete_dual": ("bool",),
    "input_sparse_dropzeros": ("bool",), "max_threads": ("int", 0, 1024),
}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_kind(v, kind: tuple, path: str):
    what = kind[0]
    if what == "bool":
        if not isinstance(v, bool):
            raise SpecError(path, f"expected true or false, found {brief(v)}")
        return v
    if what == "enum":
        choices = kind[1]
        if not isinstance(v, str) or v not in choices:
            raise SpecError(path, f"expected one of {', '.join(sorted(choices))}, found {brief(v)}")
        return v
    if what == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise SpecError(path, f"expected an integer, found {brief(v)}")
        if not kind[1] <= v <= kind[2]:
            raise SpecError(path, f"must be an integer between {kind[1]} and {kind[2]:g}, found {brief(v)}")
        return v
    f = number_or_inf(v, path)
    lo, hi, lo_open = kind[1], kind[2], kind[3]
    if (f <= lo if lo_open else f < lo) or f > hi:
        rng = f"{'>' if lo_open else '>='} {lo:g}" + (f" and <= {hi:g}" if math.isfinite(hi) else "")
        raise SpecError(path, f"must be {rng}, found {brief(v)}")
    return v


def check_solver_options(d, allowed: dict[str, tuple], path: str, solver: str) -> dict:
    """A spec's solver-option mapping, each name on ``allowed`` and each value of its kind."""
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise SpecError(path, f"{solver} options: expected a mapping of option names to values, found {brief(d)}")
    out = {}
    for k, v in d.items():
        kp = f"{path}.{brief(k, 60) if not isinstance(k, str) else k[:60]}"
        if not isinstance(k, str) or k not in allowed:
            close = sorted(n for n in allowed if isinstance(k, str) and (k[:4] in n))[:6]
            raise SpecError(kp, f"{solver} option {brief(k, 60)} is not allowed in a spec (options that name "
                            f"files, paths or libraries never are){'; similar: ' + ', '.join(close) if close else ''}"
                            f" (see hocp.spec.options for the allowed ones)")
        if isinstance(v, (dict, list, tuple)):
            raise SpecError(kp, f"{solver} option values are numbers, true/false or a fixed word; found {brief(v)}")
        out[k] = _check_kind(v, allowed[k], kp)
    return out


def check_vector(v, n: int, path: str, what: str, *, inf_ok: bool = False) -> list[float]:
    """A list of exactly ``n`` finite numbers (``inf`` / ``-inf``, also as strings, if inf_ok)."""
    if not isinstance(v, list):
        raise SpecError(path, f"{what}: expected a list of {n} numbers, found {brief(v)}")
    if len(v) != n:
        raise SpecError(path, f"{what}: expected {n} entries, found {len(v)}")
    return [number_or_inf(e, f"{path}[{i}]", inf_ok=inf_ok) for i, e in enumerate(v)]


def number_or_inf(e, path: str, *, inf_ok: bool = False) -> float:
    """A finite number, or (``inf_ok``) +-inf given as ``.inf`` / ``-.inf`` or the strings
    ``inf`` / ``-inf`` (the form summary.json keeps them in)."""
    if inf_ok and isinstance(e, str) and e.strip().lower() in ("inf", "+inf", "-inf", ".inf", "-.inf", "+.inf"):
        return -math.inf if e.strip().startswith("-") else math.inf
    if not _is_number(e):
        raise SpecError(path, f"expected a number, found {brief(e)}")
    try:
        f = float(e)
    except OverflowError:            # an integer beyond the float range
        raise SpecError(path, f"expected a finite number, found {brief(e)}") from None
    if math.isnan(f) or (math.isinf(f) and not inf_ok) or (math.isfinite(f) and abs(f) > 1e300):
        raise SpecError(path, f"expected a finite number, found {brief(e)}")
    return f


def check_bounds(lb, ub, n: int | None, lb_path: str, ub_path: str, what: str = "entry",
                 names: list[str] | None = None) -> tuple:
    """Lower and upper bounds (either may be absent: None): each a number for every entry or
    a list of ``n`` (any length where ``n`` is None), finite or +-inf (``.inf``, ``inf``,
    ``'+inf'``, ``-inf``). A bound no value can meet is refused: a lower bound of +inf, an
    upper bound of -inf, a lower bound above its upper one (``lb = ub = -inf`` among them).
    Returns the two as the values given (a float for a number, a list for a list)."""
    def values(v, path):
        if v is None:
            return None
        if not isinstance(v, list):
            return number_or_inf(v, path, inf_ok=True)
        if n is not None and len(v) != n:
            raise SpecError(path, f"expected a number or {n} numbers (one per {what}), found {len(v)}")
        return [number_or_inf(e, f"{path}[{i}]", inf_ok=True) for i, e in enumerate(v)]

    def at(v, path, i):
        if isinstance(v, list):
            return (v[i], f"{path}[{i}]") if i < len(v) else (None, path)
        return v, path

    lo, hi = values(lb, lb_path), values(ub, ub_path)
    m = max([len(v) for v in (lo, hi) if isinstance(v, list)] or [n or 1])
    for i in range(m):
        label = f" for {what} {names[i]!r}" if names is not None and i < len(names) else ""
        a, pa = at(lo, lb_path, i) if lo is not None else (None, lb_path)
        b, pb = at(hi, ub_path, i) if hi is not None else (None, ub_path)
        if a is not None and a == math.inf:
            raise SpecError(pa, f"a lower bound of +inf{label}: no value is above it")
        if b is not None and b == -math.inf:
            raise SpecError(pb, f"an upper bound of -inf{label}: no value is below it")
        if a is not None and b is not None and a > b:
            raise SpecError(pa, f"lower bound {a:g} > upper bound {b:g}{label}")
    return lo, hi


def check_matrix(v, n: int, path: str, what: str, *, definite: str | None = None,
                 allow_scalar: bool = True) -> np.ndarray:
    """An n x n matrix given as a full matrix (list of rows), a diagonal list of n, or (if
    ``allow_scalar``) a number times the identity; ``definite`` 'psd' or 'pd' also checks
    symmetry and definiteness."""
    if _is_number(v) and allow_scalar:
        M = number_or_inf(v, path) * np.eye(n)
    elif isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        if len(v) != n:
            raise SpecError(path, f"{what}: expected {n} rows (a {n} x {n} matrix), found {len(v)}")
        rows = []
        for i, r in enumerate(v):
            if len(r) != n:
                raise SpecError(f"{path}[{i}]", f"{what}: expected {n} columns, found {len(r)}")
            rows.append([number_or_inf(e, f"{path}[{i}][{j}]") for j, e in enumerate(r)])
        M = np.array(rows, float)
    elif isinstance(v, list) and not any(isinstance(r, (list, dict)) for r in v):
        M = np.diag(check_vector(v, n, path, f"{what} (diagonal)"))
    else:
        forms = "a number, a diagonal list or" if allow_scalar else "a diagonal list or"
        raise SpecError(path, f"{what}: expected {forms} a {n} x {n} matrix (list of rows), found {brief(v)}")
    if definite:
        scale = max(1.0, float(np.abs(M).max()))
        if not np.allclose(M, M.T, rtol=1e-9, atol=1e-12 * scale):
            raise SpecError(path, f"{what}: must be symmetric")
        ev = np.linalg.eigvalsh(0.5 * (M + M.T))
        if definite == "pd" and not ev.min() > 1e-14 * scale:
            raise SpecError(path, f"{what}: must be positive definite (smallest eigenvalue {ev.min():.3g})")
        if definite == "psd" and ev.min() < -1e-12 * scale:
            raise SpecError(path, f"{what}: must be positive semidefinite (smallest eigenvalue {ev.min():.3g})")
    return M
