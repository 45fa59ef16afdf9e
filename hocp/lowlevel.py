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

import casadi as ca
import clarabel
import numpy as np
import scipy.sparse as sp
from scipy.linalg.lapack import dpotrf, dpotrs

from ._fast import FastFunction
from .derive import Derivation, numeric_rank
from .errors import DimensionError, SolverError
from .highlevel import HighLevelModel
from .model import Cost, Problem

__all__ = ["LowLevelController", "LowLevelStep", "FORMS", "weighted_pinv_solve",
           "penalty_solve", "potential_solve", "CLARABEL_STATUS", "kkt_residuals"]

FORMS = ("explicit", "potential", "penalty", "qp")
_RANK_RTOL = 1e-10

#: Clarabel status -> hocp status vocabulary (DESIGN.md, house style 3).
CLARABEL_STATUS = {
    "Solved": "optimal", "AlmostSolved": "inaccurate",
    "PrimalInfeasible": "infeasible", "DualInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible", "AlmostDualInfeasible": "infeasible",
    "MaxIterations": "max-iterations", "MaxTime": "max-iterations",
    "NumericalError": "error", "InsufficientProgress": "error", "Unsolved": "error",
    "CallbackTerminated": "error",
}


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


def _chol_rank_ok(S: np.ndarray) -> np.ndarray | None:
    """Lower Cholesky factor of S if S is numerically positive definite, else None.

    LAPACK's dpotrf directly: numpy.linalg.cholesky costs ~8 us per small matrix."""
    L, info = dpotrf(S, lower=1, clean=0)
    if info != 0:
        return None
    dg = L.diagonal()           # scalar arithmetic: this runs at every explicit step
    d2min, d2max = float(dg.min()) ** 2, float(dg.max()) ** 2
    return L if d2min > _RANK_RTOL * max(d2max, float(np.abs(S).max())) else None


def chol_rank_ok_batch(S: np.ndarray) -> bool:
    """The test of :func:`_chol_rank_ok` on a stack (N, n, n) of symmetric matrices, vectorised:
    True when every one is numerically positive definite."""
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return False
    d2 = np.diagonal(L, axis1=1, axis2=2) ** 2
    return bool(np.all(d2.min(axis=1) > _RANK_RTOL * np.maximum(d2.max(axis=1), np.abs(S).max(axis=(1, 2)))))


def weighted_pinv_solve(X: np.ndarray, c: np.ndarray, W: np.ndarray,
                        W_inv: np.ndarray | None = None) -> np.ndarray | None:
    """u = W^-1 X^T (X W^-1 X^T)^-1 c (eq. 10-11).

    When X is rank deficient but the constraint is consistent (c in the range of X, as for
    y = [p; pd] whose first rows are identically satisfied, eq. 52) the weighted minimum-norm
    solution W^-1 X^T (X W^-1 X^T)^+ c is exact and returned; None when inconsistent.
    """
    return _explicit(X, c, W, W_inv)[0]


def _explicit(X, c, W, W_inv=None) -> tuple[np.ndarray | None, bool]:
    """(u, full_rank) for eq. 11; u None when rank deficient and inconsistent."""
    WiXt = np.linalg.solve(W, X.T) if W_inv is None else W_inv @ X.T
    S = X @ WiXt
    L = _chol_rank_ok(S)
    if L is not None:
        return WiXt @ dpotrs(L, c, lower=1)[0], True
    u = WiXt @ (np.linalg.pinv(S, rcond=_RANK_RTOL, hermitian=True) @ c)
    scale = np.abs(c).max() + np.abs(X).max() * np.abs(u).max() + 1e-300
    return (u if np.abs(X @ u - c).max() <= 1e-9 * scale else None), False


def potential_solve(X: np.ndarray, c: np.ndarray, W: np.ndarray, d: np.ndarray) -> np.ndarray | None:
    """min 1/2 u^T W u + u^T d s.t. X u = c as the square system [X; N^T W] u = [c; -N^T d]."""
    n_y, n_u = X.shape
    _, s, Vt = np.linalg.svd(X)
    r = int(np.sum(s > _RANK_RTOL * s[0])) if s.size and s[0] > 0 else 0
    if r < n_y:
        return None
    N = Vt[r:].T
    M = np.vstack([X, N.T @ W])
    return np.linalg.solve(M, np.concatenate([c, -N.T @ d]))


def penalty_solve(X, c, W, d, lb, ub, lambda1: float, lambda2: float,
                  max_iter: int = 50) -> tuple[np.ndarray, int]:
    """Eq. 15 with c(u) = |max(0, u - ub)|^2 + |max(0, lb - u)|^2, by semismooth Newton.

    The objective is convex piecewise quadratic; the active-set iteration terminates in
    finitely many steps. Returns u and the number of iterations.
    """
    H0 = W + 2.0 * lambda1 * X.T @ X
    g0 = 2.0 * lambda1 * X.T @ c - d
    bounded = np.isfinite(lb).any() or np.isfinite(ub).any()
    u = np.linalg.solve(H0, g0)
    if not bounded:
        return u, 1
    active_prev = None
    for it in range(1, max_iter + 1):
        lo, hi = u < lb, u > ub
        key = (lo.tobytes(), hi.tobytes())
        if key == active_prev:
            return u, it
        active_prev = key
        D = (lo | hi).astype(float)
        target = np.where(lo, lb, 0.0) + np.where(hi, ub, 0.0)
        u = np.linalg.solve(H0 + 2.0 * lambda2 * np.diag(D), g0 + 2.0 * lambda2 * D * target)
    return u, max_iter


