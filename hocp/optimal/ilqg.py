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
Hessians (policy evaluation with k = 0: P_k = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K, where Q_uu
holds the convex part of the curvature 1/2 c v''(u) + (F_u^T V_x') m''(u) because the feedback
spreads u, and with ``second_order`` Q_xx the PSD part of V_x' . F_xx, V_x the policy's own
value gradient). With unclipped noise (m = u, v = sigma^2 u^2) every term is the classical
iLQG's.

With ``merit="predicted"`` the line search compares the trial policies' own E[J] (that policy
evaluation) instead of the model cost: for each step length, largest first, the trial with
the new gains and the one with the current gains, the better of the first pair that lowers the
current policy's E[J] accepted; it stops after :data:`PATIENCE` accepted steps in a row that
lower E[J] by at most ``tol`` (relative), or when no step does up to mu_max. Its result keeps the
iteration's gains where they predict a lower E[J] than the final backward pass's.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

from .. import _interrupt
from .._codegen import compiled_if
from .._fast import FastFunction
from ..controllers import StateFeedback
from ..errors import DimensionError
from ..model import Problem
from ..noise import ControlNoise, Moments
from .boxqp import box_qp
from .feedback import TrajectoryLQ, trajectory_lq, trajectory_lq_batch
from .meanmodel import ALPHAS, MeanModel

__all__ = ["ILQGResult", "NoiseAwareILQG", "PolicyEvaluation", "PATIENCE"]

#: the predicted merit's stop: this many accepted steps in a row that lower E[J] by at most tol
PATIENCE = 3
_LOWERED = {False: "decreased", True: "lowered"}
_TIMES = {2: "twice", PATIENCE: f"{PATIENCE} times in a row"}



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
    status: str                 # optimal | max-iterations | inaccurate | pruned
    message: str
    sigma: float
    solve_time_s: float
    start: str = "given"
    history: tuple = field(default_factory=tuple)   # model cost after each accepted step

    def summary(self) -> dict:
        return {"expected_cost": self.expected_cost, "mean_cost": self.mean_cost, "iterations": self.iterations,
                "status": self.status, "start": self.start, "solve_time_s": self.solve_time_s}


def _psd(M: np.ndarray) -> np.ndarray:
    """The positive semidefinite part of a symmetric matrix (or of a stack of them)."""
    w, V = np.linalg.eigh(0.5 * (M + np.swapaxes(M, -1, -2)))
    return (V * np.maximum(w, 0.0)[..., None, :]) @ np.swapaxes(V, -1, -2)


@lru_cache(maxsize=16)
def _contracted_hessian(plant, dt: float, integrator: str, n_batch: int = 1, codegen: bool = False) -> FastFunction:
    """(x, w, p, lam) -> d^2 (lam . F(x, w, p)) / dx^2 (the second-order dynamics term of DDP),
    over ``n_batch`` columns at once (the Hessians side by side)."""
    from ..model import discretize
    sym = plant.sym
    w, lam = ca.SX.sym("w", sym.n_u), ca.SX.sym("lam", sym.n_x)
    F = discretize(plant, dt, integrator)(sym.x, w, sym.p)
    f = ca.Function("Fxx_lam", [sym.x, w, sym.p, lam], [ca.hessian(ca.dot(lam, F), sym.x)[0]])
    return FastFunction(compiled_if(f if n_batch == 1 else f.map(n_batch), codegen))


