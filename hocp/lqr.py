"""Finite-horizon, time-varying, affine linear-quadratic regulator (discrete Riccati recursion).

Minimise  sum_k [1/2 x^T Q_k x + q_k^T x + 1/2 u^T R_k u + r_k^T u + u^T S_k x]
          + 1/2 x_N^T Q_N x_N + q_N^T x_N
subject to x_{k+1} = A_k x_k + B_k u_k + c_k.

``control_noise`` = sigma adds the effect of control-multiplicative noise u (1 + sigma eps),
eps ~ N(0, I), on the expected cost-to-go: R_k + sigma^2 diag(diag(B_k^T P_{k+1} B_k))
(Todorov & Li's iLQG). The result is the policy u_k = K_k x_k + k_k.

Stationary linear feedback u = L x under control-multiplicative noise (Section 5.3's
telescopic arm): the infinite-horizon gain by iterating the recursion
(:func:`converged_lqr_gain`), the closed loop's exact moments (:func:`closed_loop_moments`) and
Monte Carlo rollouts (:func:`closed_loop_rollouts`), its mean-square stability
(:func:`ms_spectral_radius`), and the scalar gain of a rank-one loop that minimises its expected
cost (:func:`min_cost_scalar_gain`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _interrupt
from .errors import SolverError

__all__ = ["LQRSolution", "tvlqr", "converged_lqr_gain", "closed_loop_moments", "closed_loop_rollouts",
           "ms_spectral_radius", "min_cost_scalar_gain"]


@dataclass(frozen=True)
class LQRSolution:
    K: np.ndarray     # (N, n_u, n_x): u_k = K_k x_k + k_k
    k: np.ndarray     # (N, n_u)
    P: np.ndarray     # (N+1, n_x, n_x) value Hessians
    p: np.ndarray     # (N+1, n_x) value gradients

    def rollout(self, A, B, c, x0) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free trajectory of the policy from x0 through the same linear model."""
        N = self.K.shape[0]
        A, B = _as3(A, N), _as3(B, N)
        c = _seq_vec(c, N, A.shape[1])
        xs = [np.asarray(x0, float)]
        us = []
        for t in range(N):
            _interrupt.check()
            u = self.K[t] @ xs[-1] + self.k[t]
            us.append(u)
            xs.append(A[t] @ xs[-1] + B[t] @ u + c[t])
        return np.array(xs), np.array(us)


def _seq_vec(v, N, n):
    if v is None:
        return np.zeros((N, n))
    v = np.asarray(v, float)
    return np.broadcast_to(v, (N, n)) if v.ndim == 1 else v


def tvlqr(A, B, Q, R, QN, *, c=None, q=None, r=None, S=None, qN=None, N: int | None = None,
          control_noise: float = 0.0, control_nominal=None) -> LQRSolution:
    """Backward Riccati recursion. Matrices may be constant (2-D) or per step (3-D, length N).

    ``control_nominal`` (N, n_u): u is a deviation from a nominal u_bar, and the noise acts on
    the total control u_bar + u, which adds sigma^2 diag(B^T P B) u_bar to the linear control
    term (iLQG's noise-aware step on the nominal trajectory)."""
    A3 = np.asarray(A, float)
    if N is None:
        N = A3.shape[0] if A3.ndim == 3 else None
    if N is None:
        raise ValueError("tvlqr: give N when all matrices are constant")
    A, B = _as3(A, N), _as3(B, N)
    Q, R = _as3(Q, N), _as3(R, N)
    n_x, n_u = A.shape[1], B.shape[2]
    S = np.zeros((N, n_u, n_x)) if S is None else _as3(S, N)
    c, q, r = _seq_vec(c, N, n_x), _seq_vec(q, N, n_x), _seq_vec(r, N, n_u)
    ubar = None if control_nominal is None else _seq_vec(control_nominal, N, n_u)
    P = np.zeros((N + 1, n_x, n_x))
    p = np.zeros((N + 1, n_x))
    P[N] = np.asarray(QN, float)
    p[N] = np.zeros(n_x) if qN is None else np.asarray(qN, float)
    K = np.zeros((N, n_u, n_x))
    k = np.zeros((N, n_u))
    for t in range(N - 1, -1, -1):
        _interrupt.check()
        At, Bt, Pn = A[t], B[t], P[t + 1]
        pn = p[t + 1] + Pn @ c[t]
        BP = Bt.T @ Pn
        BPB = BP @ Bt
        Quu = R[t] + BPB + control_noise**2 * np.diag(np.diag(BPB))
        Qux = S[t] + BP @ At
        Qxx = Q[t] + At.T @ Pn @ At
        qu = r[t] + Bt.T @ pn
        if ubar is not None:
            qu = qu + control_noise**2 * np.diag(BPB) * ubar[t]
        qx = q[t] + At.T @ pn
        try:
            L = np.linalg.cholesky(0.5 * (Quu + Quu.T))
        except np.linalg.LinAlgError:
            raise SolverError(f"tvlqr: control Hessian not positive definite at step {t}") from None
        sol = np.linalg.solve(L.T, np.linalg.solve(L, np.column_stack([Qux, qu])))
        K[t], k[t] = -sol[:, :n_x], -sol[:, n_x]
        P[t] = Qxx + K[t].T @ Qux
        P[t] = 0.5 * (P[t] + P[t].T)
        p[t] = qx + K[t].T @ qu
    return LQRSolution(K, k, P, p)


