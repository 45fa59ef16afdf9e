"""The bounded low-level QP of eq. 7 as an exact active-set solve, in CasADi and in numpy.

The low level solves, at every step,

    min 1/2 u^T W u + d^T u   s.t.  X u = c,   lb <= u <= ub                  (eq. 7)

For a fixed active set (``lo``: u_i = lb_i, ``up``: u_i = ub_i, the other controls free)
the solution is one linear solve. With u = D_f z + b (b the active bounds, D_f = diag(free))
and A = D_f W D_f + D_a (positive definite), the KKT conditions give

    z = A^-1 (r - D_f X^T nu),  r = -D_f (d + W b),
    (X D_f A^-1 D_f X^T + eps I) nu = X D_f A^-1 r - (c - X b),

and the bound multipliers are the reduced gradient g = W u + d + X^T nu on the active
controls (g_i >= 0 at a lower, <= 0 at an upper bound). The active set is found by the
primal-dual active-set method (Hintermueller, Ito & Kunisch 2002, a semismooth Newton
method): lo = {u - g / W_ii < lb}, up = {u - g / W_ii > ub}, iterated from a warm start
(the previous step's or the nominal trajectory's set) until it repeats. The solution is
exact once the set is right, so every result is checked: a ``converged`` flag says the set
repeated, the bounds hold and the multiplier signs are right.

When the QP has no solution (the command v asks for more than the bounded controls can
give), the documented fallback is eq. 15 with the bounds kept as hard constraints (the limit
lambda2 -> infinity of its bound penalty):

    min 1/2 u^T (W + 2 lambda1 X^T X) u + (d - 2 lambda1 X^T c)^T u,  lb <= u <= ub,

the same machinery without the equality rows (``mode`` 0). Both problems are scaled before
they are solved (W by its mean diagonal, each row of X to unit norm), so that every
tolerance is relative.

Everything here exists twice, with one algorithm: in CasADi SX (:func:`qp_solve_sx`,
:func:`masked_solve_sx`, evaluated inside the compiled rollout and differentiated with the
active set held fixed) and in numpy (:func:`qp_solve`, the stepwise reference). Tests hold
them equal, and equal to Clarabel and to an enumeration of every active set. The same QP with
the state-limit rows l <= E u <= h of :mod:`.limits` is :mod:`.active_rows` (``qp_solve_sx``
hands it over when given ``rows``).
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["QPScaling", "qp_solve", "bound_duals", "qp_solve_sx", "masked_solve_sx", "ActiveSetResult",
           "PENALTY_WEIGHT", "ACTIVE_SET_ITERATIONS"]

#: lambda1 of the fallback (eq. 15) relative to the scaled problem (W ~ 1, unit rows of X).
PENALTY_WEIGHT = 1e6
#: active-set iterations of the compiled solve (warm-started; the set usually repeats after 1-2).
ACTIVE_SET_ITERATIONS = 6
#: the compiled solve takes the eq. 15 fallback only when its solution misses the scaled X u = c
#: by more than this (relative): the QP is then certainly infeasible
INFEASIBLE_MISS = 1e-5
_EPS = 1e-12          # regularisation of the dual block (rows of X that vanish)
_TOL = 1e-9           # feasibility / sign tolerances of the scaled problem


@dataclass(frozen=True)
class ActiveSetResult:
    """One numpy solve: u, the equality multipliers nu (unscaled), the active sets, whether
    the set converged, and the mode (1: eq. 7, 0: the eq. 15 fallback; -1: eq. 15 with the
    limit rows penalised, :mod:`.active_rows`). With limit rows: their active sets and
    multipliers rho (unscaled; >= 0 at a lower, <= 0 at an upper bound)."""

    u: np.ndarray
    nu: np.ndarray
    lo: np.ndarray
    up: np.ndarray
    converged: bool
    mode: int
    iterations: int
    rlo: np.ndarray | None = None
    rup: np.ndarray | None = None
    rho: np.ndarray | None = None


class QPScaling:
    """Objective scale w = mean diag W and row scales 1 / |X_i| (numpy and SX alike)."""

    @staticmethod
    def scales(X, W, lib):
        if lib is np:
            w = max(float(np.trace(W)) / W.shape[0], 1e-300)
            rn = np.sqrt(np.sum(X * X, axis=1))
            rs = 1.0 / np.maximum(rn, 1e-300 + 1e-12 * (rn.max() if rn.size else 0.0))
            return w, rs
        w = ca.fmax(ca.trace(W) / W.shape[0], 1e-300)
        rn = ca.sqrt(ca.sum2(X * X))
        rmax = ca.mmax(rn) if X.shape[0] else 0
        return w, 1.0 / ca.fmax(rn, 1e-300 + 1e-12 * rmax)


def _chol_factor_sx(A):
    """The Cholesky factor (no pivoting) of a symmetric positive definite SX matrix, as rows of
    SX lists."""
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = A[j, j] - sum((L[j][k] * L[j][k] for k in range(j)), ca.SX(0))
        L[j][j] = ca.sqrt(ca.fmax(s, 1e-300))
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))) / L[j][j]
    return L


def _chol_apply_sx(L, b):
    """A^-1 b from the factor of :func:`_chol_factor_sx` (b one column)."""
    n = len(L)
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum((L[i][k] * y[k] for k in range(i)), ca.SX(0))) / L[i][i]
    x = [None] * n
    for i in range(n - 1, -1, -1):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), ca.SX(0))) / L[i][i]
    return ca.vertcat(*x)


def _chol_solve_sx(A: ca.SX, B: ca.SX) -> ca.SX:
    """A^-1 B for a symmetric positive definite SX matrix A (Cholesky, no pivoting)."""
    L = _chol_factor_sx(A)
    cols = [_chol_apply_sx(L, B[:, c]) for c in range(B.shape[1])]
    return ca.horzcat(*cols) if cols else ca.SX(A.shape[0], 0)


def _problem_data(X, c, W, d, mode, lam, lib):
    """(H, h, E, e) of the mode's problem: eq. 7 (mode 1) or the eq. 15 fallback (mode 0)."""
    if lib is np:
        if mode:
            return W, d, X, c
        return W + 2 * lam * X.T @ X, d - 2 * lam * X.T @ c, X[:0], c[:0]
    H = W + (1 - mode) * 2 * lam * ca.mtimes(X.T, X)
    h = d - (1 - mode) * 2 * lam * ca.mtimes(X.T, c)
    return H, h, mode * X, mode * c