class PolicyEvaluation:
    """The model's E[J] of fixed policies u = clip(u_bar + K (x - x_bar)) (the module
    docstring's policy evaluation), B of them at once: the mean trajectory's cost plus the
    noise terms of each policy's own value Hessians."""

    def __init__(self, problem: Problem, noise: ControlNoise, model: MeanModel, second_order: bool):
        self.problem, self.noise, self.model, self.second_order = problem, noise, model, second_order
        self.N, self.n_x, self.n_u = problem.steps, problem.plant.n_x, problem.plant.n_u

    def __call__(self, x: np.ndarray, u: np.ndarray, K: np.ndarray, lq=None, mom=None) -> np.ndarray:
        """E[J] (B,) of x (B, N+1, n_x), u (B, N, n_u), K (B, N, n_u, n_x); ``lq``, ``mom``:
        their linearisation (batched) when the caller has it."""
        if lq is None:
            mom = self.noise.moments(u)
            lq = trajectory_lq_batch(self.problem, x, u, mom.mean, codegen=self.model.codegen)
        nb = x.shape[0]
        P, Vx = lq.QN.copy(), lq.qN.copy()
        noise = np.zeros(nb)
        T = lambda M: np.swapaxes(M, -1, -2)  # noqa: E731
        diag = np.arange(self.n_u)
        for t in range(self.N - 1, -1, -1):
            A, B, Kt = lq.A[:, t], lq.B[:, t], K[:, t]
            c = np.einsum("bij,bik,bkj->bj", B, P, B)
            noise += 0.5 * np.einsum("bj,bj->b", mom.var[:, t], c)
            Bm = B * mom.dmean[:, t][:, None, :]
            BVx = np.einsum("bij,bi->bj", B, Vx)
            Qu = lq.r[:, t] + mom.dmean[:, t] * BVx + 0.5 * c * mom.dvar[:, t]
            Qxx = lq.Q[:, t] + T(A) @ P @ A
            if self.second_order:
                Qxx = Qxx + self.second_order_terms(x[:, t], mom.mean[:, t], Vx)
            Qux = lq.S[:, t] + T(Bm) @ P @ A
            # the feedback spreads u: the curvature of the noise's variance and of the mean
            # delivered control in (K dx)^2, where convex (as in the backward pass)
            curv = np.maximum(0.5 * c * mom.d2var[:, t] + BVx * mom.d2mean[:, t], 0.0)
            Quu = lq.R[:, t] + T(Bm) @ P @ Bm
            Quu[:, diag, diag] += curv
            Vx = lq.q[:, t] + np.einsum("bji,bj->bi", A, Vx) + np.einsum("bji,bj->bi", Kt, Qu)
            KQux = T(Kt) @ Qux
            P = Qxx + T(Kt) @ Quu @ Kt + KQux + T(KQux)
            P = 0.5 * (P + T(P))
        return self.model.costs(x, u) + noise

    def second_order_terms(self, x: np.ndarray, w: np.ndarray, Vx: np.ndarray) -> np.ndarray:
        """The PSD part of V_x' . F_xx at B points x (B, n_x), w (B, n_u), V_x' (B, n_x)."""
        nb = x.shape[0]
        f = _contracted_hessian(self.problem.plant, self.problem.dt, self.problem.integrator, nb, self.model.codegen)
        H = np.array(f(x.T, w.T, np.repeat(self.problem.p.reshape(-1, 1), nb, axis=1), Vx.T)[0], float)
        return _psd(H.reshape(self.n_x, nb, self.n_x).transpose(1, 0, 2))


