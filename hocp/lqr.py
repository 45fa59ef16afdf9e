"""Finite-horizon, time-varying, affine linear-quadratic regulator (discrete Riccati recursion).

Minimise  sum_k [1/2 x^T Q_k x + q_k^T x + 1/2 u^T R_k u + r_k^T u + u^T S_k x]
          + 1/2 x_N^T Q_N x_N + q_N^T x_N
subject to x_{k+1} = A_k x_k + B_k u_k + c_k.

``control_noise`` = sigma adds the effect of control-multiplicative noise u (1 + sigma eps),
eps ~ N(0, I), on the expected cost-to-go: R_k + sigma^2 diag(diag(B_k^T P_{k+1} B_k))
(Todorov & Li's iLQG). The result is the policy u_k = K_k x_k + k_k.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _interrupt
from .errors import SolverError

__all__ = ["LQRSolution", "tvlqr"]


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