def _masked_np(H, h, E, e, lb, ub, lo, up, reg=None):
    """u, nu and the reduced gradient g for one active set (numpy; one KKT solve). ``reg``:
    the dual block's regularisation per row (default _EPS each)."""
    free = ~(lo | up)
    b = np.where(lo, lb, 0.0) + np.where(up, ub, 0.0)
    b[free] = 0.0
    u = b.copy()
    f = np.nonzero(free)[0]
    m = E.shape[0]
    nu = np.zeros(m)
    if f.size:
        K = np.empty((f.size + m, f.size + m))
        K[:f.size, :f.size] = H[np.ix_(f, f)]
        if m:
            Ef = E[:, f]
            K[:f.size, f.size:], K[f.size:, :f.size] = Ef.T, Ef
            K[f.size:, f.size:] = -_EPS * np.eye(m) if reg is None else -np.diag(reg)
        rhs = np.concatenate([-(h + H @ b)[f], e - E @ b]) if m else -(h + H @ b)[f]
        s = np.linalg.solve(K, rhs)
        u[f], nu = s[:f.size], s[f.size:]
    elif m:
        nu = np.linalg.lstsq(E @ E.T + (_EPS * np.eye(m) if reg is None else np.diag(reg)),
                             -(E @ (H @ u + h)), rcond=None)[0]
    g = H @ u + h + E.T @ nu
    return u, nu, g


