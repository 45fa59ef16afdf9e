"""Monte Carlo costs of a state-feedback policy under the simulator's noise, compiled: every
rollout of a candidate in one CasADi call (a mapaccum over the steps, mapped over the
rollouts), for choosing among candidates on many training rollouts. :func:`hocp.simulate`
with the same draws is its reference twin (tests hold the per-rollout costs equal).

One step, as :class:`~hocp.controllers.StateFeedback` and :func:`hocp.simulate` do it:
u = clip(u_bar - K (x - x_bar), lb, ub) with the gain rows of held controls zeroed
(``hold_at_bounds``: u_bar at a bound), u_tilde = clip(u (1 + sigma eps), lb, ub) (without the
clip when the noise does not clip), x+ = F(x, u_tilde), the cost charged on u.
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from .._fast import FastFunction
from ..controllers import StateFeedback
from ..model import Problem
from ..noise import ControlNoise
from ..simulate import BLOWUP

__all__ = ["feedback_costs"]


@lru_cache(maxsize=16)
def _function(plant, cost, dt: float, integrator: str, N: int, R: int, noise_key: tuple) -> FastFunction:
    from ..model import discretize
    sigma, lb, ub, clip = noise_key
    sym = plant.sym
    n_x, n_u = sym.n_x, sym.n_u
    x, p = sym.x, sym.p
    col = ca.SX.sym("col", n_u + n_u * n_x + n_x + 2 * n_u + 1)
    o = n_u + n_u * n_x
    ub_, K = col[:n_u], ca.reshape(col[n_u:o], n_u, n_x)
    xb, hold, eps, t = col[o:o + n_x], col[o + n_x:o + n_x + n_u], col[o + n_x + n_u:-1], col[-1]
    lo = ca.DM(np.where(np.isfinite(lb), lb, -1e300))
    hi = ca.DM(np.where(np.isfinite(ub), ub, 1e300))
    u = ca.fmin(ca.fmax(ub_ - (1 - hold) * ca.mtimes(K, x - xb), lo), hi)
    ua = u * (1 + sigma * eps)
    if clip:
        ua = ca.fmin(ca.fmax(ua, lo), hi)
    xn = discretize(plant, dt, integrator)(x, ua, p)
    q = ca.substitute(cost.q_expr, sym.t, t)
    l = dt * (q + 0.5 * ca.bilin(cost.R_expr, u, u))
    step = ca.Function("feedback_mc_step", [x, col, p], [xn, l])
    phi = ca.Function("phi", [x, p], [cost.terminal_expr]).map(R)
    return FastFunction(step.mapaccum("feedback_mc", N).map(R)), phi


def feedback_costs(problem: Problem, ctrl: StateFeedback, noise: ControlNoise, eps: np.ndarray) -> np.ndarray:
    """Per-rollout costs J of ``ctrl`` under the draws ``eps`` (R, N, n_u) (module docstring);
    inf for a rollout that leaves the finite numbers or blows up (|x| > BLOWUP)."""
    N, R = problem.steps, eps.shape[0]
    key = (noise.sigma, tuple(noise.lb), tuple(noise.ub), noise.clip)
    fn, phi_map = _function(problem.plant, problem.cost, problem.dt, problem.integrator, N, R, key)
    n_x = problem.plant.n_x
    hold = ((ctrl.u_bar <= ctrl.lb) | (ctrl.u_bar >= ctrl.ub)) if ctrl.hold_at_bounds else np.zeros(ctrl.u_bar.shape, bool)
    base = np.hstack([ctrl.u_bar, ctrl.K.transpose(0, 2, 1).reshape(N, -1), ctrl.x_bar, hold.astype(float)])
    cols = np.hstack([np.hstack([base, eps[r], problem.times[:-1, None]]).T for r in range(R)])
    P = np.repeat(problem.p.reshape(-1, 1), N * R, axis=1)
    with np.errstate(all="ignore"):
        xs, l = fn(np.repeat(problem.x0.reshape(-1, 1), R, axis=1), cols, P)
        X = xs.reshape(n_x, R, N)
        phi = np.array(phi_map(X[:, :, -1], problem.p), float).ravel()
        J = l.reshape(R, N).sum(axis=1) + phi
        bad = ~np.isfinite(J) | ~(np.abs(X).max(axis=(0, 2)) <= BLOWUP)
    J[bad] = np.inf
    return J
