"""The noise-aware optimum: iLQG (Todorov & Li 2005, the paper's ref. 38) whose forward model
and cost-to-go use the noise the simulator applies (:class:`hocp.noise.ControlNoise`,
clipping included).

The plant receives u_tilde with mean m(u) and variance v(u) per control (exact moments of the
clipped Gaussian). Along a nominal commanded trajectory u_bar the mean state follows

    x_bar_{k+1} = F(x_bar_k, m(u_bar_k))

(for hocp's Euler step, affine in u, this is the exact conditional mean), and the noise adds
w_k = F_u (u_tilde - m(u)) with covariance F_u diag(v(u)) F_u^T, whose expected effect on the
cost-to-go is 1/2 sum_i v_i(u) c_i, c = diag(F_u^T V_xx' F_u). The backward pass expands

    Q_u  = l_u + (F_u M)^T V_x' + 1/2 c * v'(u),           M = diag(m'(u))
    Q_uu = l_uu + (F_u M)^T V_xx' (F_u M) + diag(1/2 c * v''(u))_+,
    Q_ux = l_ux + (F_u M)^T V_xx' F_x,      Q_xx = l_xx + F_x^T V_xx' F_x,

(c clamped at 0, the curvature of m dropped: Gauss-Newton) (the curvature of m and of the noise term joining Q_uu where they are convex) and solves the box-constrained QP
of the commanded control (lb <= u_bar + du <= ub, :func:`hocp.optimal.boxqp.box_qp`) for the
step k and the gains K (zero rows for controls held at a bound). The forward pass rolls the
mean model out under u = clip(u_bar + alpha k + K (x - x_bar)) for all line-search steps
alpha at once and accepts the largest whose model cost J(x, u) + 1/2 sum_k c_k . v(u_k)
decreases by an Armijo fraction of the expected decrease. Levenberg-Marquardt mu I on Q_uu,
raised x10 on a failure, lowered x0.1 after a success.

The result's ``expected_cost`` is the model's E[J] of the final policy: the cost of the mean
trajectory plus 1/2 sum_k sum_i v_i(u_k) (F_u^T P_{k+1} F_u)_ii, with P the closed loop's value
Hessians (policy evaluation: P_k = l_xx + K^T (l_uu + diag(1/2 c var''(u))) K + K^T l_ux + l_ux^T K
+ A_cl^T P_{k+1} A_cl, A_cl = F_x + F_u M K, the noise term because the feedback spreads u and
with it the noise's variance). With unclipped noise (m = u, v = sigma^2 u^2) every term is the
classical iLQG's.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

from .. import _interrupt
from .._fast import FastFunction
from ..controllers import StateFeedback
from ..errors import DimensionError
from ..model import Problem
from ..noise import ControlNoise
from .boxqp import box_qp
from .feedback import trajectory_lq

__all__ = ["ILQGResult", "NoiseAwareILQG", "ALPHAS"]

#: line-search steps, tried all at once in one batched rollout
ALPHAS = tuple(0.5 ** i for i in range(11))


@dataclass(frozen=True)
class ILQGResult:
    """The noise-aware nominal and its feedback: u = clip(u + K (x - x), lb, ub)."""

    x: np.ndarray               # (N+1, n_x) mean trajectory of the model
    u: np.ndarray               # (N, n_u) nominal commanded controls
    K: np.ndarray               # (N, n_u, n_x) gains: du = K dx (zero rows on held controls)
    K_full: np.ndarray          # (N, n_u, n_x) the gains of every control (-Q_uu^-1 Q_ux)
    expected_cost: float        # the model's E[J] of this policy (module docstring)
    mean_cost: float            # J of the mean trajectory and the nominal controls
    iterations: int
    status: str                 # optimal | max-iterations | inaccurate
    message: str
    sigma: float
    solve_time_s: float
    start: str = "given"
    history: tuple = field(default_factory=tuple)   # model cost after each accepted step

    def summary(self) -> dict:
        return {"expected_cost": self.expected_cost, "mean_cost": self.mean_cost, "iterations": self.iterations,
                "status": self.status, "start": self.start, "solve_time_s": self.solve_time_s}


@lru_cache(maxsize=16)
def _batch_functions(plant, task, cost, dt: float, integrator: str, N: int, n_batch: int):
    """F over a batch of states (n_x, n_batch) with one parameter vector, the running cost over
    N x n_batch samples and the terminal cost over n_batch (built once per structure)."""
    from ..model import discretize
    sym = plant.sym
    F = discretize(plant, dt, integrator)
    X, U = ca.SX.sym("X", sym.n_x, n_batch), ca.SX.sym("U", sym.n_u, n_batch)
    p = ca.SX.sym("p", sym.p.numel())
    Fb = ca.Function("F_batch", [X, U, p], [F.map(n_batch)(X, U, ca.repmat(p, 1, n_batch))])
    running = dt * (cost.q_expr + 0.5 * ca.bilin(cost.R_expr, sym.u, sym.u))
    L = ca.Function("l_dt", [sym.t, sym.x, sym.u, sym.p], [running]).map(N * n_batch)
    phi = ca.Function("phi", [sym.x, sym.p], [cost.terminal_expr]).map(n_batch)
    return FastFunction(Fb), L, phi


def _psd(M: np.ndarray) -> np.ndarray:
    """The positive semidefinite part of a symmetric matrix."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.maximum(w, 0.0)) @ V.T


