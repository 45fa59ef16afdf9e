"""Noise-aware references: iLQG on the full plant (Todorov & Li 2005, the paper's ref. 38,
the method the paper computes its optimum with), and the feedback tuned under noise.

Under control-multiplicative noise u (1 + sigma eps) (:func:`hocp.simulate`) the expected
cost of a locally linear feedback u = u_bar + L (x - x_bar) is, to second order,

    E[J] = J(x_bar, u_bar) + 1/2 sigma^2 sum_k sum_i u_bar_ki^2 (B_k^T P_{k+1} B_k)_ii,

with P the Riccati value Hessians of the closed loop. The deterministic optimum (the NLP)
ignores the second term; iLQG moves the nominal trajectory to lower it: each iteration
linearises the plant and expands the cost along (x_bar, u_bar), runs the Riccati recursion
with the noise in the control Hessian and in the control gradient
(:func:`hocp.lqr.tvlqr` with ``control_noise`` and ``control_nominal``), and rolls the new
policy out, u = clip(u_bar + alpha k + K (x - x_bar)), accepting the largest alpha in 1, 1/2,
... that lowers E[J] (P from the backward pass of the current nominal). Controls at a bound
are held (their columns of B dropped), as in :func:`hocp.optimal.optimal_feedback`.

The result is the noise-aware nominal trajectory; :func:`noise_aware_feedback` returns its
TVLQR/iLQG feedback as a StateFeedback. It is a local method started from the NLP optimum,
and a second-order model: at the Figure 6 arm's 100% noise, with controls clipped to [0, 1],
the Monte Carlo cost is heavy-tailed and the model's E[J] is far from it (measured: E[J]
1.5e-5 against a Monte Carlo mean of 5.7e-5 on one target), so the iLQG nominal lowered the
Monte Carlo cost on some targets and raised it on others.

:func:`noise_tuned_feedback` is the reference the studies use, measured rather than
modelled: candidate feedback laws around the optimum (TVLQR gains designed for several noise
levels, and the iLQG nominal with its gains) are each simulated on training rollouts drawn
apart from the evaluation's, with common random numbers, and the one with the lowest mean
cost is kept.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .. import _interrupt
from .._fast import FastFunction
from ..errors import DimensionError, SolverError
from ..lqr import tvlqr
from ..model import Problem
from .feedback import active_bounds, optimal_feedback, trajectory_lq
from .nlp import OptimalResult

__all__ = ["NoiseAwareResult", "noise_aware_optimum", "noise_aware_feedback", "expected_cost",
           "noise_tuned_feedback"]


@dataclass(frozen=True)
class NoiseAwareResult:
    """The iLQG nominal (x, u), its expected cost and the iteration record."""

    x: np.ndarray
    u: np.ndarray
    expected_cost: float          # E[J] of the final nominal (second-order, module docstring)
    deterministic_cost: float     # J of the final nominal without noise
    start_expected_cost: float    # E[J] at the NLP optimum it started from
    iterations: int
    status: str                   # optimal | max-iterations
    sigma: float
    solve_time_s: float


def _held(problem: Problem, u, bound_tol: float):
    plant = problem.plant
    return active_bounds(u, plant.u_lb, plant.u_ub, bound_tol)


def _lq_step(problem: Problem, x, u, sigma: float, bound_tol: float):
    """tvlqr of the deviations around (x, u), held controls fixed; (solution, B, active)."""
    lq = trajectory_lq(problem, x, u)
    active, _ = _held(problem, u, bound_tol)
    free = ~active
    B = lq.B * free[:, None, :]
    S = lq.S * free[:, :, None]
    same = (free[:, :, None] == free[:, None, :])
    sol = tvlqr(lq.A, B, lq.Q, lq.R * same, lq.QN, S=S, q=lq.q, r=lq.r * free, qN=lq.qN,
                N=problem.steps, control_noise=sigma, control_nominal=u * free)
    return sol, lq.B, active


def expected_cost(problem: Problem, x, u, B, P, sigma: float) -> float:
    """J(x, u) + 1/2 sigma^2 sum_k sum_i u_ki^2 (B_k^T P_{k+1} B_k)_ii."""
    J = problem.evaluate_cost(x, u).total
    d = np.einsum("nij,nik,nkj->nj", B, P[1:], B)
    return float(J + 0.5 * sigma ** 2 * np.sum(u ** 2 * d))


def noise_aware_optimum(problem: Problem, result: OptimalResult, sigma: float, *,
                        max_iter: int = 30, rtol: float = 1e-6,
                        bound_tol: float = 1e-6) -> NoiseAwareResult:
    """iLQG from the NLP optimum ``result`` for noise level ``sigma`` (module docstring)."""
    if not (np.isfinite(sigma) and sigma > 0):
        raise DimensionError(f"noise_aware_optimum: sigma must be a finite number > 0, got {sigma}")
    if not (np.isfinite(result.x).all() and np.isfinite(result.u).all()):
        raise SolverError(f"noise_aware_optimum: the optimum (status {result.status!r}) has no "
                          "finite trajectory to start from")
    t0 = time.perf_counter()
    plant, N = problem.plant, problem.steps
    F = FastFunction(problem.F)
    _, u = _held(problem, result.u, bound_tol)
    x = np.array(result.x, float)
    sol, B, _ = _lq_step(problem, x, u, sigma, bound_tol)
    E = expected_cost(problem, x, u, B, sol.P, sigma)
    E0, status, it = E, "max-iterations", 0
    for it in range(1, max_iter + 1):
        _interrupt.check()
        new = None
        for alpha in (0.5 ** j for j in range(12)):
            xs, us = np.zeros_like(x), np.zeros_like(u)
            xs[0] = problem.x0
            for k in range(N):
                _interrupt.check()
                us[k] = np.clip(u[k] + alpha * sol.k[k] + sol.K[k] @ (xs[k] - x[k]), plant.u_lb, plant.u_ub)
                xs[k + 1] = F(xs[k], us[k], problem.p)[0].ravel()
            if not np.isfinite(xs).all():
                continue
            En = expected_cost(problem, xs, us, B, sol.P, sigma)
            if En < E:
                new = (xs, us)
                break
        if new is None:
            status = "optimal"
            break
        x, u = new
        sol, B, _ = _lq_step(problem, x, u, sigma, bound_tol)
        E_prev, E = E, expected_cost(problem, x, u, B, sol.P, sigma)
        if abs(E_prev - E) <= rtol * abs(E):
            status = "optimal"
            break
    return NoiseAwareResult(x=x, u=u, expected_cost=E, deterministic_cost=problem.evaluate_cost(x, u).total,
                            start_expected_cost=E0, iterations=it, status=status, sigma=float(sigma),
                            solve_time_s=time.perf_counter() - t0)


def noise_aware_feedback(problem: Problem, na: NoiseAwareResult, result: OptimalResult, *,
                         label: str = "optimal"):
    """The iLQG feedback (noise-aware gains) around the noise-aware nominal ``na``."""
    import dataclasses
    shifted = dataclasses.replace(result, x=na.x, u=na.u, cost=problem.evaluate_cost(na.x, na.u))
    ctrl = optimal_feedback(problem, shifted, noise_sigma=na.sigma, label=label)
    ctrl.info["noise_aware_nominal"] = True
    return ctrl


def noise_tuned_feedback(problem: Problem, result: OptimalResult, sigma: float,
                         design_sigmas=(0.0, 0.5, 1.0, 2.0), *, ilqg: bool = True,
                         rollouts: int = 40, rng: np.random.Generator | None = None,
                         label: str = "optimal"):
    """The feedback around the optimum with the lowest Monte Carlo cost under noise ``sigma``
    among TVLQR gains designed for each of ``design_sigmas`` and (``ilqg``) the iLQG nominal
    with its gains, on ``rollouts`` training rollouts (common random numbers; ``rng`` draws
    the training seed). Returns (StateFeedback, record of the candidates' mean costs)."""
    from ..simulate import best_under_noise
    cands = {}
    for sd in design_sigmas:
        try:
            cands[f"gains_sigma_{sd:g}"] = optimal_feedback(problem, result, noise_sigma=sd, label=label)
        except SolverError:
            continue
    if ilqg and sigma > 0:
        try:
            na = noise_aware_optimum(problem, result, sigma)
            cands["ilqg"] = noise_aware_feedback(problem, na, result, label=label)
        except SolverError:
            pass
    if not cands:
        raise SolverError("noise_tuned_feedback: no candidate feedback could be designed")
    if sigma <= 0 or len(cands) == 1:
        name = next(iter(cands))
        return cands[name], {"chosen": name, "mean_cost": {}}
    seed = int((rng or np.random.default_rng(0)).integers(2**62))
    name, means = best_under_noise(problem, cands, sigma, rollouts=rollouts, seed=seed)
    cands[name].info["tuned"] = {"chosen": name, "mean_cost": means}
    return cands[name], {"chosen": name, "mean_cost": means}
