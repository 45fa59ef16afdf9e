"""The low-level controller u(v, x) of Section 3.1, in the paper's four forms.

At each step the controller evaluates, in one CasADi call, the constraint of eq. 7

    X u = c,   X = H B (or H B~),   c = f(y) + G(y) v - H a (or - H a~)

(implicit method, eq. 37: c = G(y) v), the weight W = R(x) and the potential term
d = B^T grad g(x) (eq. 12; B~ in the predictive form), then solves

- ``explicit``   u = X_W^dagger c                                   (eq. 11, 37)
- ``potential``  [X; N^T W] u = [c; -N^T d], one linear solve       (eq. 13-14)
- ``penalty``    min l1 |c - X u|^2 + l2 c(u) + 1/2 u^T W u + d^T u (eq. 15)
- ``qp``         min 1/2 u^T W u + d^T u  s.t. X u = c, lb <= u <= ub (eq. 7), Clarabel.

Documented fallback: when X is rank deficient (explicit / potential) or the bounded QP is
infeasible or fails, the step returns the penalty-form solution (with the bound penalty
when bounds exist) and says so in ``LowLevelStep.fallback``. No step returns NaN: a
non-finite result raises :class:`~hocp.errors.SolverError` naming the state.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from .._fast import FastFunction
from ..derive import Derivation, numeric_rank
from ..errors import DimensionError, SolverError
from ..model import Cost, Problem
from .solvers import (_RANK_RTOL, _ClarabelQP, _chol_rank_ok, _explicit, penalty_solve,
                      potential_solve)

if TYPE_CHECKING:
    from ..highlevel.models import HighLevelModel

__all__ = ["LowLevelController", "LowLevelStep", "FORMS"]

FORMS = ("explicit", "potential", "penalty", "qp")


@dataclass(frozen=True)
class LowLevelStep:
    """One low-level solve: the control and its diagnostics."""

    u: np.ndarray
    residual: float            # max |X u - c|
    active_lower: np.ndarray   # bool per control
    active_upper: np.ndarray
    status: str                # optimal | inaccurate | infeasible | max-iterations | error
    form: str                  # the form that produced u
    fallback: str | None       # why the penalty form was used instead, if it was
    X: np.ndarray = field(repr=False)   # the constraint matrix of this step (H B or H B~)
    time_s: float
    duals: np.ndarray | None = None   # QP: Clarabel's z (equalities first, then bounds)
    full_rank: bool = False    # known to have full row rank (skips the rank computation)

    @cached_property
    def rank(self) -> int:
        """Numerical rank of X (computed when asked: not on the per-step path)."""
        return self.X.shape[0] if self.full_rank else _rank(self.X)


class LowLevelController:
    """u(v, x) for one task, high-level model and cost; ``step(v, x)`` returns a LowLevelStep.

    Parameters: ``form`` one of FORMS (default ``qp`` when the plant has bounds, else
    ``explicit``); ``predictive`` auto | always | never (Section 3.2, decided once at
    ``x_ref``, by default the problem's x0); ``lambda1``, ``lambda2`` for the penalty form
    (None: 1e8 and 1e8 times the scale ratio tr(W) / tr(X^T X) at each step);
    ``clarabel`` a dict of Clarabel settings passed through.
    """

    def __init__(self, problem: Problem, model: HighLevelModel, *, form: str | None = None,
                 predictive: str = "auto", lambda1: float | None = None,
                 lambda2: float | None = None, clarabel: dict | None = None, x_ref=None):
        plant, task = problem.plant, problem.task
        if model.task is not task:
            raise DimensionError("high-level model was declared on a different task")
        form = form or ("qp" if plant.bounded else "explicit")
        if form not in FORMS:
            raise ValueError(f"low-level form: expected one of {FORMS}, got {form!r}")
        if form == "potential" and task.g_expr is None:
            raise DimensionError("low-level form 'potential' needs a task potential g(x)")
        self.problem, self.model, self.form = problem, model, form
        #: the constructor's keyword settings (form resolved): enough, with the problem and the
        #: model, to build the same low level again (saving and reloading a controller)
        self.settings = {"form": form, "predictive": predictive, "lambda1": lambda1,
                         "lambda2": lambda2, "clarabel": dict(clarabel or {}),
                         "x_ref": None if x_ref is None else np.asarray(x_ref, float).tolist()}
        self.lb, self.ub = plant.u_lb, plant.u_ub
        self._bounded = plant.bounded
        self._no_active = np.zeros(plant.n_u, dtype=bool)
        self._no_active.flags.writeable = False
        self.lambda1, self.lambda2 = lambda1, lambda2
        self.p = problem.p
        x_ref = problem.x0 if x_ref is None else np.asarray(x_ref, float)
        self.derivation = Derivation(task, problem.dt, x_ref=x_ref, p_ref=self.p)
        self.report = self.derivation.compatibility(x_ref, self.p, predictive)
        self.terms = self._build_terms(problem.cost, self.report.predictive)
        self._terms_fast = FastFunction(self.terms)
        self.W_inv = (np.linalg.inv(np.array(problem.cost.R(x_ref, self.p), float))
                      if problem.cost.R_constant else None)
        self._qp = (_ClarabelQP(task.n_y, plant.n_u, self.lb, self.ub, dict(clarabel or {}))
                    if form == "qp" else None)
        if form != "qp" and clarabel:
            raise TypeError("clarabel settings given but the low-level form is not 'qp'")

    def _build_terms(self, cost: Cost, predictive: bool) -> ca.Function:
        """One Function (x, v, p) -> (X, c, W, d, y, Ha): everything a step needs."""
        d_, task, model = self.derivation, self.problem.task, self.model
        sym = task.plant.sym
        x, p = sym.x, sym.p
        v = ca.SX.sym("v", model.n_v)
        X = d_.HB_tilde_expr if predictive else d_.HB_expr
        Ha = d_.Ha_tilde_expr if predictive else d_.Ha_expr
        Bn = d_.B_tilde_expr if predictive else task.plant.B_expr
        f, G = model.fG(task.h_expr, p)
        c = ca.mtimes(G, v) if model.implicit else f + ca.mtimes(G, v) - Ha
        d = (ca.mtimes(Bn.T, ca.gradient(task.g_expr, x)) if task.g_expr is not None
             else ca.SX.zeros(sym.n_u, 1))
        return ca.Function("lowlevel_terms", [x, v, p], [X, c, cost.R_expr, d, task.h_expr, Ha],
                           ["x", "v", "p"], ["X", "c", "W", "d", "y", "Ha"])

    @property
    def n_v(self) -> int:
        return self.model.n_v

    def evaluate(self, v, x) -> tuple[np.ndarray, ...]:
        """X, c, W, d, y, Ha at (v, x) as numpy arrays."""
        X, c, W, d, y, Ha = self._terms_fast(x, v, self.p)
        return X, c.ravel(), W, d.ravel(), y.ravel(), Ha.ravel()

    def _lambdas(self, X, W) -> tuple[float, float]:
        scale = np.trace(W) / max(np.trace(X.T @ X), 1e-300)
        l1 = self.lambda1 if self.lambda1 is not None else 1e8 * scale
        l2 = self.lambda2 if self.lambda2 is not None else 1e8 * np.trace(W)
        return l1, l2

    def step(self, v, x) -> LowLevelStep:
        t0 = time.perf_counter()
        v = np.atleast_1d(np.asarray(v, float))
        if v.shape != (self.n_v,):
            raise DimensionError(f"low-level step: v must have {self.n_v} entries, got shape {v.shape}")
        X, c, W, d, _, _ = self.evaluate(v, x)
        return self.solve(X, c, W, d, t0)

    def solve(self, X, c, W, d, t0: float | None = None) -> LowLevelStep:
        """Solve the low-level problem for given data (used by ``step`` and by tests)."""
        t0 = time.perf_counter() if t0 is None else t0
        u, status, fallback, duals, full = None, "optimal", None, None, False
        form = self.form
        if form == "explicit":
            u, full = _explicit(X, c, W, self.W_inv)
            fallback = None if u is not None else "inconsistent rank-deficient X"
        elif form == "potential":
            u = potential_solve(X, c, W, d)
            full = u is not None
            fallback = None if full else "rank-deficient X"
        elif form == "qp":
            u, duals, status = self._qp.solve(X, c, W, d)
            if status not in ("optimal", "inaccurate") or not np.isfinite(u).all():
                fallback, u = f"qp {status}", None
            else:
                u = np.clip(self._qp.snap_active(u, duals), self.lb, self.ub)
        if u is None:
            l1, l2 = self._lambdas(X, W)
            u, _ = penalty_solve(X, c, W, d, self.lb, self.ub, l1, l2)
            u = np.clip(u, self.lb, self.ub)
            form = "penalty"
            if fallback is None:
                status = "optimal"
        if not np.isfinite(u).all():
            raise SolverError(f"low-level step produced a non-finite control (form {form}); "
                              "check the plant and task at this state")
        if self._bounded:
            tol = 1e-7 * (1.0 + np.abs(u))
            act_lo, act_hi = u <= self.lb + tol, u >= self.ub - tol
        else:
            act_lo = act_hi = self._no_active
        return LowLevelStep(u=u, residual=float(np.abs(X @ u - c).max()),
                            active_lower=act_lo, active_upper=act_hi,
                            status=status, form=form, fallback=fallback,
                            X=X, full_rank=full, time_s=time.perf_counter() - t0, duals=duals)

    def __repr__(self) -> str:
        return (f"LowLevelController(form={self.form!r}, predictive={self.report.predictive}, "
                f"implicit={self.model.implicit}, n_v={self.n_v})")


def _rank(X: np.ndarray) -> int:
    """Numerical rank of X: n_y when X X^T has a well-conditioned Cholesky factor (~2 us,
    the common case on the per-step path), else by singular values."""
    if X.size == 0:
        return 0
    if _chol_rank_ok(X @ X.T) is not None:
        return X.shape[0]
    return numeric_rank(X, _RANK_RTOL)
