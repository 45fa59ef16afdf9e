"""The pieces of iLQR on the high-level command v (Li & Todorov 2004, the paper's ref. 46):
the Riccati backward pass with Levenberg-Marquardt regularisation and iLQG-style noise
terms, and the backtracking line search. :mod:`hocp.highlevel.trajopt` composes them.

Backward pass, at each step from the end, with the derivatives D of
:meth:`~hocp.highlevel.augmented.AugmentedPlant.derivatives`:

    Q_x = l_x + A^T V_x,  Q_v = l_v + B^T V_x,  Q_xx = l_xx + A^T V_xx A,
    Q_vx = l_vx + B^T V_xx A,  Q_vv = l_vv + B^T V_xx B (+ mu I),
    k = -Q_vv^-1 Q_v,  K = -Q_vv^-1 Q_vx.

Noise (``noise_sigma`` = sigma > 0, control-multiplicative noise u (1 + sigma eps), as in
:func:`hocp.simulate`): the expected cost-to-go gains 1/2 sigma^2 sum_i u_i^2 F_u,i^T V_xx'
F_u,i; with u = u_bar + S_v dv + S_x dx its quadratic part adds sigma^2 S^T D S,
D = diag(F_u,i^T V_xx' F_u,i), to Q_vv, Q_vx and Q_xx, and its linear part sigma^2 S^T D u_bar
to Q_v and Q_x when ``noise_nominal`` (the full iLQG step: the nominal trajectory itself
becomes noise-aware). The expected cost the line search then compares is J plus the noise
term 1/2 sigma^2 sum_k u_k^T D_k u_k with the D of the last backward pass.

In general (``noise=(h, g)``, per step and control, :mod:`hocp.highlevel.noisy`) the noise
term is 1/2 sum_i c_i var_i(u), c = diag(F_u^T V_xx' F_u), and the pass adds S^T diag(c h) S
to the Hessians and S^T (c g) to the gradients, with h = 1/2 var''(u) (clamped at 0) and
g = 1/2 var'(u): for unclipped noise h = sigma^2 and g = sigma^2 u_bar, the case above.
"""
from __future__ import annotations

import numpy as np
from .. import _interrupt
from scipy.linalg.lapack import dpotrf, dpotrs

__all__ = ["backward_pass", "noise_diagonals", "ALPHAS", "backward_function", "CompiledBackward", "mu_floor",
           "raise_mu", "lower_mu"]

#: line-search step lengths tried, from the largest allowed down
ALPHAS = tuple(0.5 ** i for i in range(11))


def noise_diagonals(Fu: np.ndarray, Vxx_next: np.ndarray, sigma: float) -> np.ndarray:
    """sigma^2 diag(F_u,i^T V' F_u,i) at one step."""
    return sigma ** 2 * np.einsum("ij,ik,kj->j", Fu, Vxx_next, Fu)


def noise_coefficients(N: int, n_u: int, noise_sigma: float = 0.0, u_bar=None, noise=None):
    """(h, g) of the module docstring, (N, n_u) each: ``noise`` itself, or those of unclipped
    noise ``noise_sigma`` (g = 0 without ``u_bar``: only the gains see the noise)."""
    if noise is not None:
        return np.asarray(noise[0], float), np.asarray(noise[1], float)
    h = np.full((N, n_u), noise_sigma ** 2)
    g = np.zeros((N, n_u)) if u_bar is None else noise_sigma ** 2 * np.asarray(u_bar, float)
    return h, g