def _check(u, g, Hd, E, e, lb, ub, lo, up, mode: int, lib):
    """Bounds, equality rows (mode 1) and multiplier signs of the scaled problem hold."""
    if lib is np:
        tol = _TOL * (1 + np.abs(u))
        ok = bool(np.all(u >= lb - tol) and np.all(u <= ub + tol))
        ok &= bool(np.all(g[lo] >= -_TOL * Hd[lo]) and np.all(g[up] <= _TOL * Hd[up]))
        if mode and E.shape[0]:
            ok &= bool(np.abs(E @ u - e).max() <= 1e-8 * (1 + np.abs(e).max()))
        return ok
    tol = _TOL * (1 + ca.fabs(u))
    ok = ca.logic_and(ca.mmin(u - lb + tol) >= 0, ca.mmin(ub - u + tol) >= 0)
    ok = ca.logic_and(ok, ca.mmin(lo * g + _TOL * Hd) >= 0)
    ok = ca.logic_and(ok, ca.mmax(up * g - _TOL * Hd) <= 0)
    if mode and E.shape[0]:
        res = ca.mmax(ca.fabs(ca.mtimes(E, u) - e))
        ok = ca.logic_and(ok, res <= 1e-8 * (1 + ca.mmax(ca.fabs(e))))
    return ok


def _scaled_np(X, c, W, d):
    w, rs = QPScaling.scales(X, W, np)
    return X * rs[:, None], c * rs, W / w, d / w, w, rs


def qp_solve(X, c, W, d, lb, ub, lo=None, up=None, *, mode: int = 1,
             max_iter: int = 20, scaled=None) -> ActiveSetResult:
    """One problem (``mode`` 1: eq. 7, 0: the eq. 15 fallback) by the primal-dual active-set
    method in numpy, from the warm start (lo, up) (default: no bound active). The method can
    cycle from a poor start: ``converged`` False then (the caller starts it again from an
    interior-point solution's active set, see :class:`~hocp.lowlevel.LowLevelController`).
    ``scaled``: the output of :func:`_scaled_np` for these data, when the caller has it."""
    lb, ub = np.asarray(lb, float), np.asarray(ub, float)
    if scaled is None:
        X, c, W, d = (np.asarray(a, float) for a in (X, c, W, d))
        scaled = _scaled_np(X, c, W, d)
    Xs, cs, Ws, ds, w, rs = scaled
    n = Ws.shape[0]
    lo = (np.zeros(n, bool) if lo is None else np.asarray(lo, bool)) & np.isfinite(lb)
    up = (np.zeros(n, bool) if up is None else np.asarray(up, bool)) & np.isfinite(ub) & ~lo
    H, h, E, e = _problem_data(Xs, cs, Ws, ds, mode, PENALTY_WEIGHT, np)
    Hd = np.diag(H).copy()
    fin_lb, fin_ub = np.isfinite(lb), np.isfinite(ub)
    for it in range(1, max_iter + 1):
        u, nu, g = _masked_np(H, h, E, e, lb, ub, lo, up)
        trial = u - g / Hd
        lo_n, up_n = (trial < lb) & fin_lb, (trial > ub) & fin_ub
        if np.array_equal(lo_n, lo) and np.array_equal(up_n, up):
            ok = _check(u, g, Hd, E, e, lb, ub, lo, up, mode, np)
            nu_out = nu * rs * w if mode else np.zeros(Xs.shape[0])
            return ActiveSetResult(u, nu_out, lo, up, ok, mode, it)
        lo, up = lo_n, up_n
    return ActiveSetResult(u, np.zeros(Xs.shape[0]), lo, up, False, mode, max_iter)


