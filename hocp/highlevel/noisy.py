"""The high level's noise-aware design: iLQG over v on the mean model of the noisy plant,
with the noise the simulator applies (:class:`hocp.noise.ControlNoise`, clipping included).

The plant receives u_tilde = clip(u (1 + sigma eps)) of the low level's u = u(v, x); its mean
m(u) and variance var(u) per control are exact (:meth:`ControlNoise.moments`). The mean model
of the augmented plant is x_{k+1} = F(x_k, m(u(v_k, x_k))) (:class:`AugmentedPlant` with
``noise``: compiled and stepwise alike), the cost is charged on the commanded u, and the noise
adds 1/2 sum_i c_i var_i(u) to the expected cost-to-go, c = diag(F_w^T V_xx' F_w) (F_w the
delivered control's effect). The iLQR machinery of :mod:`hocp.highlevel.trajopt` carries over:
the backward pass gets the noise terms through u(v, x) at its fixed active set
(:func:`hocp.highlevel.ilqr.backward_pass` with ``noise=(h, g)``, h = 1/2 var''(u) clamped at 0,
g = 1/2 var'(u)), and the line search compares the model cost J(x, u) + 1/2 sum_k c_k . var(u_k)
(c of the current backward pass). Started from the deterministic design's commands, it moves
the nominal where the noise costs less: away from the bounds, where the mean delivered
activation falls short of the command (0.68 of it at u = 1 under 100% noise).

The result's policy is the feedback on y of the mean trajectory: v = v_bar - K (y - y_bar),
K = -K_x H^+ (as :mod:`hocp.highlevel.trajopt`), with K_x from a last backward pass with the
noise terms.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .. import _interrupt
from ..errors import DimensionError, HocpError
from ..noise import ControlNoise
from .augmented import AugmentedPlant, ClosedLoopRollout
from .ilqr import ALPHAS, backward_pass, lower_mu, raise_mu
from ..interface import AffinePolicy

__all__ = ["NoisyDesign", "NoiseAwareHighLevel"]


@dataclass(frozen=True)
class NoisyDesign:
    """The noise-aware nominal of the high level and its feedback policy on y."""

    x: np.ndarray               # (N+1, n_x) the mean model's trajectory
    u: np.ndarray               # (N, n_u) commanded controls
    v: np.ndarray               # (N, n_v)
    K_x: np.ndarray             # (N, n_v, n_x)
    policy: AffinePolicy
    model_cost: float           # J + the noise term of the last backward pass
    mean_cost: float            # J of the mean trajectory
    iterations: int
    status: str
    message: str
    solve_time_s: float
    history: tuple = ()

    def summary(self) -> dict:
        return {"model_cost": self.model_cost, "mean_cost": self.mean_cost, "iterations": self.iterations,
                "status": self.status, "message": self.message, "solve_time_s": self.solve_time_s}


class NoiseAwareHighLevel:
    """iLQG over v (module docstring) for the low level and settings of ``trajopt`` (a
    :class:`~hocp.highlevel.trajopt.HighLevelTrajOpt`); ``mean_plant`` a mean-model
    :class:`AugmentedPlant` built for the same plant, task, cost and noise (another target)
    whose Functions are reused."""

    def __init__(self, trajopt, noise: ControlNoise, *, mean_plant: AugmentedPlant | None = None,
                 max_iter: int = 100, tol: float = 1e-4):
        if not isinstance(noise, ControlNoise) or noise.n_u != trajopt.n_u:
            raise DimensionError(f"NoiseAwareHighLevel: expected a ControlNoise of {trajopt.n_u} controls")
        self.opt, self.noise = trajopt, noise
        self.max_iter, self.tol = int(max_iter), float(tol)
        base = trajopt.plant
        self.plant = (mean_plant.bind(trajopt.lowlevel) if mean_plant is not None else
                      AugmentedPlant(trajopt.lowlevel, compiled=base.compiled, codegen=base.codegen, noise=noise))
        self._compiled_backward = base.compiled

    def _backward(self, D: dict, mu: float, coeff):
        fn = self.plant.backward if self._compiled_backward else backward_pass
        return fn(D, mu, noise=coeff)

    def _coefficients(self, u: np.ndarray):
        m = self.noise.moments(u)
        return (np.maximum(0.5 * m.d2var, 0.0), 0.5 * m.dvar), m.var

    def _regularized(self, D, mu, coeff):
        while mu <= self.opt.mu_max:
            _interrupt.check()
            out = self._backward(D, mu, coeff)
            if out is not None:
                return out, mu
            mu = raise_mu(mu, D)
        return None, mu

    def _rollout(self, *args, **kw) -> ClosedLoopRollout | None:
        try:
            with np.errstate(all="ignore"):
                tr = self.plant.rollout(*args, **kw)
        except (HocpError, ValueError, ArithmeticError, RuntimeError):
            if _interrupt.requested():
                raise KeyboardInterrupt from None
            return None
        if tr is None or not np.isfinite(tr.J) or not np.isfinite(tr.x).all():
            return None
        return tr

    def solve(self, v_init: np.ndarray) -> NoisyDesign:
        """iLQG from the commands ``v_init`` (N, n_v), e.g. the deterministic design's."""
        t0 = time.perf_counter()
        tr = self._rollout(np.asarray(v_init, float))
        if tr is None:
            raise HocpError("noise-aware design: the mean model's rollout of the start diverged")
        mu, it, history = self.opt.mu0, 0, []
        status, message = "max-iterations", f"{self.max_iter} accepted steps without convergence"
        D = self.plant.derivatives(tr)
        small = 0
        while True:
            _interrupt.check()
            coeff, var = self._coefficients(tr.u)
            bw, mu = self._regularized(D, mu, coeff)
            if bw is None:
                status, message = "inaccurate", "Q_vv not positive definite up to mu_max"
                break
            k_ff, K, (d1, d2), c = bw
            J0 = tr.J + 0.5 * float(np.sum(c * var))
            if -(d1 + d2) <= self.tol * abs(J0):
                status, message = "optimal", "expected decrease below tolerance"
                break
            if it >= self.max_iter:
                break
            new = None
            for alpha in ALPHAS:
                trial = self._rollout(tr.v, tr.x, k_ff, K, alpha, 1.0, warm=(tr.lo, tr.up))
                if trial is None:
                    continue
                Jn = trial.J + 0.5 * float(np.sum(c * self.noise.moments(trial.u).var))
                expected = -(alpha * d1 + alpha ** 2 * d2)
                if Jn < J0 and (expected <= 0 or J0 - Jn > 1e-4 * expected):
                    new = (trial, Jn, alpha)
                    break
            if new is None:
                mu = raise_mu(mu, D)
                if mu > self.opt.mu_max:
                    status, message = "optimal", "no step decreased the model cost with mu up to mu_max"
                    break
                continue
            trial, Jn, alpha = new
            small = small + 1 if J0 - Jn <= self.tol * abs(J0) else 0
            tr, it = trial, it + 1
            history.append(Jn)
            D = self.plant.derivatives(tr)
            mu = lower_mu(mu, D, self.opt.mu0)
            if small >= 2:
                status, message = "optimal", "model cost decrease below tol twice"
                break
        return self._result(tr, D, status, message, it, history, time.perf_counter() - t0)

    def _result(self, tr, D, status, message, it, history, elapsed) -> NoisyDesign:
        coeff, var = self._coefficients(tr.u)
        bw, _ = self._regularized(self.plant.with_exact_cost(D, tr), self.opt.mu0, coeff)
        if bw is None:
            bw, _ = self._regularized(D, self.opt.mu0, coeff)
        if bw is None:
            raise HocpError("noise-aware design: no positive-definite backward pass at the final nominal")
        K_x, c = bw[1], bw[3]
        opt = self.opt
        P = np.repeat(self.plant.p.reshape(-1, 1), opt.N + 1, axis=1)
        ys = np.array(opt._h(tr.x.T, P), float).T
        policy = AffinePolicy(v_bar=tr.v.copy(), K=opt.feedback_on_y(tr.x, K_x), y_bar=ys[:-1].copy())
        return NoisyDesign(x=tr.x, u=tr.u, v=tr.v, K_x=K_x, policy=policy,
                           model_cost=float(tr.J + 0.5 * np.sum(c * var)), mean_cost=float(tr.J),
                           iterations=it, status=status, message=message, solve_time_s=elapsed,
                           history=tuple(history))