def backward_pass(D: dict, mu: float, noise_sigma: float = 0.0, u_bar: np.ndarray | None = None,
                  noise=None):
    """Riccati sweep; (k, K, (d1, d2), c (N, n_u)) or None when Q_vv + mu I is not positive
    definite at some step. The noise terms: ``noise`` = (h, g), or unclipped noise
    ``noise_sigma`` with (``u_bar`` (N, n_u)) or without the nominal terms (module docstring);
    c = diag(F_u^T V_xx' F_u), clamped at 0 where the noise is given as (h, g)."""
    A_all, B_all = D["A"], D["B"]
    N, n_x, n_v = B_all.shape
    n_u = D["Fu"].shape[2]
    noisy = noise is not None or noise_sigma > 0
    h_all, g_all = noise_coefficients(N, n_u, noise_sigma, u_bar, noise) if noisy else (None, None)
    Vx, Vxx = D["px"], D["pxx"]
    k_ff, K = np.zeros((N, n_v)), np.zeros((N, n_v, n_x))
    diags = np.zeros((N, D["Fu"].shape[2]))
    d1 = d2 = 0.0
    mu_eye = mu * np.eye(n_v)
    AT, BT = A_all.transpose(0, 2, 1), B_all.transpose(0, 2, 1)
    for t in range(N - 1, -1, -1):
        _interrupt.check()
        A, B = A_all[t], B_all[t]
        VA, BV = Vxx @ A, BT[t] @ Vxx
        Qx, Qv = D["lx"][t] + AT[t] @ Vx, D["lv"][t] + BT[t] @ Vx
        Qxx, Qvx = D["lxx"][t] + AT[t] @ VA, D["lvx"][t] + BT[t] @ VA
        Qvv = D["lvv"][t] + BV @ B
        c = np.einsum("ij,ik,kj->j", D["Fu"][t], Vxx, D["Fu"][t])
        if noise is not None:
            c = np.maximum(c, 0.0)
        diags[t] = c
        if noisy:
            Sv, Sx = D["Sv"][t], D["Sx"][t]
            dh, dg = c * h_all[t], c * g_all[t]
            SvD, SxD = Sv.T * dh, Sx.T * dh
            Qvv, Qvx, Qxx = Qvv + SvD @ Sv, Qvx + SvD @ Sx, Qxx + SxD @ Sx
            Qv, Qx = Qv + Sv.T @ dg, Qx + Sx.T @ dg
        L, info = dpotrf(0.5 * (Qvv + Qvv.T) + mu_eye, lower=1, clean=0)
        if info != 0:
            return None
        sol = dpotrs(L, np.column_stack([Qv, Qvx]), lower=1)[0]
        k, Kt = -sol[:, 0], -sol[:, 1:]
        KQ = Kt.T @ Qvv
        d1 += k @ Qv
        d2 += 0.5 * k @ Qvv @ k
        Vx = Qx + KQ @ k + Kt.T @ Qv + Qvx.T @ k
        Vxx = Qxx + KQ @ Kt + Kt.T @ Qvx + Qvx.T @ Kt
        Vxx = 0.5 * (Vxx + Vxx.T)
        k_ff[t], K[t] = k, Kt
    return k_ff, K, (d1, d2), diags


def _ldl_solve_sx(Q, B):
    """Q^-1 B for a small symmetric SX matrix by LDL^T without pivoting, and the smallest
    pivot relative to the largest diagonal entry (<= 0: Q is not positive definite)."""
    import casadi as ca
    n = Q.shape[0]
    L = [[ca.SX(0)] * n for _ in range(n)]
    d = [None] * n
    for j in range(n):
        d[j] = Q[j, j] - sum((L[j][k] ** 2 * d[k] for k in range(j)), ca.SX(0))
        for i in range(j + 1, n):
            L[i][j] = (Q[i, j] - sum((L[i][k] * L[j][k] * d[k] for k in range(j)), ca.SX(0))) / d[j]
    cols = []
    for c in range(B.shape[1]):
        y = [None] * n
        for i in range(n):
            y[i] = B[i, c] - sum((L[i][k] * y[k] for k in range(i)), ca.SX(0))
        x = [None] * n
        for i in range(n - 1, -1, -1):
            x[i] = y[i] / d[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), ca.SX(0))
        cols.append(ca.vertcat(*x))
    scale = ca.mmax(ca.fabs(ca.diag(Q))) + 1e-300
    pivot = ca.mmin(ca.vertcat(*d)) / scale
    return ca.horzcat(*cols), pivot


