"""The solvers behind one low-level step (Section 3.1): the weighted pseudo-inverse
(eq. 10-11), the null-space potential system (eq. 13-14), the penalty form (eq. 15) and the
bounded QP of eq. 7 (Clarabel), with the QP's KKT residuals for checking."""
from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp
from scipy.linalg.lapack import dpotrf, dpotrs

__all__ = ["weighted_pinv_solve", "penalty_solve", "potential_solve", "CLARABEL_STATUS",
           "kkt_residuals", "chol_rank_ok_batch"]

_RANK_RTOL = 1e-10

#: Clarabel tolerances for the scaled low-level QP (its defaults are 1e-8 absolute, which on
#: the unscaled arm QP, objectives 1e-7 to 1e-5, stopped ~1e-3 inside the bounds)
CLARABEL_TOLERANCES = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9,
                       "tol_ktratio": 1e-7, "max_iter": 100}

#: Clarabel status -> hocp status vocabulary (DESIGN.md, house style 3).
CLARABEL_STATUS = {
    "Solved": "optimal", "AlmostSolved": "inaccurate",
    "PrimalInfeasible": "infeasible", "DualInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible", "AlmostDualInfeasible": "infeasible",
    "MaxIterations": "max-iterations", "MaxTime": "max-iterations",
    "NumericalError": "error", "InsufficientProgress": "error", "Unsolved": "error",
    "CallbackTerminated": "error",
}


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
    finitely many steps. Returns u and the number of iterations. Each step solves
    (W' + 2 l1 X^T X) u = 2 l1 X^T c - d' in its well-conditioned dual form (:func:`_penalty_step`).
    """
    bounded = np.isfinite(lb).any() or np.isfinite(ub).any()
    u = _penalty_step(X, c, W, d, lambda1)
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
        u = _penalty_step(X, c, W + 2.0 * lambda2 * np.diag(D), d - 2.0 * lambda2 * D * target, lambda1)
    return u, max_iter


def _penalty_step(X, c, W, d, lambda1: float) -> np.ndarray:
    """argmin 1/2 u^T W u + d^T u + l1 |c - X u|^2. With mu = 2 l1 (c - X u) the optimum is
    u = W^-1 (X^T mu - d), (X W^-1 X^T + I / (2 l1)) mu = c + X W^-1 d: no 2 l1 X^T X added
    to W, so the error stays ~eps instead of ~l1 eps (at l1 = 1e8 the normal equations lost
    about 1e-8 of u). Without a penalty (l1 <= 0) the normal equations are solved directly."""
    if lambda1 <= 0 or not X.size:
        return np.linalg.solve(W + 2.0 * lambda1 * X.T @ X, 2.0 * lambda1 * X.T @ c - d)
    WiXt = np.linalg.solve(W, X.T)
    Wid = np.linalg.solve(W, d)
    S = X @ WiXt + np.eye(X.shape[0]) / (2.0 * lambda1)
    mu = np.linalg.solve(S, c + X @ Wid)
    return WiXt @ mu - Wid


def kkt_residuals(X, c, W, d, lb, ub, u, z, limits=None) -> dict[str, float]:
    """KKT residuals of the QP of eq. 7 at (u, z) in Clarabel's sign convention.

    Constraint rows: [X; I (finite ub); -I (finite lb)] u + s = [c; ub; -lb], s in
    {0} x R+; stationarity W u + d + A^T z = 0, z_bounds >= 0, s_i z_i = 0. ``limits``
    (E, l, h): limit rows l <= E u <= h, rows [E (finite h); -E (finite l)] after the bounds.
    """
    iu, il = np.isfinite(ub), np.isfinite(lb)
    A = np.vstack([X, np.eye(len(u))[iu], -np.eye(len(u))[il]])
    b = np.concatenate([c, ub[iu], -lb[il]])
    if limits is not None:
        E, l, h = limits
        ih, ilo = np.isfinite(h), np.isfinite(l)
        A = np.vstack([A, E[ih], -E[ilo]])
        b = np.concatenate([b, h[ih], -l[ilo]])
    s = b - A @ u
    n_eq = X.shape[0]
    zb, sb = z[n_eq:], s[n_eq:]
    return {"stationarity": float(np.abs(W @ u + d + A.T @ z).max()),
            "primal_eq": float(np.abs(s[:n_eq]).max()) if n_eq else 0.0,
            "primal_bounds": float(max(0.0, -sb.min())) if sb.size else 0.0,
            "dual_sign": float(max(0.0, -zb.min())) if zb.size else 0.0,
            "complementarity": float(np.abs(sb * zb).max()) if sb.size else 0.0}


class _ClarabelQP:
    """Persistent Clarabel solver for min 1/2 u^T W u + d^T u, X u = c, box bounds, and
    (``rows`` = (fin_lo, fin_hi) of n_l limit rows) l <= E u <= h: constraint rows
    [X; I (finite ub); -I (finite lb); E (finite h); -E (finite l)]."""

    def __init__(self, n_y: int, n_u: int, lb: np.ndarray, ub: np.ndarray, settings: dict,
                 rows: tuple[np.ndarray, np.ndarray] | None = None):
        self.n_y, self.n_u = n_y, n_u
        self.iu, self.il = np.isfinite(ub), np.isfinite(lb)
        self.b_bounds = np.concatenate([ub[self.iu], -lb[self.il]])
        n_b = int(self.iu.sum() + self.il.sum())
        self.n_b = n_b
        self.rows = rows
        self.rh, self.rl = (np.asarray(rows[1], bool), np.asarray(rows[0], bool)) if rows is not None else (None, None)
        n_r = int(self.rh.sum() + self.rl.sum()) if rows is not None else 0
        self.m = n_y + n_b + n_r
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
            A_rows += list(range(n_y + n_b, n_y + n_b + n_r))
            A_cols += [j] * n_r
            A_vals_fixed += [np.nan] * n_r
        self.A_rows, self.A_cols = np.array(A_rows), np.array(A_cols)
        self.A_fixed = np.array(A_vals_fixed)
        self.A_var = np.isnan(self.A_fixed)
        self.cones = (([clarabel.ZeroConeT(n_y)] if n_y else [])
                      + ([clarabel.NonnegativeConeT(n_b + n_r)] if n_b + n_r else []))
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.presolve_enable = False
        st.input_sparse_dropzeros = False
        st.chordal_decomposition_enable = False
        # the data arrive scaled (W ~ 1, unit rows of X): tolerances are then relative, and
        # tight ones let the active-set polish start from the right set
        for k, v in CLARABEL_TOLERANCES.items():
            setattr(st, k, v)
        for k, v in settings.items():
            if not hasattr(st, k):
                raise TypeError(f"clarabel settings: unknown option {k!r}")
            setattr(st, k, v)
        self.settings = st
        self.solver = None
        self.rebuilds = 0

    def fresh(self) -> "_ClarabelQP":
        """A solver with the same pattern and settings and no warm state."""
        other = object.__new__(_ClarabelQP)
        other.__dict__.update(self.__dict__)
        other.solver, other.rebuilds = None, 0
        return other

    def active_guess(self, u: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) bounds an interior-point solution holds active: the dual exceeds
        the slack (an interior point stops ~1e-7 inside an active bound)."""
        zb = z[self.n_y:self.n_y + self.n_b]
        n_up = int(self.iu.sum())
        up_idx, lo_idx = np.nonzero(self.iu)[0], np.nonzero(self.il)[0]
        ub_b, lb_b = self.b_bounds[:n_up], -self.b_bounds[n_up:]
        lo, up = np.zeros(self.n_u, bool), np.zeros(self.n_u, bool)
        up[up_idx] = zb[:n_up] > ub_b - u[up_idx]
        lo[lo_idx] = zb[n_up:] > u[lo_idx] - lb_b
        return lo, up & ~lo

    def row_guess(self, E: np.ndarray, l: np.ndarray, h: np.ndarray, u: np.ndarray,
                  z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) limit rows an interior-point solution holds active (dual > slack)."""
        zr = z[self.n_y + self.n_b:]
        n_h = int(self.rh.sum())
        Eu = E @ u
        rlo, rup = np.zeros(E.shape[0], bool), np.zeros(E.shape[0], bool)
        rup[self.rh] = zr[:n_h] > h[self.rh] - Eu[self.rh]
        rlo[self.rl] = zr[n_h:] > Eu[self.rl] - l[self.rl]
        return rlo, rup & ~rlo

    def _data(self, X, W, E=None):
        P = W[self.P_rows, self.P_cols]
        A = self.A_fixed.copy()
        if self.rows is None:
            A[self.A_var] = X[self.A_rows[self.A_var], self.A_cols[self.A_var]]
        else:
            M = np.vstack([X, np.zeros((self.n_b, self.n_u)), E[self.rh], -E[self.rl]])
            A[self.A_var] = M[self.A_rows[self.A_var], self.A_cols[self.A_var]]
        return P, A

    def solve(self, X, c, W, d, limits=None):
        """Solve for the data; ``limits`` (E, l, h) when the solver has limit rows."""
        if self.rows is None:
            P_data, A_data = self._data(X, W)
            b = np.concatenate([c, self.b_bounds])
        else:
            E, l, h = limits
            P_data, A_data = self._data(X, W, E)
            b = np.concatenate([c, self.b_bounds, h[self.rh], -l[self.rl]])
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


