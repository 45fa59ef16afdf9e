"""The high level's feedback on y around an optimised nominal, and its gains under noise.

The functions take the :class:`~hocp.highlevel.trajopt.HighLevelTrajOpt` whose nominal they
serve (its augmented plant, derivatives and backward pass): the last backward pass at the
least regularisation (:func:`feedback_pass`), the projection of its state gains onto y
(:func:`feedback_on_y`, K = -K_x H^+), the policy for a noise level (:func:`policy`), and the
choice among candidate gains on training rollouts (:func:`candidate_policies`,
:func:`choose_policy`, :func:`tuned_policy`: the one gain-tuning procedure of the high level).
"""
from __future__ import annotations

import numpy as np

from ..errors import HocpError
from ..interface import AffinePolicy
from .augmented import ClosedLoopRollout
from .montecarlo import noisy_cost_stepwise, noisy_costs

__all__ = ["TRAINING_ROLLOUTS", "GAIN_CANDIDATES", "feedback_pass", "feedback_on_y", "policy", "choose_policy",
           "candidate_policies", "tuned_policy", "tuned_policies"]

#: training rollouts of :func:`tuned_policy`, and its candidate gains
TRAINING_ROLLOUTS, GAIN_CANDIDATES = 20, ("trajopt", "lq", "none")


def feedback_pass(opt, tr: ClosedLoopRollout, D: dict, bw, mu, noise_sigma: float):
    """The backward pass that gives the feedback gains at the final trajectory (:mod:`hocp.highlevel.trajopt`): the least regularisation (a large line-search mu would shrink the gains
    toward zero: it is a step-size device, not a model), and the exact Hessians of costs
    on the outputs when that pass is positive definite at mu0 (the iteration's
    Gauss-Newton Hessians drop the curvature of h; at a converged trajectory the exact
    second-order model is the better one, as in iLQG), else the Gauss-Newton ones.
    (bw, mu) or (None, mu)."""
    if opt.plant.has_output_costs:
        exact = opt.backward(opt.plant.with_exact_cost(D, tr), opt.mu0, noise_sigma)
        if exact is not None:
            return exact, opt.mu0
    if bw is not None and mu == opt.mu0 and noise_sigma == 0:    # the last pass already is that one
        return bw, mu
    return opt._backward_regularized(D, opt.mu0, noise_sigma)


def policy(opt, result, noise_sigma: float) -> AffinePolicy:
    """The feedback policy around ``result``'s trajectory with gains designed for
    control-multiplicative noise ``noise_sigma`` (0: deterministic gains), from one more
    backward pass at the least regularisation (:mod:`hocp.highlevel.trajopt`)."""
    tr = opt.rollout(result.v, warm=None)
    if tr is None:
        raise HocpError("trajopt policy: the result's trajectory no longer rolls out")
    bw, _ = feedback_pass(opt, tr, opt._derivatives(tr, 1.0), None, None, noise_sigma)
    if bw is None:
        raise HocpError(f"trajopt policy: no positive-definite backward pass for sigma = {noise_sigma}")
    return AffinePolicy(v_bar=result.v.copy(), K=feedback_on_y(opt, result.x, bw[1]),
                        y_bar=result.y[:-1].copy())


def choose_policy(opt, candidates: dict, sigma: float, eps: np.ndarray) -> tuple[str, dict]:
    """The candidate (name -> AffinePolicy on y, the same nominal) with the lowest mean cost
    under control-multiplicative noise ``sigma`` with the draws ``eps`` (R, N, n_u), in
    :func:`hocp.simulate`'s order: all rollouts of a candidate in one compiled call
    (:func:`hocp.highlevel.montecarlo.noisy_costs`), a rollout whose steps do not all check out rerun
    stepwise (one that diverges or whose low level fails costs inf; without the compiled
    rollout, every rollout stepwise). (name, {name: mean cost}); all inf: the first."""
    means = {}
    for name, pol in candidates.items():
        if opt.plant.compiled:
            J, good = noisy_costs(opt.plant, pol, sigma, eps)
        else:
            J, good = np.zeros(eps.shape[0]), np.zeros(eps.shape[0], bool)
        for r in np.nonzero(~good)[0]:
            try:        # as hocp.simulate records a divergence: no overflow warnings
                with np.errstate(over="ignore", invalid="ignore"):
                    J[r] = noisy_cost_stepwise(opt.plant, pol, sigma, eps[r])
            except HocpError:
                J[r] = np.inf
        means[name] = float(np.mean(J))
    return min(means, key=means.get), means