def bound_duals(X, W, d, u, nu, lo, up, lb, ub, limits=None) -> np.ndarray:
    """The multipliers of an exact eq. 7 solution in Clarabel's convention (rows
    [X; I (finite ub); -I (finite lb)], see :func:`hocp.lowlevel.kkt_residuals`): nu, then
    -g on active upper and g on active lower bounds, g = W u + d + X^T nu, zero elsewhere.
    ``limits`` (E, l, h, rho, rlo, rup): limit rows with their multipliers rho and active
    sets; g then has - E^T rho, and the rows [E (finite h); -E (finite l)] get -rho on the
    active upper and rho on the active lower rows."""
    g = W @ u + d + X.T @ nu
    iu, il = np.isfinite(ub), np.isfinite(lb)
    if limits is None:
        return np.concatenate([nu, np.where(up, -g, 0.0)[iu], np.where(lo, g, 0.0)[il]])
    E, l, h, rho, rlo, rup = limits
    g = g - E.T @ rho
    return np.concatenate([nu, np.where(up, -g, 0.0)[iu], np.where(lo, g, 0.0)[il],
                           np.where(rup, -rho, 0.0)[np.isfinite(h)], np.where(rlo, rho, 0.0)[np.isfinite(l)]])


def masked_solve_sx(X, c, W, d, lb, ub, lo, up, mode, lam: float = PENALTY_WEIGHT):
    """u and nu (of the scaled problem) for a given active set, as SX (differentiable in the
    data with the set held fixed). ``mode`` 1 is eq. 7, 0 the eq. 15 fallback."""
    w, rs = QPScaling.scales(X, W, ca)
    Xs, cs = X * ca.repmat(rs, 1, X.shape[1]), c * rs
    Ws, ds = W / w, d / w
    H, h, E, e = _problem_data(Xs, cs, Ws, ds, mode, lam, ca)
    m = X.shape[0]
    free = 1 - lo - up
    b = lo * lb + up * ub
    Df = ca.diag(free)
    A = ca.mtimes([Df, H, Df]) + ca.diag(lo + up)
    r = -free * (h + ca.mtimes(H, b))
    if m:
        DE = ca.mtimes(Df, E.T)
        Ai = _chol_solve_sx(A, ca.horzcat(r, DE))
        Air, AiE = Ai[:, 0], Ai[:, 1:]
        S = ca.mtimes(E, ca.mtimes(Df, AiE)) + (mode * _EPS + (1 - mode)) * ca.SX.eye(m)
        nu = _chol_solve_sx(S, ca.mtimes(E, ca.mtimes(Df, Air)) - (e - ca.mtimes(E, b)))
        z = Air - ca.mtimes(AiE, nu)
    else:
        nu = ca.SX(0, 1)
        z = _chol_solve_sx(A, r)
    u = ca.mtimes(Df, z) + b
    g = ca.mtimes(H, u) + h + (ca.mtimes(E.T, nu) if m else 0)
    return u, nu, g, (H, E, e)


def _pdas_sx(X, c, W, d, lbv, ubv, fin_lb, fin_ub, lo, up, mode: int, iterations: int):
    """``iterations`` active-set steps from (lo, up), frozen once the set repeats; (u, lo, up,
    ok) with ok the checked convergence."""
    done = ca.SX(0)
    u = g = None
    for _ in range(iterations):
        u_k, _, g_k, (H, E, e) = masked_solve_sx(X, c, W, d, lbv, ubv, lo, up, mode)
        trial = u_k - g_k / ca.diag(H)
        lo_n = ca.if_else(done, lo, (trial < lbv) * fin_lb)
        up_n = ca.if_else(done, up, (trial > ubv) * fin_ub)
        same = ca.logic_and(ca.mmax(ca.fabs(lo_n - lo)) == 0, ca.mmax(ca.fabs(up_n - up)) == 0)
        u = u_k if u is None else ca.if_else(done, u, u_k)
        g = g_k if g is None else ca.if_else(done, g, g_k)
        done = ca.logic_or(done, same)
        lo, up = lo_n, up_n
    ok = ca.logic_and(done, _check(u, g, ca.diag(H), E, e, lbv - 1e300 * (1 - fin_lb),
                                   ubv + 1e300 * (1 - fin_ub), lo, up, mode, ca))
    return u, lo, up, ok