def kkt_residuals(X, c, W, d, lb, ub, u, z) -> dict[str, float]:
    """KKT residuals of the QP of eq. 7 at (u, z) in Clarabel's sign convention.

    Constraint rows: [X; I (finite ub); -I (finite lb)] u + s = [c; ub; -lb], s in
    {0} x R+; stationarity W u + d + A^T z = 0, z_bounds >= 0, s_i z_i = 0.
    """
    iu, il = np.isfinite(ub), np.isfinite(lb)
    A = np.vstack([X, np.eye(len(u))[iu], -np.eye(len(u))[il]])
    b = np.concatenate([c, ub[iu], -lb[il]])
    s = b - A @ u
    n_eq = X.shape[0]
    zb, sb = z[n_eq:], s[n_eq:]
    return {"stationarity": float(np.abs(W @ u + d + A.T @ z).max()),
            "primal_eq": float(np.abs(s[:n_eq]).max()) if n_eq else 0.0,
            "primal_bounds": float(max(0.0, -sb.min())) if sb.size else 0.0,
            "dual_sign": float(max(0.0, -zb.min())) if zb.size else 0.0,
            "complementarity": float(np.abs(sb * zb).max()) if sb.size else 0.0}


class _ClarabelQP:
    """Persistent Clarabel solver for min 1/2 u^T W u + d^T u, X u = c, box bounds."""

    def __init__(self, n_y: int, n_u: int, lb: np.ndarray, ub: np.ndarray, settings: dict):
        self.n_y, self.n_u = n_y, n_u
        self.iu, self.il = np.isfinite(ub), np.isfinite(lb)
        self.b_bounds = np.concatenate([ub[self.iu], -lb[self.il]])
        n_b = int(self.iu.sum() + self.il.sum())
        self.m = n_y + n_b
        # dense pattern for P (upper triangle) and the X block; bound rows fixed
        rows, cols = np.triu_indices(n_u)
        order = np.lexsort((rows, cols))
        self.P_rows, self.P_cols = rows[order], cols[order]
        bound_rows = np.concatenate([np.nonzero(self.iu)[0], np.nonzero(self.il)[0]])
        bound_sign = np.concatenate([np.ones(self.iu.sum()), -np.ones(self.il.sum())])
        A_rows, A_cols, A_vals_fixed = [], [], []
        for j in range(n_u):
            A_rows += list(range(n_y))
            A_cols += [j] * n_y
            A_vals_fixed += [np.nan] * n_y
            for k in np.nonzero(bound_rows == j)[0]:
                A_rows.append(n_y + int(k))
                A_cols.append(j)
                A_vals_fixed.append(bound_sign[k])
        self.A_rows, self.A_cols = np.array(A_rows), np.array(A_cols)
        self.A_fixed = np.array(A_vals_fixed)
        self.A_var = np.isnan(self.A_fixed)
        self.cones = [clarabel.ZeroConeT(n_y)] + ([clarabel.NonnegativeConeT(n_b)] if n_b else [])
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.presolve_enable = False
        st.input_sparse_dropzeros = False
        st.chordal_decomposition_enable = False
        for k, v in settings.items():
            if not hasattr(st, k):
                raise TypeError(f"clarabel settings: unknown option {k!r}")
            setattr(st, k, v)
        self.settings = st
        self.solver = None
        self.rebuilds = 0

    def snap_active(self, u: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Clip to the box and put controls whose bound is active (dual > slack: an interior
        point stops ~1e-7 inside an active bound) exactly on that bound."""
        u = u.copy()
        zb = z[self.n_y:]
        n_up = int(self.iu.sum())
        up_idx, lo_idx = np.nonzero(self.iu)[0], np.nonzero(self.il)[0]
        ub_b, lb_b = self.b_bounds[:n_up], -self.b_bounds[n_up:]
        act_up = zb[:n_up] > ub_b - u[up_idx]
        act_lo = zb[n_up:] > u[lo_idx] - lb_b
        u[up_idx[act_up]] = ub_b[act_up]
        u[lo_idx[act_lo]] = lb_b[act_lo]
        return u

    def _data(self, X, W):
        P = W[self.P_rows, self.P_cols]
        A = self.A_fixed.copy()
        A[self.A_var] = X[self.A_rows[self.A_var], self.A_cols[self.A_var]]
        return P, A

    def solve(self, X, c, W, d):
        P_data, A_data = self._data(X, W)
        b = np.concatenate([c, self.b_bounds])
        if self.solver is None:
            P = sp.csc_matrix((P_data, (self.P_rows, self.P_cols)), shape=(self.n_u, self.n_u))
            A = sp.csc_matrix((A_data, (self.A_rows, self.A_cols)), shape=(self.m, self.n_u))
            P.data[:], A.data[:] = P_data, A_data   # keep explicit zeros in the pattern
            self.solver = clarabel.DefaultSolver(P, d, A, b, self.cones, self.settings)
            self.rebuilds += 1
        else:
            self.solver.update(P=P_data, q=d, A=A_data, b=b)
        sol = self.solver.solve()
        return np.array(sol.x), np.array(sol.z), CLARABEL_STATUS.get(str(sol.status).split(".")[-1], "error")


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
