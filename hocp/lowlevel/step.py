"""One low-level solve for given data: the four forms of :mod:`hocp.lowlevel.controller`
(explicit, potential, penalty, the bounded QP of eq. 7), the state-limit rows and the
documented fallbacks, and the step's record :class:`LowLevelStep`. The controller evaluates
X, c, W, d at (v, x); a :class:`StepSolver` (its Clarabel solvers warm-started step to step)
turns them into u."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..derive import numeric_rank
from ..errors import SolverError
from .active_rows import LIMIT_PENALTY_WEIGHT, qp_solve_rows, scaled_rows
from .active_set import PENALTY_WEIGHT, ActiveSetResult, _problem_data, _scaled_np, bound_duals, qp_solve
from .limits import StateLimits
from .solvers import _RANK_RTOL, _ClarabelQP, _chol_rank_ok, _explicit, penalty_solve, potential_solve

__all__ = ["LowLevelStep", "StepSolver"]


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
    mode: int = 1              # 1: the problem of the form; 0: the eq. 15 problem (fallback or penalty form);
                               # -1: eq. 15 with the state-limit rows penalised too (qp with limits)
    rows_lower: np.ndarray | None = None   # state-limit rows held at their lower / upper bound (None: no rows)
    rows_upper: np.ndarray | None = None

    @cached_property
    def rank(self) -> int:
        """Numerical rank of X (computed when asked: not on the per-step path)."""
        return self.X.shape[0] if self.full_rank else _rank(self.X)


class StepSolver:
    """u from (X, c, W, d) in the low level's ``form`` (control bounds ``lb``, ``ub``; ``n_rows``
    constraint rows; ``limits`` the state-limit rows or None; ``W_inv`` the constant W's
    inverse for the explicit form; ``lambdas`` the penalty weights, None for the defaults;
    ``clarabel`` Clarabel's settings)."""

    def __init__(self, form: str, lb: np.ndarray, ub: np.ndarray, n_rows: int, limits: StateLimits | None, *,
                 W_inv: np.ndarray | None = None, lambdas=(None, None), clarabel: dict | None = None):
        self.form, self.lb, self.ub, self.limits, self.W_inv = form, lb, ub, limits, W_inv
        self.lambda1, self.lambda2 = lambdas
        n_u = len(lb)
        self._bounded = bool(np.isfinite(lb).any() or np.isfinite(ub).any())
        self._no_active = np.zeros(n_u, dtype=bool)
        self._no_active.flags.writeable = False
        rows = (limits.fin_lo, limits.fin_hi) if limits is not None else None
        settings = dict(clarabel or {})
        self.qp = _ClarabelQP(n_rows, n_u, lb, ub, settings, rows) if form == "qp" else None
        self.qp_fallback = _ClarabelQP(0, n_u, lb, ub, settings, rows) if form == "qp" else None
        self.qp_soft = None
        if limits is not None:
            # eq. 15 with the rows penalised, as a QP in (u, s): + LIMIT weight |s|^2,
            # l <= E u - s <= h (s the rows' violation); its solution starts the exact solve
            inf = np.full(limits.n, np.inf)
            self.qp_soft = _ClarabelQP(0, n_u + limits.n, np.r_[lb, -inf], np.r_[ub, inf], settings, rows)

    def fresh(self) -> "StepSolver":
        """The same solver with fresh warm starts (another problem bound to the low level)."""
        import copy
        other = copy.copy(self)
        for name in ("qp", "qp_fallback", "qp_soft"):
            if getattr(self, name) is not None:
                setattr(other, name, getattr(self, name).fresh())
        return other

    def lambdas(self, X, W) -> tuple[float, float]:
        scale = np.trace(W) / max(np.trace(X.T @ X), 1e-300)
        l1 = self.lambda1 if self.lambda1 is not None else 1e8 * scale
        l2 = self.lambda2 if self.lambda2 is not None else 1e8 * np.trace(W)
        return l1, l2

    def _solve_qp(self, X, c, W, d):
        """Eq. 7 exactly: Clarabel on the scaled QP, then the active-set solve from its active
        set (exact, KKT checked); the eq. 15 fallback (hard bounds) the same way when the QP
        is infeasible. (u, lo, up, status, fallback, duals, mode)."""
        scaled = _scaled_np(X, c, W, d)
        Xs, cs, Ws, ds, _, _ = scaled
        u, z, status = self.qp.solve(Xs, cs, Ws, ds)
        if status in ("optimal", "inaccurate") and np.isfinite(u).all():
            lo, up = self.qp.active_guess(u, z)
            r = qp_solve(X, c, W, d, self.lb, self.ub, lo, up, mode=1, scaled=scaled)
            if r.converged:
                duals = bound_duals(X, W, d, r.u, r.nu, r.lo, r.up, self.lb, self.ub)
                return r.u, r.lo, r.up, "optimal", None, duals, 1
            status = "inaccurate"
        H, h = _problem_data(Xs, cs, Ws, ds, 0, PENALTY_WEIGHT, np)[:2]      # eq. 15
        u0, z0, st0 = self.qp_fallback.solve(np.zeros((0, len(d))), np.zeros(0), H, h)
        lo, up = (self.qp_fallback.active_guess(u0, z0) if np.isfinite(u0).all()
                  else (np.zeros(len(d), bool),) * 2)
        r = qp_solve(X, c, W, d, self.lb, self.ub, lo, up, mode=0, scaled=scaled)
        u = r.u if r.converged else np.clip(np.nan_to_num(u0), self.lb, self.ub)
        return u, r.lo, r.up, status, f"qp {status}", None, 0

    def solve(self, X, c, W, d, t0: float | None = None, *, limits=None) -> LowLevelStep:
        """Solve the low-level problem for given data (used by ``step`` and by tests);
        ``limits`` the state-limit rows (E, l, h) at the step's state (:meth:`limit_rows`),
        required when the controller has them."""
        t0 = time.perf_counter() if t0 is None else t0
        if (limits is None) != (self.limits is None):
            raise ValueError("LowLevelController.solve: " + (
                "this low level keeps state limits: pass limits=ll.limit_rows(x)" if limits is None
                else "limits given but this low level has no state-limit rows"))
        if limits is not None:
            return self._solve_limited(X, c, W, d, limits, t0)
        u, status, fallback, duals, full, act = None, "optimal", None, None, False, None
        form, mode = self.form, 1
        if form == "explicit":
            u, full = _explicit(X, c, W, self.W_inv)
            fallback = None if u is not None else "inconsistent rank-deficient X"
        elif form == "potential":
            u = potential_solve(X, c, W, d)
            full = u is not None
            fallback = None if full else "rank-deficient X"
        elif form == "qp":
            u, lo, up, status, fallback, duals, mode = self._solve_qp(X, c, W, d)
            act = (lo, up)
            form = "qp" if mode else "penalty"
        if u is None:
            l1, l2 = self.lambdas(X, W)
            u, _ = penalty_solve(X, c, W, d, self.lb, self.ub, l1, l2)
            u = np.clip(u, self.lb, self.ub)
            form, mode = "penalty", 0
            if fallback is None:
                status = "optimal"
        if not np.isfinite(u).all():
            raise SolverError(f"low-level step produced a non-finite control (form {form}); "
                              "check the plant and task at this state")
        if act is not None:
            act_lo, act_hi = act
        elif self._bounded:
            tol = 1e-7 * (1.0 + np.abs(u))
            act_lo, act_hi = u <= self.lb + tol, u >= self.ub - tol
        else:
            act_lo = act_hi = self._no_active
        return LowLevelStep(u=u, residual=float(np.abs(X @ u - c).max()) if X.size else 0.0,
                            active_lower=act_lo, active_upper=act_hi,
                            status=status, form=form, fallback=fallback,
                            X=X, full_rank=full, time_s=time.perf_counter() - t0, duals=duals,
                            mode=mode)

    def _solve_limited(self, X, c, W, d, limits, t0) -> LowLevelStep:
        """The QP with state-limit rows (:mod:`hocp.lowlevel.active_rows`) and its fallbacks:
        eq. 7 with the rows (mode 1); when infeasible, eq. 15 with the rows hard (mode 0,
        fallback ``"qp <status>; eq. 15, state limits hard"``); when that is infeasible too
        (the limits cannot be kept with the control bounds alone), eq. 15 with the rows
        penalised (mode -1, ``"...; eq. 15, state limits penalised"``)."""
        E, l, h = limits
        scaled, rsc = _scaled_np(X, c, W, d), scaled_rows(E, l, h)
        Xs, cs, Ws, ds, _, _ = scaled
        Es, ls, hs, _ = rsc
        u, z, status = self.qp.solve(Xs, cs, Ws, ds, (Es, ls, hs))
        r, note = None, None
        if status in ("optimal", "inaccurate") and np.isfinite(u).all():
            r = self._polish(scaled, rsc, self.qp, u, z, 1)
            if r is None:
                status = "inaccurate"
        if r is None:
            H, hv = _problem_data(Xs, cs, Ws, ds, 0, PENALTY_WEIGHT, np)[:2]
            u0, z0, st0 = self.qp_fallback.solve(np.zeros((0, len(d))), np.zeros(0), H, hv, (Es, ls, hs))
            if st0 in ("optimal", "inaccurate") and np.isfinite(u0).all():
                r = self._polish(scaled, rsc, self.qp_fallback, u0, z0, 0)
                note = f"qp {status}; eq. 15, state limits hard"
            if r is None:
                r = self._solve_soft(scaled, rsc, H, hv)
                note = f"qp {status}; eq. 15, state limits penalised" + ("" if r.converged else " (inexact)")
        if r.mode == 1:
            duals = bound_duals(X, W, d, r.u, r.nu, r.lo, r.up, self.lb, self.ub, (E, l, h, r.rho, r.rlo, r.rup))
            status = "optimal"
        else:
            duals = None
        if not np.isfinite(r.u).all():
            raise SolverError("low-level step produced a non-finite control (qp with state limits); "
                              "check the plant and task at this state")
        return LowLevelStep(u=r.u, residual=float(np.abs(X @ r.u - c).max()) if X.size else 0.0,
                            active_lower=r.lo, active_upper=r.up, status=status,
                            form="qp" if r.mode == 1 else "penalty", fallback=note, X=X,
                            time_s=time.perf_counter() - t0, duals=duals, mode=r.mode,
                            rows_lower=r.rlo, rows_upper=r.rup)

    def _polish(self, scaled, rsc, qp, u, z, mode):
        """The exact solve of ``mode`` from Clarabel's active set, then from a cold start;
        None when neither checks out."""
        Es, ls, hs, _ = rsc
        lo, up = qp.active_guess(u, z)
        rlo, rup = qp.row_guess(Es, ls, hs, u, z)
        r = qp_solve_rows(scaled, rsc, self.lb, self.ub, lo, up, rlo, rup, mode=mode)
        if not r.converged:
            r = qp_solve_rows(scaled, rsc, self.lb, self.ub, mode=mode)
        return r if r.converged else None

    def _solve_soft(self, scaled, rsc, H, hv):
        """Mode -1: Clarabel on the QP in (u, s) of eq. 15 with the rows penalised, its active
        set (violated rows: s != 0) polished by the exact solve; Clarabel's u (clipped to the
        bounds) when that does not check out (``converged`` False)."""
        Es, ls, hs, _ = rsc
        n, n_l = H.shape[0], Es.shape[0]
        P = np.zeros((n + n_l, n + n_l))
        P[:n, :n], P[n:, n:] = H, 2 * LIMIT_PENALTY_WEIGHT * np.eye(n_l)
        Ext = np.hstack([Es, -np.eye(n_l)])
        us, zs, st = self.qp_soft.solve(np.zeros((0, n + n_l)), np.zeros(0), P, np.r_[hv, np.zeros(n_l)],
                                         (Ext, ls, hs))
        guess = {}
        if np.isfinite(us).all():
            lo, up = self.qp_soft.active_guess(us, zs)
            s = us[n:]
            tol = 1e-9 * (1 + np.abs(Es @ us[:n]))
            guess = dict(lo=lo[:n], up=up[:n], rlo=s < -tol, rup=s > tol)
        r = qp_solve_rows(scaled, rsc, self.lb, self.ub, **guess, mode=-1, max_iter=60)
        if not r.converged:
            r = qp_solve_rows(scaled, rsc, self.lb, self.ub, mode=-1, max_iter=60)
        if not r.converged:
            u = np.clip(np.nan_to_num(us[:n]), self.lb, self.ub)
            r = ActiveSetResult(u, r.nu, r.lo, r.up, False, -1, r.iterations, r.rlo, r.rup, r.rho)
        return r


def _rank(X: np.ndarray) -> int:
    """Numerical rank of X: n_y when X X^T has a well-conditioned Cholesky factor (~2 us,
    the common case on the per-step path), else by singular values."""
    if X.size == 0:
        return 0
    if _chol_rank_ok(X @ X.T) is not None:
        return X.shape[0]
    return numeric_rank(X, _RANK_RTOL)