def qp_solve_sx(X, c, W, d, lb, ub, lo0, up0, iterations: int = ACTIVE_SET_ITERATIONS,
                fallback_start: bool = False):
    """The compiled solve: active-set steps on eq. 7 from the warm start (lo0, up0), then, if
    they do not converge to a checked solution, from no active bound (a warm start from a
    quite different step can cycle where a cold one settles in 2-3 steps), then the eq. 15
    fallback. With ``fallback_start``, where all of these fail, eq. 7 once more from the
    fallback's active set: a feasible QP near its limit (X u = c just reachable within the
    bounds) on which the iteration cycles from both starts settles from there (under Figure 6's
    noise 39 of 1000 steps, each of which otherwise sends its rollout to the stepwise
    reference); then the fallback from the warm start, taken where it settles on a clearly
    infeasible QP (its iteration from no active bound did not). Returns (u, lo, up, mode, ok) as SX; ``ok`` 0 means nothing checked out (the
    caller falls back to the stepwise reference). With limit rows l <= E u <= h the solve is
    :func:`.active_rows.qp_solve_rows_sx`."""
    n = W.shape[0]
    fin_lb = ca.DM([1.0 if np.isfinite(v) else 0.0 for v in np.asarray(lb, float).ravel()])
    fin_ub = ca.DM([1.0 if np.isfinite(v) else 0.0 for v in np.asarray(ub, float).ravel()])
    lbv = ca.DM(np.where(np.isfinite(lb), lb, 0.0))
    ubv = ca.DM(np.where(np.isfinite(ub), ub, 0.0))
    zero = ca.SX.zeros(n, 1)
    args = (X, c, W, d, lbv, ubv, fin_lb, fin_ub)
    uw, low, upw, okw = _pdas_sx(*args, lo0 * fin_lb, up0 * fin_ub, 1, iterations)
    uc, loc, upc, okc = _pdas_sx(*args, zero, zero, 1, iterations)
    u0, lo0_, up0_, ok0 = _pdas_sx(*args, zero, zero, 0, iterations)
    # the fallback answers only a clearly infeasible QP: its solution then misses X u = c by
    # much more than its penalty leaves (~1e-6 relative); a QP whose active-set iteration did
    # not settle but which is feasible is left to the stepwise solve (ok = 0)
    rs = QPScaling.scales(X, W, ca)[1]
    Xs_, cs_ = X * ca.repmat(rs, 1, X.shape[1]), c * rs
    clear = INFEASIBLE_MISS * (1 + ca.mmax(ca.fabs(cs_)))
    infeasible = lambda u_: ca.mmax(ca.fabs(ca.mtimes(Xs_, u_) - cs_)) > clear if X.shape[0] else ca.SX(0)  # noqa: E731
    ok0 = ca.logic_and(ok0, infeasible(u0))
    ok1 = ca.logic_or(okw, okc)
    pick = lambda a, b, z: ca.if_else(okw, a, ca.if_else(okc, b, z))  # noqa: E731
    u, lo, up, mode, ok = pick(uw, uc, u0), pick(low, loc, lo0_), pick(upw, upc, up0_), ok1, ca.logic_or(ok1, ok0)
    if fallback_start:       # taken only where nothing above checked out: every other step as before
        # eq. 7 from the fallback's set, then eq. 15 from the warm start on a clearly infeasible QP
        for start, m in (((lo0_, up0_), 1), ((lo0 * fin_lb, up0 * fin_ub), 0)):
            ua, loa, upa, oka = _pdas_sx(*args, *start, m, iterations)
            oka = oka if m else ca.logic_and(oka, infeasible(ua))
            u, lo, up = ca.if_else(ok, u, ua), ca.if_else(ok, lo, loa), ca.if_else(ok, up, upa)
            mode, ok = (ca.logic_or(mode, oka) if m else mode), ca.logic_or(ok, oka)
    return u, lo, up, mode, ok