class NoiseAwareILQG:
    """iLQG of ``problem`` under ``noise`` (module docstring): ``max_iter`` accepted steps,
    relative tolerance ``tol`` on the decrease of the model cost; ``codegen``: its CasADi
    Functions (rollouts, derivatives) compiled to C (:mod:`hocp._codegen`, the VM as fallback)."""

    def __init__(self, problem: Problem, noise: ControlNoise, *, max_iter: int = 100, tol: float = 1e-4,
                 mu_max: float = 1e10, second_order: bool = False, merit: str = "model", codegen: bool = False):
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
        pr = problem
        self.N, self.n_x, self.n_u = pr.steps, pr.plant.n_x, pr.plant.n_u
        self.lb, self.ub = pr.plant.u_lb, pr.plant.u_ub
        #: the mean model's rollouts and costs (hocp.optimal.meanmodel)
        self.model = MeanModel(problem, noise, codegen)
        self.evaluation = PolicyEvaluation(problem, noise, self.model, self.second_order)

    # -- backward pass ---------------------------------------------------------------------
    def _linearise(self, x, u):
        m = self.noise.moments(u)
        return trajectory_lq(self.problem, x, u, u_dynamics=m.mean, codegen=self.model.codegen), m

    def _backward(self, lq, mom, u_bar, mu: float, x=None):
        """Box-constrained Riccati sweep; (k, K, c, (d1, d2), K_full) or None (Q_uu not PD).
        K has zero rows for the controls the box QP holds at a bound, K_full the gains of every
        control (-Q_uu^-1 Q_ux); with ``second_order`` the PSD part of V_x' . F_xx joins Q_xx
        (``x``: the trajectory)."""
        N, n_x, n_u = self.N, self.n_x, self.n_u
        Vx, Vxx = lq.qN.copy(), lq.QN.copy()
        k_ff, K, c_all = np.zeros((N, n_u)), np.zeros((N, n_u, n_x)), np.zeros((N, n_u))
        K_full = np.zeros((N, n_u, n_x))
        d1 = d2 = 0.0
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
                Qxx = Qxx + self.evaluation.second_order_terms(x[t][None], mom.mean[t][None], Vx[None])[0]
            Qux = lq.S[t] + Bm.T @ VA
            # the noise's and the mean map's curvature where they are convex (Gauss-Newton else)
            curv = np.maximum(0.5 * c * mom.d2var[t], 0.0) + np.maximum(BVx * mom.d2mean[t], 0.0)
            Quu = lq.R[t] + Bm.T @ Vxx @ Bm + np.diag(curv)
            Quu = 0.5 * (Quu + Quu.T)
            # the step and gains from V_xx + mu I (Tassa, Erez & Todorov 2012: a regularised
            # state cost-to-go keeps the step's scale in the plant's units)
            Quu_r = Quu + mu * (Bm.T @ Bm) if mu > 0 else Quu
            Qux_r = Qux + mu * (Bm.T @ A) if mu > 0 else Qux
            qp = box_qp(Quu_r, Qu, self.lb - u_bar[t], self.ub - u_bar[t], None)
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
        """The model's E[J] of the policy (x, u, K) (module docstring: policy evaluation);
        ``lq``, ``mom``: its linearisation when the caller has it."""
        if lq is not None:
            lq = TrajectoryLQ(**{f.name: getattr(lq, f.name)[None] for f in dataclasses.fields(TrajectoryLQ)})
            mom = Moments(**{f.name: getattr(mom, f.name)[None] for f in dataclasses.fields(Moments)})
        return float(self.expected_costs(x[None], u[None], K[None], lq, mom)[0])

    def expected_costs(self, x: np.ndarray, u: np.ndarray, K: np.ndarray, lq=None, mom=None) -> np.ndarray:
        """:meth:`expected_cost` of B policies at once: x (B, N+1, n_x), u (B, N, n_u), K
        (B, N, n_u, n_x) (the line search's trials: one batched recursion, :class:`PolicyEvaluation`)."""
        return self.evaluation(x, u, K, lq, mom)

    # -- the iteration ---------------------------------------------------------------------
    def _mu_floor(self, lq) -> float:
        """The smallest nonzero mu: 1e-9 of the terminal and running state-cost curvature."""
        scale = max(float(np.abs(np.diagonal(lq.QN)).max()),
                    float(np.abs(np.diagonal(lq.Q, axis1=1, axis2=2)).max()), 1e-300)
        return 1e-9 * scale

    def solve(self, u_init, start: str = "given", prune: tuple[int, float] | None = None) -> ILQGResult:
        """iLQG from the open-loop commands ``u_init`` (N, n_u), clipped to the bounds.
        ``prune`` (steps, level): the predicted merit's run stops (status ``pruned``) when its
        E[J] after that many accepted steps is still above ``level`` (a run far above the
        candidates found already, in a basin of its own)."""
        t0 = time.perf_counter()
        u = np.clip(np.asarray(u_init, float), self.lb, self.ub)
        if u.shape != (self.N, self.n_u) or not np.isfinite(u).all():
            raise DimensionError(f"NoiseAwareILQG.solve: expected finite controls of shape {(self.N, self.n_u)}")
        x = self.model.rollout(u)
        if not np.isfinite(x).all():
            raise DimensionError("NoiseAwareILQG.solve: the start's mean trajectory is not finite")
        mu, it, history = 0.0, 0, []
        status, message = "max-iterations", f"{self.max_iter} accepted steps without convergence"
        small, predicted = 0, self.merit == "predicted"
        what, stop = ("predicted E[J]", PATIENCE) if predicted else ("model cost", 2)
        lq, mom = self._linearise(x, u)
        K_cur = np.zeros((self.N, self.n_u, self.n_x))     # the predicted merit's current policy
        E_cur = self.expected_cost(x, u, K_cur, lq, mom) if predicted else None
        while True:
            _interrupt.check()
            bw = self._backward(lq, mom, u, mu, x)
            if bw is None:
                mu = self._raised(mu, lq)
                if mu is None:
                    status, message = "inaccurate", "Q_uu not positive definite up to mu_max"
                    break
                continue
            k_ff, K, c, (d1, d2), _ = bw
            # the model merit's cost at the nominal (the predicted merit compares E_cur instead)
            J0 = None if predicted else self.model.cost(x, u) + 0.5 * float(np.sum(mom.var * c))
            if not predicted and -(d1 + d2) <= self.tol * abs(J0):
                status, message = "optimal", "expected decrease below tolerance"
                break
            if it >= self.max_iter:
                break
            ref = E_cur if predicted else J0
            step = (self._predicted_step(x, u, k_ff, K, c, K_cur, E_cur) if predicted
                    else self._model_step(x, u, k_ff, K, c, J0, d1, d2))
            if step is None:
                mu = self._raised(mu, lq)
                if mu is None:
                    status, message = "optimal", f"no step {_LOWERED[predicted]} the {what} with mu up to mu_max (a local optimum)"
                    break
                continue
            J_new, x, u, K_step = step
            small = small + 1 if ref - J_new <= self.tol * abs(ref) else 0
            it += 1
            history.append(float(J_new))
            if predicted:
                E_cur, K_cur = J_new, K_step
            mu = 0.1 * mu if 0.1 * mu >= self._mu_floor(lq) else 0.0
            lq, mom = self._linearise(x, u)
            if small >= stop:
                status, message = "optimal", f"{what} decrease below tol {_TIMES[stop]}"
                break
            if predicted and prune is not None and it == prune[0] and E_cur > prune[1]:
                status, message = "pruned", (f"predicted E[J] {E_cur:.4g} after {it} accepted steps, above "
                                             f"{prune[1]:.4g}: stopped")
                break
        K, K_full = self._final_gains(lq, mom, u, x)
        E = self.expected_cost(x, u, K, lq, mom)
        if self.merit == "predicted" and E > E_cur:     # the iteration's gains predict better
            K, E = K_cur, E_cur
        return ILQGResult(x=x, u=u, K=K, K_full=K_full, expected_cost=E, mean_cost=self.model.cost(x, u), iterations=it,
                          status=status, message=message, sigma=self.noise.sigma,
                          solve_time_s=time.perf_counter() - t0, start=start, history=tuple(history))

    def _raised(self, mu: float, lq) -> float | None:
        """The Levenberg-Marquardt weight after a failure (x10, at least the floor); None past mu_max."""
        mu = max(10 * mu, self._mu_floor(lq))
        return None if mu > self.mu_max else mu

    def _model_step(self, x, u, k_ff, K, c, J0: float, d1: float, d2: float):
        """The line search on the model cost: the largest step length whose cost decreases by
        an Armijo fraction of the expected decrease: (J, x, u, K), or None."""
        Js, xs, us = self.model.forward(x, u, k_ff, K, c)
        alphas = np.array(ALPHAS)
        exp_a = -(alphas * d1 + alphas ** 2 * d2)
        good = (Js < J0) & ((J0 - Js) > 1e-4 * np.maximum(exp_a, 0))
        if not good.any():
            return None
        j = int(np.argmax(good))
        return Js[j], xs[:, :, j], us[:, :, j], K

    def _predicted_step(self, x, u, k_ff, K, c, K_cur, E_cur):
        """The line search on the policy's own E[J]: per step length, largest first, the trials
        with the new gains K and with the current ones K_cur (the new gains belong to the
        clamped set of the full step; for a short step the current ones can predict better);
        the better of the first pair with one below ``E_cur``: (E, x, u, gains), or None."""
        nA = len(ALPHAS)
        rolled = []
        for Kg in (K, K_cur):
            _, xs, us = self.model.forward(x, u, k_ff, Kg, c)
            xs, us = xs.transpose(2, 0, 1), us.transpose(2, 0, 1)
            ok = np.isfinite(xs).all(axis=(1, 2)) & np.isfinite(us).all(axis=(1, 2))
            rolled.append((xs, us, Kg, ok))
        # the full step first, one policy at a time (it is often taken), then every shorter one at once
        first = [(self.expected_cost(xs[0], us[0], Kg), xs[0], us[0], Kg) for xs, us, Kg, ok in rolled if ok[0]]
        best = min(first, key=lambda e: e[0], default=None)
        if best is not None and best[0] < E_cur - 1e-14 * abs(E_cur):
            return best[0], best[1].copy(), best[2].copy(), best[3]
        trials = []
        for xs, us, Kg, ok in rolled:
            E = np.full(nA, np.inf)
            rest = np.flatnonzero(ok[1:]) + 1
            if rest.size == nA - 1:
                with np.errstate(all="ignore"):
                    E[1:] = self.expected_costs(xs[1:], us[1:], np.broadcast_to(Kg, (nA - 1,) + Kg.shape))
            elif rest.size:
                E[rest] = [self.expected_cost(xs[j], us[j], Kg) for j in rest]
            trials.append((E, xs, us, Kg))
        for j in range(1, nA):
            E, xs, us, Kg = min(trials, key=lambda tr: tr[0][j])
            if np.isfinite(E[j]) and E[j] < E_cur - 1e-14 * abs(E_cur):
                return float(E[j]), xs[j].copy(), us[j].copy(), Kg
        return None

    def _final_gains(self, lq, mom, u, x) -> tuple[np.ndarray, np.ndarray]:
        """(K, K_full) of a backward pass at the final nominal with the least regularisation
        that keeps Q_uu positive definite."""
        m = 0.0
        while m <= self.mu_max:
            bw = self._backward(lq, mom, u, m, x)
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