@lru_cache(maxsize=16)
def _contracted_hessian(plant, dt: float, integrator: str) -> FastFunction:
    """(x, w, p, lam) -> d^2 (lam . F(x, w, p)) / dx^2 (the second-order dynamics term of DDP)."""
    from ..model import discretize
    sym = plant.sym
    w, lam = ca.SX.sym("w", sym.n_u), ca.SX.sym("lam", sym.n_x)
    F = discretize(plant, dt, integrator)(sym.x, w, sym.p)
    return FastFunction(ca.Function("Fxx_lam", [sym.x, w, sym.p, lam], [ca.hessian(ca.dot(lam, F), sym.x)[0]]))


@lru_cache(maxsize=16)
def _forward_function(plant, task, cost, dt: float, integrator: str, N: int, n_batch: int, noise_key: tuple):
    """The line search's rollouts of the mean model as one CasADi Function (a mapaccum over
    the steps, mapped over the step lengths): (x0 (n_x, B), columns (n_col, N B), alpha (1, N B),
    p (n_p, N B)) -> (x_{k+1}, u_k, l_k + the noise term) per step; the columns of a step are
    [u_bar; k; vec K; x_bar; c; t]."""
    from ..model import discretize
    sigma, lb, ub, clip = noise_key
    noise = ControlNoise(sigma, np.array(lb), np.array(ub), clip)
    sym = plant.sym
    n_x, n_u = sym.n_x, sym.n_u
    x, p, alpha = sym.x, sym.p, ca.SX.sym("alpha")
    col = ca.SX.sym("col", 2 * n_u + n_u * n_x + n_x + n_u + 1)
    o = 2 * n_u + n_u * n_x
    ub_, k = col[:n_u], col[n_u:2 * n_u]
    K = ca.reshape(col[2 * n_u:o], n_u, n_x)
    xb, c, t = col[o:o + n_x], col[o + n_x:o + n_x + n_u], col[-1]
    lo = ca.DM(np.where(np.isfinite(lb), lb, -1e300))
    hi = ca.DM(np.where(np.isfinite(ub), ub, 1e300))
    u = ca.fmin(ca.fmax(ub_ + alpha * k + ca.mtimes(K, x - xb), lo), hi)
    m, var = noise.moments_expr(u)
    xn = discretize(plant, dt, integrator)(x, m, p)
    q = ca.substitute(cost.q_expr, sym.t, t)
    l = dt * (q + 0.5 * ca.bilin(cost.R_expr, u, u)) + 0.5 * ca.dot(c, var)
    step = ca.Function("ilqg_step", [x, col, alpha, p], [xn, u, l])
    return FastFunction(step.mapaccum("ilqg_forward", N).map(n_batch))