def backward_function(n_x: int, n_u: int, n_v: int, N: int):
    """The backward pass of :func:`backward_pass` as one CasADi Function (mapaccum over the
    reversed steps): (px, vec pxx, per-step data reversed, mu, clamp) -> (k, vec K, d1, d2,
    pivot, c), each per step in reversed order; the data end with the noise coefficients h, g
    of the step, and ``clamp`` 1 clamps c at 0 (the (h, g) form of :func:`backward_pass`)."""
    import casadi as ca
    Vx, Vxx = ca.SX.sym("Vx", n_x), ca.SX.sym("Vxx", n_x, n_x)
    A, B, Fu = ca.SX.sym("A", n_x, n_x), ca.SX.sym("B", n_x, n_v), ca.SX.sym("Fu", n_x, n_u)
    Sv, Sx = ca.SX.sym("Sv", n_u, n_v), ca.SX.sym("Sx", n_u, n_x)
    lx, lv = ca.SX.sym("lx", n_x), ca.SX.sym("lv", n_v)
    lxx, lvv, lvx = ca.SX.sym("lxx", n_x, n_x), ca.SX.sym("lvv", n_v, n_v), ca.SX.sym("lvx", n_v, n_x)
    mu, clamp = ca.SX.sym("mu"), ca.SX.sym("clamp")
    h, g = ca.SX.sym("h", n_u), ca.SX.sym("g", n_u)
    VA, BV = ca.mtimes(Vxx, A), ca.mtimes(B.T, Vxx)
    Qx, Qv = lx + ca.mtimes(A.T, Vx), lv + ca.mtimes(B.T, Vx)
    Qxx, Qvx, Qvv = lxx + ca.mtimes(A.T, VA), lvx + ca.mtimes(B.T, VA), lvv + ca.mtimes(BV, B)
    c = ca.sum1(Fu * ca.mtimes(Vxx, Fu)).T          # F_u,i^T V' F_u,i
    c = ca.if_else(clamp > 0.5, ca.fmax(c, 0), c)
    dh, dg = c * h, c * g
    SvD, SxD = Sv.T * ca.repmat(dh.T, n_v, 1), Sx.T * ca.repmat(dh.T, n_x, 1)
    Qvv, Qvx, Qxx = Qvv + ca.mtimes(SvD, Sv), Qvx + ca.mtimes(SvD, Sx), Qxx + ca.mtimes(SxD, Sx)
    Qv, Qx = Qv + ca.mtimes(Sv.T, dg), Qx + ca.mtimes(Sx.T, dg)
    Qs = 0.5 * (Qvv + Qvv.T)
    sol, pivot = _ldl_solve_sx(Qs + mu * ca.SX.eye(n_v), ca.horzcat(Qv, Qvx))
    k, Kt = -sol[:, 0], -sol[:, 1:]
    KQ = ca.mtimes(Kt.T, Qvv)
    d1, d2 = ca.dot(k, Qv), 0.5 * ca.bilin(Qvv, k, k)
    Vx_n = Qx + ca.mtimes(KQ, k) + ca.mtimes(Kt.T, Qv) + ca.mtimes(Qvx.T, k)
    Vxx_n = Qxx + ca.mtimes(KQ, Kt) + ca.mtimes(Kt.T, Qvx) + ca.mtimes(Qvx.T, Kt)
    Vxx_n = 0.5 * (Vxx_n + Vxx_n.T)
    data = [A, B, Fu, Sv, Sx, lx, lv, lxx, lvv, lvx, h, g]
    col = ca.vertcat(*[ca.vec(m) for m in data])
    acc = ca.vertcat(Vx, ca.vec(Vxx))
    step = ca.Function("backward_step", [acc, col, mu, clamp],
                       [ca.vertcat(Vx_n, ca.vec(Vxx_n)), k, ca.vec(Kt), d1, d2, pivot, c])
    return step.mapaccum("backward", N), [m.shape for m in data]


class CompiledBackward:
    """:func:`backward_pass` evaluated by the compiled Function of :func:`backward_function`
    (same result to round-off; one call for the whole horizon)."""

    def __init__(self, n_x: int, n_u: int, n_v: int, N: int, wrap):
        fn, self.shapes = backward_function(n_x, n_u, n_v, N)
        self.fn = wrap(fn)
        self.N, self.n_x, self.n_v, self.n_u = N, n_x, n_v, n_u
        self.keys = ("A", "B", "Fu", "Sv", "Sx", "lx", "lv", "lxx", "lvv", "lvx")

    def __call__(self, D: dict, mu: float, noise_sigma: float = 0.0, u_bar=None, noise=None):
        N, n_x, n_v = self.N, self.n_x, self.n_v
        cols = [D[k].reshape(N, -1, order="C") if D[k].ndim == 2 else
                D[k].transpose(0, 2, 1).reshape(N, -1) for k in self.keys]
        h, g = noise_coefficients(N, self.n_u, noise_sigma, u_bar, noise)
        data = np.hstack(cols + [h, g])[::-1].T
        acc0 = np.concatenate([D["px"], D["pxx"].T.reshape(-1)])
        out = self.fn(acc0, data, np.full((1, N), mu), np.full((1, N), 1.0 if noise is not None else 0.0))
        _, k, Kv, d1, d2, pivot, dn = out
        if not (pivot.min() > 0 and np.isfinite(k).all() and np.isfinite(Kv).all()):
            return None
        k_ff = k.T[::-1].copy()
        K = Kv.T[::-1].reshape(N, n_x, n_v).transpose(0, 2, 1).copy()
        return k_ff, K, (float(d1.sum()), float(d2.sum())), dn.T[::-1].copy()


def mu_floor(D: dict) -> float:
    """Smallest nonzero regularisation: 1e-6 of the mean diagonal of l_vv."""
    return max(1e-6 * float(np.mean(np.diagonal(D["lvv"], axis1=1, axis2=2))), 1e-300)


def raise_mu(mu: float, D: dict) -> float:
    """The Levenberg-Marquardt mu after a failed step: 10x, at least :func:`mu_floor`."""
    return max(10.0 * mu, mu_floor(D))


def lower_mu(mu: float, D: dict, mu0: float) -> float:
    """mu after an accepted step: a tenth, or ``mu0`` below :func:`mu_floor`."""
    mu = 0.1 * mu
    return mu if mu >= mu_floor(D) else mu0
