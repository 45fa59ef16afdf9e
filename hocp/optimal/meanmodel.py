"""The mean model of a plant under the simulator's noise (:class:`hocp.noise.ControlNoise`),
x_{k+1} = F(x_k, m(u_k)) with m the mean delivered control, and its costs: the rollouts the
noise-aware iLQG (:mod:`hocp.optimal.ilqg`) evaluates. The line search's rollouts of all step
lengths run as one compiled CasADi Function (:meth:`MeanModel.forward`; its numpy twin
:meth:`MeanModel.forward_stepwise` is what the tests hold it to)."""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from .._codegen import compiled_if
from .._fast import FastFunction
from ..model import Problem
from ..noise import ControlNoise

__all__ = ["MeanModel", "ALPHAS"]

#: line-search steps, tried all at once in one batched rollout
ALPHAS = tuple(0.5 ** i for i in range(11))


@lru_cache(maxsize=16)
def _batch_functions(plant, task, cost, dt: float, integrator: str, N: int, n_batch: int, codegen: bool = False):
    """F over a batch of states (n_x, n_batch) with one parameter vector, the running cost over
    N x n_batch samples and the terminal cost over n_batch (built once per structure; compiled
    to C with ``codegen``)."""
    from ..model import discretize
    sym = plant.sym
    F = discretize(plant, dt, integrator)
    X, U = ca.SX.sym("X", sym.n_x, n_batch), ca.SX.sym("U", sym.n_u, n_batch)
    p = ca.SX.sym("p", sym.p.numel())
    Fb = ca.Function("F_batch", [X, U, p], [F.map(n_batch)(X, U, ca.repmat(p, 1, n_batch))])
    running = dt * (cost.q_expr + 0.5 * ca.bilin(cost.R_expr, sym.u, sym.u))
    L = ca.Function("l_dt", [sym.t, sym.x, sym.u, sym.p], [running]).map(N * n_batch)
    phi = ca.Function("phi", [sym.x, sym.p], [cost.terminal_expr]).map(n_batch)
    return tuple(FastFunction(compiled_if(f, codegen)) for f in (Fb, L, phi))


@lru_cache(maxsize=16)
def _forward_function(plant, task, cost, dt: float, integrator: str, N: int, n_batch: int, noise_key: tuple,
                      codegen: bool = False):
    """The line search's rollouts of the mean model as one CasADi Function (a mapaccum over
    the steps, mapped over the step lengths): (x0 (n_x, B), columns (n_col, N B), alpha (1, N B),
    p (n_p, N B)) -> (x_{k+1}, u_k, l_k + the noise term) per step; the columns of a step are
    [u_bar; k; vec K; x_bar; c; t]; compiled to C with ``codegen``."""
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
    return FastFunction(compiled_if(step.mapaccum("ilqg_forward", N).map(n_batch), codegen))


class MeanModel:
    """Rollouts and costs of ``problem``'s mean model under ``noise`` (module docstring); with
    ``codegen`` its Functions compiled to C (cached on disk, the VM as fallback)."""

    def __init__(self, problem: Problem, noise: ControlNoise, codegen: bool = False):
        self.problem, self.noise, self.codegen = problem, noise, bool(codegen)
        pr = problem
        self.N, self.n_x, self.n_u = pr.steps, pr.plant.n_x, pr.plant.n_u
        self.lb, self.ub = pr.plant.u_lb, pr.plant.u_ub
        self._key = key = (pr.plant, pr.task, pr.cost, pr.dt, pr.integrator, pr.steps)
        cg = self.codegen
        self._F1 = _batch_functions(*key, 1, cg)[0]
        self._Fb, self._L, self._phi = _batch_functions(*key, len(ALPHAS), cg)
        self._L1, self._phi1 = _batch_functions(*key, 1, cg)[1:]
        nkey = (noise.sigma, tuple(noise.lb), tuple(noise.ub), noise.clip)
        self._fwd = _forward_function(*key, len(ALPHAS), nkey, cg)

    def rollout(self, u: np.ndarray) -> np.ndarray:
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
            run = L(t, xs, us, P)[0].reshape(N, Bn).sum(axis=0)
            term = phi(x[-1], np.repeat(self.problem.p.reshape(-1, 1), Bn, axis=1))[0].ravel()
        return run + term

    def cost(self, x: np.ndarray, u: np.ndarray) -> float:
        return float(self._costs(x[:, :, None], u[:, :, None], self._L1, self._phi1)[0])

    def costs(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """J of each of B trajectories, x (B, N+1, n_x), u (B, N, n_u) (one mapped evaluation)."""
        xb, ub = x.transpose(1, 2, 0), u.transpose(1, 2, 0)
        return self._costs(xb, ub, *_batch_functions(*self._key, x.shape[0], self.codegen)[1:])

    def forward(self, x_bar, u_bar, k_ff, K, c):
        """The batched line search's rollouts, compiled: (model costs (n_alpha,), x (N+1, n_x,
        n_alpha), u (N, n_u, n_alpha)); :meth:`forward_stepwise` is its reference twin."""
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
            J = l.reshape(nA, N).sum(axis=1) + self._phi(xs[-1], np.repeat(self.problem.p.reshape(-1, 1), nA, axis=1))[0].ravel()
        bad = ~np.isfinite(J) | ~np.isfinite(xs).all(axis=(0, 1))
        J[bad] = np.inf
        return J, xs, us

    def forward_stepwise(self, x_bar, u_bar, k_ff, K, c):
        """:meth:`forward` step by step in numpy (the reference the tests hold it to)."""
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