class NoiseAwareILQG:
    """iLQG of ``problem`` under ``noise`` (module docstring): ``max_iter`` accepted steps,
    relative tolerance ``tol`` on the decrease of the model cost."""

    def __init__(self, problem: Problem, noise: ControlNoise, *, max_iter: int = 100, tol: float = 1e-4,
                 mu_max: float = 1e10, second_order: bool = False, merit: str = "model"):
        if not isinstance(noise, ControlNoise) or noise.n_u != problem.plant.n_u:
            raise DimensionError(f"NoiseAwareILQG: expected a ControlNoise for {problem.plant.n_u} controls")
        self.problem, self.noise = problem, noise
        self.max_iter, self.tol, self.mu_max = int(max_iter), float(tol), float(mu_max)
        #: DDP's V_x . F_xx term (its positive semidefinite part) in Q_xx
        self.second_order = bool(second_order)
        #: the line search's merit: "model" (the mean trajectory's cost and the noise terms of the
        #: backward pass) or "predicted" (the trial policy's own E[J], policy evaluation)
        if merit not in ("model", "predicted"):
            raise ValueError(f"merit: expected 'model' or 'predicted', got {merit!r}")
        self.merit = merit
        if self.second_order:
            self._Fxx = _contracted_hessian(problem.plant, problem.dt, problem.integrator)
        pr = problem
        self.N, self.n_x, self.n_u = pr.steps, pr.plant.n_x, pr.plant.n_u
        self.lb, self.ub = pr.plant.u_lb, pr.plant.u_ub
        key = (pr.plant, pr.task, pr.cost, pr.dt, pr.integrator, pr.steps)
        self._F1 = _batch_functions(*key, 1)[0]
        self._Fb, self._L, self._phi = _batch_functions(*key, len(ALPHAS))
        self._L1, self._phi1 = _batch_functions(*key, 1)[1:]
        nkey = (noise.sigma, tuple(noise.lb), tuple(noise.ub), noise.clip)
        self._fwd = _forward_function(*key, len(ALPHAS), nkey)

    # -- model rollouts --------------------------------------------------------------------
    def mean_rollout(self, u: np.ndarray) -> np.ndarray:
        """The mean trajectory x_{k+1} = F(x_k, m(u_k)) of open-loop commands u (N, n_u)."""
        m = self.noise.moments(u).mean
        x = np.zeros((self.N + 1, self.n_x))
        x[0] = self.problem.x0
        with np.errstate(all="ignore"):
            for k in range(self.N):
                x[k + 1] = self._F1(x[k][:, None], m[k][:, None], self.problem.p)[0].ravel()
        return x

    def _costs(self, x: np.ndarray, u: np.ndarray, L, phi) -> np.ndarray:
        """J per batch member: x (N+1, n_x, B), u (N, n_u, B)."""
        N, Bn = self.N, x.shape[2]
        t = np.repeat(self.problem.times[:-1], Bn).reshape(1, -1)
        P = np.repeat(self.problem.p.reshape(-1, 1), N * Bn, axis=1)
        xs = x[:-1].transpose(1, 0, 2).reshape(self.n_x, -1)
        us = u.transpose(1, 0, 2).reshape(self.n_u, -1)
        with np.errstate(all="ignore"):
            run = np.array(L(t, xs, us, P), float).reshape(N, Bn).sum(axis=0)
            term = np.array(phi(x[-1], np.repeat(self.problem.p.reshape(-1, 1), Bn, axis=1)), float).ravel()
        return run + term

    def mean_cost(self, x: np.ndarray, u: np.ndarray) -> float:
        return float(self._costs(x[:, :, None], u[:, :, None], self._L1, self._phi1)[0])

    def _forward(self, x_bar, u_bar, k_ff, K, c):
        """The batched line search's rollouts, compiled: (model costs (n_alpha,), x (N+1, n_x,
        n_alpha), u (N, n_u, n_alpha)); :meth:`_forward_stepwise` is its reference twin."""
        nA, N, n_x, n_u = len(ALPHAS), self.N, self.n_x, self.n_u
        col = np.hstack([u_bar, k_ff, K.transpose(0, 2, 1).reshape(N, -1), x_bar[:N], c,
                         self.problem.times[:-1, None]]).T
        cols = np.tile(col, (1, nA))
        alpha = np.repeat(np.array(ALPHAS), N).reshape(1, -1)
        P = np.repeat(self.problem.p.reshape(-1, 1), N * nA, axis=1)
        x0 = np.repeat(self.problem.x0.reshape(-1, 1), nA, axis=1)
        with np.errstate(all="ignore"):
            xn, us, l = self._fwd(x0, cols, alpha, P)
            xs = np.concatenate([x0[None], xn.reshape(n_x, nA, N).transpose(2, 0, 1)], axis=0)
            us = us.reshape(n_u, nA, N).transpose(2, 0, 1)
            J = l.reshape(nA, N).sum(axis=1) + np.array(
                self._phi(xs[-1], np.repeat(self.problem.p.reshape(-1, 1), nA, axis=1)), float).ravel()
        bad = ~np.isfinite(J) | ~np.isfinite(xs).all(axis=(0, 1))
        J[bad] = np.inf
        return J, xs, us

    def _forward_stepwise(self, x_bar, u_bar, k_ff, K, c):
        """:meth:`_forward` step by step in numpy (the reference the tests hold it to)."""
        nA, N = len(ALPHAS), self.N
        alphas = np.array(ALPHAS)
        xs = np.zeros((N + 1, self.n_x, nA))
        us = np.zeros((N, self.n_u, nA))
        noise_term = np.zeros(nA)
        xs[0] = self.problem.x0[:, None]
        with np.errstate(all="ignore"):
            for k in range(N):
                du = alphas[None, :] * k_ff[k][:, None] + K[k] @ (xs[k] - x_bar[k][:, None])
                u = np.clip(u_bar[k][:, None] + du, self.lb[:, None], self.ub[:, None])
                mom = self.noise.moments(u.T)
                noise_term += 0.5 * mom.var @ c[k]
                us[k] = u
                xs[k + 1] = self._Fb(xs[k], mom.mean.T, self.problem.p)[0]
            J = self._costs(xs, us, self._L, self._phi) + noise_term
        bad = ~np.isfinite(J) | ~np.isfinite(xs).all(axis=(0, 1))
        J[bad] = np.inf
        return J, xs, us

    # -- backward pass ---------------------------------------------------------------------
    def _linearise(self, x, u):
        m = self.noise.moments(u)
        return trajectory_lq(self.problem, x, u, u_dynamics=m.mean), m

    def _backward(self, lq, mom, u_bar, mu: float, k_warm, x=None):
        """Box-constrained Riccati sweep; (k, K, c, (d1, d2), K_full) or None (Q_uu not PD).
        K has zero rows for the controls the box QP holds at a bound, K_full the gains of every
        control (-Q_uu^-1 Q_ux); with ``second_order`` the PSD part of V_x' . F_xx joins Q_xx
        (``x``: the trajectory)."""
        N, n_x, n_u = self.N, self.n_x, self.n_u
        Vx, Vxx = lq.qN.copy(), lq.QN.copy()
        k_ff, K, c_all = np.zeros((N, n_u)), np.zeros((N, n_u, n_x)), np.zeros((N, n_u))
        K_full = np.zeros((N, n_u, n_x))
        d1 = d2 = 0.0
        md = self.noise.moments(u_bar).mean if self.second_order else None
        for t in range(N - 1, -1, -1):
            _interrupt.check()
            A, B = lq.A[t], lq.B[t]
            c = np.maximum(np.einsum("ij,ik,kj->j", B, Vxx, B), 0.0)
            Bm = B * mom.dmean[t][None, :]
            VA = Vxx @ A
            BVx = B.T @ Vx
            Qx = lq.q[t] + A.T @ Vx
            Qu = lq.r[t] + mom.dmean[t] * BVx + 0.5 * c * mom.dvar[t]
            Qxx = lq.Q[t] + A.T @ VA
            if self.second_order:
                Qxx = Qxx + _psd(self._Fxx(x[t], md[t], self.problem.p, Vx)[0])
            Qux = lq.S[t] + Bm.T @ VA
            # the noise's and the mean map's curvature where they are convex (Gauss-Newton else)
            curv = np.maximum(0.5 * c * mom.d2var[t], 0.0) + np.maximum(BVx * mom.d2mean[t], 0.0)
            Quu = lq.R[t] + Bm.T @ Vxx @ Bm + np.diag(curv)
            Quu = 0.5 * (Quu + Quu.T)
            # the step and gains from V_xx + mu I (Tassa, Erez & Todorov 2012: a regularised
            # state cost-to-go keeps the step's scale in the plant's units)
            Quu_r = Quu + mu * (Bm.T @ Bm) if mu > 0 else Quu
            Qux_r = Qux + mu * (Bm.T @ A) if mu > 0 else Qux
            qp = box_qp(Quu_r, Qu, self.lb - u_bar[t], self.ub - u_bar[t],
                        None if k_warm is None else k_warm[t])
            if not qp.ok:
                return None
            kt, Kt = qp.z, np.zeros((n_u, n_x))
            if qp.free.any():
                Kt[qp.free] = -dpotrs(qp.chol_free, Qux_r[qp.free], lower=1)[0]
            L, info = dpotrf(Quu_r, lower=1, clean=1)
            K_full[t] = -dpotrs(L, Qux_r, lower=1)[0] if info == 0 else Kt
            KQ = Kt.T @ Quu
            Vx = Qx + KQ @ kt + Kt.T @ Qu + Qux.T @ kt
            Vxx = Qxx + KQ @ Kt + Kt.T @ Qux + Qux.T @ Kt
            Vxx = 0.5 * (Vxx + Vxx.T)
            d1 += kt @ Qu
            d2 += 0.5 * kt @ Quu @ kt
            k_ff[t], K[t], c_all[t] = kt, Kt, c
        return k_ff, K, c_all, (d1, d2), K_full

    def expected_cost(self, x: np.ndarray, u: np.ndarray, K: np.ndarray, lq=None, mom=None) -> float:
        """The model's E[J] of the policy (x, u, K) (module docstring: policy evaluation)."""
        if lq is None:
            lq, mom = self._linearise(x, u)
        P = lq.QN.copy()
        noise = 0.0
        for t in range(self.N - 1, -1, -1):
            B, Kt = lq.B[t], K[t]
            c = np.einsum("ij,ik,kj->j", B, P, B)
            noise += 0.5 * float(mom.var[t] @ c)
            Acl = lq.A[t] + (B * mom.dmean[t][None, :]) @ Kt
            # the noise's variance grows with the feedback's spread of u: 1/2 c var''(u) (K dx)^2
            P = (lq.Q[t] + Kt.T @ (lq.R[t] + np.diag(0.5 * c * mom.d2var[t])) @ Kt + Kt.T @ lq.S[t]
                 + lq.S[t].T @ Kt + Acl.T @ P @ Acl)
            P = 0.5 * (P + P.T)
        return self.mean_cost(x, u) + noise

    # -- the iteration ---------------------------------------------------------------------
    def _mu_floor(self, lq) -> float:
        """The smallest nonzero mu: 1e-9 of the terminal and running state-cost curvature."""
        scale = max(float(np.abs(np.diagonal(lq.QN)).max()),
                    float(np.abs(np.diagonal(lq.Q, axis1=1, axis2=2)).max()), 1e-300)
        return 1e-9 * scale

    def solve(self, u_init, start: str = "given") -> ILQGResult:
        """iLQG from the open-loop commands ``u_init`` (N, n_u), clipped to the bounds."""
        t0 = time.perf_counter()
        u = np.clip(np.asarray(u_init, float), self.lb, self.ub)
        if u.shape != (self.N, self.n_u) or not np.isfinite(u).all():
            raise DimensionError(f"NoiseAwareILQG.solve: expected finite controls of shape {(self.N, self.n_u)}")
        x = self.mean_rollout(u)
        if not np.isfinite(x).all():
            raise DimensionError("NoiseAwareILQG.solve: the start's mean trajectory is not finite")
        mu, it, history = 0.0, 0, []
        status, message = "max-iterations", f"{self.max_iter} accepted steps without convergence"
        k_warm, small = None, 0
        lq, mom = self._linearise(x, u)
        while True:
            _interrupt.check()
            bw = self._backward(lq, mom, u, mu, k_warm, x)
            if bw is None:
                mu = max(10 * mu, self._mu_floor(lq))
                if mu > self.mu_max:
                    status, message = "inaccurate", "Q_uu not positive definite up to mu_max"
                    break
                continue
            k_ff, K, c, (d1, d2), _ = bw
            J0 = self.mean_cost(x, u) + 0.5 * float(np.sum(mom.var * c))
            expected = -(d1 + d2)
            if expected <= self.tol * abs(J0):
                status, message = "optimal", "expected decrease below tolerance"
                break
            if it >= self.max_iter:
                break
            Js, xs, us = self._forward(x, u, k_ff, K, c)
            alphas = np.array(ALPHAS)
            exp_a = -(alphas * d1 + alphas ** 2 * d2)
            if self.merit == "predicted":     # the policy's own E[J], the new gains on both sides
                J0 = self.expected_cost(x, u, K, lq, mom)
                good = np.zeros(len(ALPHAS), bool)
                for j in range(len(ALPHAS)):
                    if np.isfinite(Js[j]):
                        Js[j] = self.expected_cost(xs[:, :, j], us[:, :, j], K)
                        if Js[j] < J0:
                            good[j] = True
                            break
            else:
                good = (Js < J0) & ((J0 - Js) > 1e-4 * np.maximum(exp_a, 0))
            if not good.any():
                mu = max(10 * mu, self._mu_floor(lq))
                if mu > self.mu_max:
                    status, message = "optimal", "no step decreased the model cost with mu up to mu_max (a local optimum)"
                    break
                continue
            j = int(np.argmax(good))
            small = small + 1 if J0 - Js[j] <= self.tol * abs(J0) else 0
            x, u = xs[:, :, j], us[:, :, j]
            it += 1
            history.append(float(Js[j]))
            mu = 0.1 * mu if 0.1 * mu >= self._mu_floor(lq) else 0.0
            lq, mom = self._linearise(x, u)
            if small >= 2:
                status, message = "optimal", "model cost decrease below tol twice"
                break
        K, K_full = self._final_gains(lq, mom, u, x)
        E = self.expected_cost(x, u, K, lq, mom)
        return ILQGResult(x=x, u=u, K=K, K_full=K_full, expected_cost=E, mean_cost=self.mean_cost(x, u), iterations=it,
                          status=status, message=message, sigma=self.noise.sigma,
                          solve_time_s=time.perf_counter() - t0, start=start, history=tuple(history))

    def _final_gains(self, lq, mom, u, x) -> tuple[np.ndarray, np.ndarray]:
        """(K, K_full) of a backward pass at the final nominal with the least regularisation
        that keeps Q_uu positive definite."""
        m = 0.0
        while m <= self.mu_max:
            bw = self._backward(lq, mom, u, m, None, x)
            if bw is not None:
                return bw[1], bw[4]
            m = max(10 * m, self._mu_floor(lq))
        zero = np.zeros((self.N, self.n_u, self.n_x))
        return zero, zero.copy()

    def controller(self, result: ILQGResult, label: str = "optimal", gains: str = "clamped") -> StateFeedback:
        """The policy as a :class:`~hocp.controllers.StateFeedback` (u = u_bar - K' (x - x_bar)):
        ``gains`` "clamped" (K, zero rows on held controls, which stay held) or "full"
        (K_full on every control; the clamp makes it one-sided at a bound)."""
        if gains not in ("clamped", "full"):
            raise ValueError(f"gains: expected 'clamped' or 'full', got {gains!r}")
        K = result.K if gains == "clamped" else result.K_full
        return StateFeedback(u_bar=result.u.copy(), K=-K, x_bar=result.x[:-1].copy(), lb=self.lb,
                             ub=self.ub, label=label, hold_at_bounds=gains == "clamped",
                             info={"ilqg": {**result.summary(), "gains": gains}, "noise_sigma": result.sigma})