def candidate_policies(opt, result, candidates=GAIN_CANDIDATES) -> dict:
    """The candidate feedback policies on ``result``'s nominal, by name: ``"trajopt"`` the
    optimisation's own gains (K_x H^+), ``"lq"`` the reduced LQ's (:attr:`lq_policy`, where it
    has y's shape), ``"none"`` no feedback, and a number s the gains of one more backward pass
    designed for noise s (:func:`policy`; named ``gains_sigma_<s>``, left out where that pass
    fails)."""
    pol, out = result.policy, {}
    for c in candidates:
        if c == "trajopt":
            out["trajopt"] = pol
        elif c == "lq":
            if opt.lq_policy is not None and opt.lq_policy.K.shape == pol.K.shape:
                out["lq"] = AffinePolicy(pol.v_bar, opt.lq_policy.K.copy(), pol.y_bar)
        elif c == "none":
            out["none"] = AffinePolicy(pol.v_bar, np.zeros_like(pol.K), pol.y_bar)
        else:
            try:
                out[f"gains_sigma_{float(c):g}"] = policy(opt, result, float(c))
            except HocpError:
                continue
    return out


def tuned_policy(opt, result, sigma: float, rng: np.random.Generator,
                 rollouts: int = TRAINING_ROLLOUTS, candidates=GAIN_CANDIDATES) -> tuple[AffinePolicy, dict]:
    """Feedback gains for ``result``'s nominal under noise ``sigma``: :func:`choose_policy`
    on ``rollouts`` training rollouts drawn from ``rng`` (apart from any evaluation's) among
    :func:`candidate_policies` (by default :data:`GAIN_CANDIDATES`: the optimisation's own,
    the reduced LQ's and none; the Figure 6 study's are the gains designed for sigma in 0,
    0.5, 1, 2). The optimisation's own gains ignore the null-space states the y feedback
    cannot see and may diverge where the LQ's do not (docs/reproduction.md, section 10).
    (policy, {chosen, training_mean_cost})."""
    cands, means = tuned_policies(opt, result, sigma, rng, rollouts, candidates)
    name = min(means, key=means.get)
    return cands[name], {"chosen": name, "training_mean_cost": means}


def tuned_policies(opt, result, sigma: float, rng: np.random.Generator, rollouts: int = TRAINING_ROLLOUTS,
                   candidates=GAIN_CANDIDATES, nominals: dict | None = None) -> tuple[dict, dict]:
    """Every candidate of :func:`tuned_policy` with its mean cost on the training rollouts:
    the gains ``candidates`` on ``result``'s nominal and, for each ``prefix: (opt_i,
    result_i)`` of ``nominals`` (other designs of the same task, e.g. with tightened bounds),
    on that nominal, named ``prefix/<candidate>``; every one simulated with ``opt``'s low level
    on the same draws. ({name: policy}, {name: mean cost})."""
    cands = candidate_policies(opt, result, candidates)
    for prefix, (opt_i, result_i) in (nominals or {}).items():
        cands.update({f"{prefix}/{n}": pol for n, pol in candidate_policies(opt_i, result_i, candidates).items()})
    eps = rng.standard_normal((rollouts, opt.N, opt.n_u))
    _, means = choose_policy(opt, cands, sigma, eps)
    return cands, means


def feedback_on_y(opt, xs: np.ndarray, K_x: np.ndarray) -> np.ndarray:
    """AffinePolicy gains K = -K_x H(x_k)^+ (:mod:`hocp.highlevel.trajopt`), shape (N, n_v, n_y)."""
    N, n_y = opt.N, opt.problem.task.n_y
    P = np.repeat(opt.plant.p.reshape(-1, 1), N, axis=1)
    H = np.array(opt._H(xs[:-1].T, P), float).reshape(n_y, N, opt.n_x).transpose(1, 0, 2)
    return -K_x @ np.linalg.pinv(H, rcond=1e-10)