def _as3(M, N):
    M = np.asarray(M, float)
    if M.ndim == 3:
        if M.shape[0] != N:
            raise ValueError(f"tvlqr: per-step matrix has {M.shape[0]} steps, expected {N}")
        return M
    return np.broadcast_to(M, (N,) + M.shape)


# -- stationary linear feedback under control-multiplicative noise ---------------------------
#
# The closed loop x+ = Ad x + Bd diag(1 + sigma eps) L x, eps ~ N(0, I), with one state
# (``driven``) set externally each step (a target the loop tracks), and the per-step cost
# dt (y^2 + R u^T u), y = H x (a task row), R a scalar.

def converged_lqr_gain(Ad, Bd, Q, R, *, tol: float = 1e-12, chunk: int = 500,
                       max_steps: int = 200_000) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Infinite-horizon gain u = L x of sum x^T Q x + u^T R u by iterating the Riccati recursion.

    Works with uncontrollable marginally stable states (where the value Hessian grows
    without bound but the gain converges, so a DARE solver does not apply). Returns (L, P of
    the last iterate, steps, relative change of L over the last chunk); raises if it has not
    converged.
    """
    n = Ad.shape[0]
    P, L_prev, steps = np.zeros((n, n)), None, 0
    while steps < max_steps:
        _interrupt.check()
        sol = tvlqr(Ad, Bd, 2.0 * Q, 2.0 * R, P, N=chunk)   # tvlqr charges 1/2 x^T Q x
        P, L = sol.P[0], sol.K[0]
        steps += chunk
        if L_prev is not None:
            change = float(np.abs(L - L_prev).max() / np.abs(L).max())
            if change <= tol:
                return L, P / 2.0, steps, change
        L_prev = L
    raise SolverError(f"Riccati recursion did not converge in {max_steps} steps (tol {tol})")


def closed_loop_moments(Ad, Bd, L, H, x0, driven: int, targets, sigma: float, R: float, dt: float) -> dict:
    """Exact mean and covariance of u = L x under u (1 + sigma eps), the state ``driven`` set
    to each target.

    x+ = M x + Bd diag(sigma eps) L x, M = Ad + Bd L, so m+ = M m and
    S+ = M S M^T + sigma^2 Bd diag(diag(L (S + m m^T) L^T)) Bd^T. ``targets`` is (T, N+1).
    Returns the means (T, N+1, n), the covariances (T, N+1, n, n) and the expected costs
    sum_k dt (y_k^2 + R u_k^T u_k) (T,).
    """
    tg = np.atleast_2d(np.asarray(targets, float))
    T, N = tg.shape[0], tg.shape[1] - 1
    n = Ad.shape[0]
    M = Ad + Bd @ L
    m = np.tile(np.asarray(x0, float), (T, 1))
    m[:, driven] = tg[:, 0]
    S = np.zeros((T, n, n))
    means, covs = np.zeros((T, N + 1, n)), np.zeros((T, N + 1, n, n))
    means[:, 0] = m
    cost = np.zeros(T)
    for k in range(N):
        _interrupt.check()
        second = S + m[:, :, None] * m[:, None, :]
        Uu = np.einsum("ij,tjk,lk->til", L, second, L)
        du = np.einsum("tii->ti", Uu)
        cost += dt * (np.einsum("i,tij,j->t", H, second, H) + R * du.sum(axis=1))
        S = np.einsum("ij,tjk,lk->til", M, S, M) + sigma**2 * np.einsum("ij,tj,kj->tik", Bd, du, Bd)
        m = m @ M.T
        m[:, driven] = tg[:, k + 1]
        means[:, k + 1], covs[:, k + 1] = m, S
    return {"mean": means, "cov": covs, "cost": cost}


def closed_loop_rollouts(Ad, Bd, L, H, x0, driven: int, target, eps: np.ndarray, sigma: float, R: float,
                         dt: float) -> dict:
    """Monte Carlo rollouts of u = L x with u_applied = u (1 + sigma eps[k, r]), the state
    ``driven`` set to ``target`` (N+1,) each step. ``eps`` has shape (steps, rollouts, n_u).
    Returns x (rollouts, steps+1, n), u (commanded) and the per-rollout cost
    sum_k dt (y_k^2 + R u_k^T u_k)."""
    N, n_r, n_u = eps.shape
    n = Ad.shape[0]
    X = np.zeros((n_r, N + 1, n))
    U = np.zeros((n_r, N, n_u))
    x = np.tile(np.asarray(x0, float), (n_r, 1))
    X[:, 0] = x
    for k in range(N):
        _interrupt.check()
        u = x @ L.T
        x = x @ Ad.T + (u * (1.0 + sigma * eps[k])) @ Bd.T
        x[:, driven] = target[k + 1]
        X[:, k + 1], U[:, k] = x, u
    y = X[:, :-1] @ H
    cost = dt * (np.sum(y**2, axis=1) + R * np.sum(U**2, axis=(1, 2)))
    return {"x": X, "u": U, "cost": cost}


def ms_spectral_radius(M, B, L, sigma: float) -> float:
    """Mean-square stability of x+ = M x + B diag(sigma eps) L x: the spectral radius of the
    covariance map S -> M S M^T + sigma^2 sum_i (B e_i e_i^T L) S (B e_i e_i^T L)^T (M, B, L
    restricted to the states that matter, e.g. the controllable ones)."""
    op = np.kron(M, M)
    for i in range(B.shape[1]):
        G = np.outer(B[:, i], L[i])
        op = op + sigma**2 * np.kron(G, G)
    return float(np.abs(np.linalg.eigvals(op)).max())


def min_cost_scalar_gain(K, H, cost, stable) -> tuple[float, float, float]:
    """g < 0 minimising ``cost(L)`` over L = g K H^T (a scalar feedback v = g y of y = H x
    realised by u = K v), among the mean-square stable ones (``stable(L)``): the stability
    limit g_crit by doubling, then bisection, then a bounded Brent search on (g_crit, 0).
    Returns (g, its cost, g_crit)."""
    from scipy.optimize import minimize_scalar
    L_of = lambda g: g * np.outer(K, H)  # noqa: E731
    lo, hi = 0.0, -1e-3
    while stable(L_of(hi)):
        if hi < -1e6:
            raise SolverError("min_cost_scalar_gain: the loop is stable for every g: no bracket")
        lo, hi = hi, 2.0 * hi
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(L_of(mid)) else (lo, mid)
    res = minimize_scalar(lambda g: float(cost(L_of(g))), bounds=(lo, 0.0), method="bounded",
                          options={"xatol": 1e-5 * abs(lo)})
    return float(res.x), float(res.fun), float(lo)
