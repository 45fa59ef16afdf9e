"""Trajectory optimisation of the high-level control v through the augmented plant (Section 3.4).

The augmented plant is the plant closed by the low level (eq. 7, 11, 37;
:mod:`hocp.highlevel.augmented`):

    x_{k+1} = F(x_k, u(v_k, x_k)),     J = phi(x_N) + dt sum_k [q(t_k, x_k) + 1/2 u_k^T R u_k]

with F = ``problem.F`` and J the problem's true cost (the convention of :mod:`hocp.model`).
With the implicit model (eq. 37) the high level is given H a online through this plant; with
an explicit model (f, G prescribed or fitted) the same optimisation refines v for the
low level that compensates f - H a. Either way the optimiser works on v only (n_v controls).
The paper pairs the implicit method with trajectory methods such as DDP or its iLQG.

Method: iLQR (Li & Todorov 2004, the paper's ref. 46) on v (:mod:`hocp.highlevel.ilqr`):
the derivatives of the augmented dynamics and cost are chain rules through u(v, x),
A_k = F_x + F_u du/dx, B_k = F_u du/dv, l_v = du/dv^T l_u, ..., with u differentiated
exactly on its active set; second derivatives of F, u and of the task map h in costs on y
are dropped (Gauss-Newton); on a linear plant with a linear low level the model is exact and
one step reaches the LQ optimum.
Levenberg-Marquardt regularisation mu I on Q_vv, 0 (a pure Gauss-Newton step) while that
works, raised to 1e-6 times the mean diagonal of l_vv and then x10 on a non-positive-definite
Q_vv or a failed line search, lowered x0.1 after a success; a backtracking line search
(alpha from 1 down to 1e-3, starting at 4x the last accepted alpha) accepts a step only if the
cost decreases (Armijo ratio > 1e-4). A trial rollout that diverges (a non-finite state or
one beyond :data:`~hocp.simulate.BLOWUP`), whose low level fails (any solver error), whose
cost is not finite, or along which the derivatives are not finite counts as a failed trial:
the step shrinks. When no step is accepted, the message names the last failed trial: its
alpha, the step and the state where it failed.

Globalisation (``continuation``): the optimiser first solves the problem with the control
cost weighted by s > 1 and then, each stage started from the last one's v, with s lowered to
1 (the true cost): with the weight high, "kicks" (u = 1 on a few muscles for a single step)
are expensive and the optimiser finds smooth recruitment first (docs/reproduction.md,
section 10, has the measurements). ``"auto"`` (the default) uses the schedule 1000, 300, 100, 30, 10, 3, 1 on plants with
activation states and no continuation elsewhere.

Two starts (``starts="auto"``, the default, where there is no continuation and the costs are
written on the outputs): from v = 0 and from the reduced LQ of eq. 59 on the outputs' own
kinematics (:func:`hocp.highlevel.lq.lq_start`: a point mass for y = [p; pd]), the lower
cost kept (``result.starts`` records both): v = 0 does not know where the target is, the LQ
start does (docs/reproduction.md, section 10). The design time is that of both runs.

Status (hocp vocabulary): ``optimal`` when the expected decrease of the next step is below
``tol * max(cost_scale, |J|)`` (smooth convergence), or when two accepted steps in a row
decreased J by less than ``ftol * max(cost_scale, |J|)`` (with a bounded QP the local model
is valid only until the active set changes, so steps shrink instead of the expected decrease
vanishing; the message says which); ``max-iterations``; ``inaccurate`` when no step decreases
the cost with mu up to ``mu_max``; ``error`` for non-finite derivatives. The tolerances are
relative (``cost_scale`` 0 by default is only a floor). A non-finite initial rollout raises
:class:`~hocp.errors.HocpError` naming the step; non-finite derivatives along the initial
trajectory are ``error`` naming the step and the state.

Feedback on y: iLQR returns dv = K_x dx. The high level sees only y, so dx is replaced by the
minimum-norm state deviation consistent with dy, dx = H(x_bar_k)^+ dy, giving K_y = K_x H^+
(Moore-Penrose); the component acting on redundant directions is the information the high
level does not have by construction. As :class:`~hocp.highlevel.AffinePolicy`:
v = v_bar - K (y - y_bar), K = -K_y. The gains come from a last backward pass at the final
trajectory with the least regularisation (``mu0``, raised only as far as Q_vv needs).

Noise-aware gains (``noise_sigma`` = sigma > 0; Todorov & Li's iLQG, the paper's method):
that last backward pass includes the quadratic terms of control-multiplicative noise
(:mod:`hocp.highlevel.ilqr`); the nominal trajectory stays the deterministic optimum, as for
:func:`hocp.optimal.optimal_feedback` with ``noise_sigma``. For a linear plant and low level
the gains are then the optimal linear feedback of the multiplicative-noise LQ problem;
beyond the linearisation they are a model, not a guarantee.
"""
from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass

import numpy as np

from .. import _interrupt
from ..controllers import HierarchicalController
from ..errors import DimensionError, HocpError
from ..lowlevel import LowLevelController
from ..model import CostBreakdown
from ..simulate import first_bad
from .augmented import AugmentedPlant, ClosedLoopRollout
from .diagnosis import derivative_message, diverged_message, explain_trial, nonfinite_step
from .gains import (GAIN_CANDIDATES, TRAINING_ROLLOUTS, choose_policy, feedback_on_y, feedback_pass, policy,
                    tuned_policy)
from .ilqr import ALPHAS, backward_pass, raise_mu
from .lq import lq_start
from .stage import StageOutcome, run_stage
from ..interface import AffinePolicy


__all__ = ["HighLevelTrajOpt", "TrajOptResult", "design_trajopt", "solve_trajopt",
           "CONTINUATION", "TRAINING_ROLLOUTS", "GAIN_CANDIDATES"]

#: the default continuation schedule on plants with activation states (module docstring)
CONTINUATION = (1000.0, 300.0, 100.0, 30.0, 10.0, 3.0, 1.0)


@dataclass(frozen=True)
class TrajOptResult:
    """One high-level trajectory optimisation: status, trajectory, policy and history."""

    status: str                 # optimal | inaccurate | max-iterations | error
    message: str
    iterations: int             # accepted iLQR steps
    cost_history: np.ndarray    # true cost J before the first and after each accepted step
    t: np.ndarray               # (N+1,)
    x: np.ndarray               # (N+1, n_x)
    u: np.ndarray               # (N, n_u)
    v: np.ndarray               # (N, n_v)
    y: np.ndarray               # (N+1, n_y)
    K_x: np.ndarray             # (N, n_v, n_x): dv = K_x dx
    policy: AffinePolicy        # v = v_bar - K (y - y_bar), K = -K_x H^+
    cost: CostBreakdown
    solve_time_s: float
    regularization: float       # final mu of the iteration
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    output_names: tuple[str, ...]
    feedback_regularization: float = 0.0    # mu of the backward pass that gave K_x
    noise_sigma: float = 0.0                # sigma the gains were designed for (0: deterministic)
    stages: tuple = ()                      # per continuation stage: {scale, iterations, status}
    rollouts: dict = None                   # rollouts run compiled / stepwise
    starts: tuple = ()                      # with two starts: {start, cost, status, iterations} each
    start: str = "given"                    # the start of this result: zero | lq | given

    @property
    def success(self) -> bool:
        return self.status in ("optimal", "inaccurate")

    def summary(self) -> dict:
        """Costs, status and solver statistics as plain Python values."""
        return {**{k: float(v) for k, v in self.cost.as_dict().items()},
                "status": self.status, "message": self.message,
                "iterations": int(self.iterations), "solve_time_s": float(self.solve_time_s)}

    def plot(self, ax=None):
        """Cost history (left) and v over time (right); returns the figure."""
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(8, 3)) if ax is None else (ax[0].figure, ax)
        axes[0].semilogy(self.cost_history - self.cost_history[-1] + 1e-16, marker="o")
        axes[0].set_xlabel("iteration")
        axes[0].set_ylabel("J - J_final")
        for i in range(self.v.shape[1]):
            axes[1].step(self.t[:-1], self.v[:, i], where="post", label=f"v{i}")
        axes[1].set_xlabel("t [s]")
        axes[1].legend(fontsize=7)
        axes[1].set_title(f"trajopt ({self.status}, J = {self.cost.total:.6g})", fontsize=9)
        fig.tight_layout()
        return fig


class HighLevelTrajOpt:
    """iLQR on v through the augmented plant of a :class:`LowLevelController` (module doc).

    ``max_iter`` accepted steps at most per continuation stage; ``tol`` (expected decrease)
    and ``ftol`` (actual decrease of two successive steps), both relative to
    max(cost_scale, |J|); ``mu0`` / ``mu_max`` the Levenberg-Marquardt range;
    ``noise_sigma`` makes the feedback gains noise-aware; ``continuation`` "auto", a
    sequence of control-cost weights ending in 1, or None; ``compiled`` the compiled
    rollout (its stepwise twin otherwise); ``codegen`` compiles the Functions to C;
    ``augmented`` an :class:`AugmentedPlant` built for the same plant, task and cost (another
    target) whose Functions are reused; ``starts`` "auto" (v = 0 and the LQ start, module
    docstring) or None (v = 0 only).
    """

    def __init__(self, lowlevel: LowLevelController, *, max_iter: int = 300, tol: float = 1e-9,
                 ftol: float = 1e-6, mu0: float = 0.0, mu_max: float = 1e10,
                 cost_scale: float = 0.0, noise_sigma: float = 0.0, compiled: bool = True,
                 codegen: bool = False, continuation="auto", stage_ftol: float = 3e-3,
                 augmented: AugmentedPlant | None = None, starts: str | None = "auto",
                 short_steps: bool = False, stall: bool = True):
        if not isinstance(lowlevel, LowLevelController):
            raise TypeError(f"HighLevelTrajOpt: expected a LowLevelController, got {type(lowlevel).__name__}")
        if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
            raise ValueError(f"max_iter: must be an integer >= 1, got {max_iter!r}")
        if not (tol > 0 and ftol >= 0 and 0 <= mu0 < mu_max and cost_scale >= 0
                and 0 <= noise_sigma < np.inf):
            raise ValueError(f"trajopt: need tol > 0, ftol >= 0, 0 <= mu0 < mu_max, cost_scale >= 0 and "
                             f"a finite noise_sigma >= 0, got tol={tol}, ftol={ftol}, mu0={mu0}, "
                             f"mu_max={mu_max}, cost_scale={cost_scale}, noise_sigma={noise_sigma}")
        self.lowlevel, self.problem = lowlevel, lowlevel.problem
        self.max_iter, self.tol, self.ftol = int(max_iter), float(tol), float(ftol)
        self.mu0, self.mu_max = float(mu0), float(mu_max)
        self.cost_scale = float(cost_scale)
        self.noise_sigma = float(noise_sigma)
        self.schedule = continuation_schedule(continuation, bool(lowlevel.activations))
        if starts not in ("auto", None):
            raise ValueError(f"starts: expected 'auto' or None, got {starts!r}")
        self.starts = starts
        #: raise mu after a step accepted at alpha < SHORT_STEP (and do not count it toward
        #: ftol): what the null-space refinement needs (hocp.highlevel.auto), where the
        #: iteration otherwise crawls at alpha ~1e-3; elsewhere it slowed convergence
        self.short_steps = bool(short_steps)
        #: stop a stage that stalls (CRAWL_STEPS, CRAWL_FTOL; SLOW_STEPS, SLOW_FTOL)
        self.stall = bool(stall)
        #: ftol of the intermediate continuation stages (they only carry v to the next stage)
        self.stage_ftol = max(float(stage_ftol), self.ftol)
        self.plant = (augmented.bind(lowlevel) if augmented is not None
                      else AugmentedPlant(lowlevel, compiled=compiled, codegen=codegen))
        self._backward = self.plant.backward if compiled else backward_pass
        pr = self.problem
        self.N, self.n_x, self.n_u, self.n_v = pr.steps, pr.plant.n_x, pr.plant.n_u, lowlevel.n_v
        self._h = pr.task.h.map(self.N + 1)
        self._H = lowlevel.derivation.H.map(self.N)

    @property
    def rollout_counts(self) -> dict:
        """Rollouts run by the compiled Function / redone step by step."""
        return self.plant.counts

    def cost(self, xs, us) -> float:
        """The problem's true cost J of a trajectory (the convention of hocp.model)."""
        return self.plant.cost(xs, us, 1.0)

    # -- rollouts --------------------------------------------------------------------------
    def rollout(self, v_bar, x_bar=None, k_ff=None, K=None, alpha: float = 1.0, s: float = 1.0,
                warm=None) -> ClosedLoopRollout | None:
        """Closed-loop rollout v_k = v_bar_k + alpha k_k + K_k (x_k - x_bar_k); None when the
        state becomes non-finite or blows up (|x| > BLOWUP) or the low level fails (the trial
        is kept in ``last_failed_trial`` to be explained by :meth:`explain_trial`)."""
        try:
            with np.errstate(all="ignore"):
                tr = self.plant.rollout(v_bar, x_bar, k_ff, K, alpha, s, warm)
        except (HocpError, ValueError, ArithmeticError, RuntimeError) as exc:   # LinAlgError is a ValueError
            if _interrupt.requested():
                raise KeyboardInterrupt from None
            tr, why = None, f"{type(exc).__name__}: {exc}"
        else:
            why = None
        if tr is not None and (not np.isfinite(tr.J) or first_bad(tr.x) is not None):
            tr, why = None, "non-finite cost or a state beyond the blow-up threshold"
        if tr is None:
            self.last_failed_trial = (v_bar, x_bar, k_ff, K, alpha, why)
        return tr

    last_failed_trial = None

    def explain_trial(self, trial=None) -> str:
        """Where a failed trial rollout left the finite states (:func:`hocp.highlevel.diagnosis.explain_trial`)."""
        return explain_trial(self, trial)

    def _initial(self, v_init, s: float) -> ClosedLoopRollout:
        N, n_v = self.N, self.n_v
        if v_init is None:
            tr = self.rollout(np.zeros((N, n_v)), s=s)
        elif isinstance(v_init, AffinePolicy) or callable(v_init):
            tr = self.plant.rollout_policy(v_init, s)
        else:
            v0 = np.asarray(v_init, float)
            if v0.shape != (N, n_v):
                raise DimensionError(f"trajopt v_init: expected shape {(N, n_v)}, got {v0.shape}")
            tr = self.rollout(v0, s=s)
        if tr is None:
            raise HocpError(diverged_message(self, v_init))
        return tr

    # -- regularisation and line search ----------------------------------------------------
    def backward(self, D: dict, mu: float, noise_sigma: float = 0.0):
        """Riccati sweep (:func:`hocp.highlevel.ilqr.backward_pass`): (k, K, (d1, d2)) or None."""
        out = self._backward(D, mu, noise_sigma)
        return None if out is None else out[:3]

    def _backward_regularized(self, D, mu, noise_sigma: float = 0.0):
        while mu <= self.mu_max:
            _interrupt.check()
            out = self.backward(D, mu, noise_sigma)
            if out is not None:
                return out, mu
            mu = raise_mu(mu, D)
        return None, mu

    def _line_search(self, tr: ClosedLoopRollout, bw, s: float, alpha0: float = 1.0):
        """Backtracking from ``alpha0``; (new trajectory, alpha, its derivatives) or (None, 0,
        None). A trial that fails (see :meth:`rollout`) or along which the derivatives are not
        finite is a failed trial: alpha shrinks."""
        k_ff, K, (d1, d2) = bw
        for alpha in (a for a in ALPHAS if a <= alpha0 * (1 + 1e-12)):
            new = self.rollout(tr.v, tr.x, k_ff, K, alpha, s, warm=(tr.lo, tr.up))
            if new is None:
                continue
            expected = -(alpha * d1 + alpha**2 * d2)
            if np.isfinite(new.J) and new.J < tr.J and (expected <= 0 or (tr.J - new.J) > 1e-4 * expected):
                D = self._derivatives(new, s)
                bad = nonfinite_step(D)
                if bad is None:
                    return new, alpha, D
                self.last_failed_trial = None
                self._derivative_failure = derivative_message(self, new, bad, f"the trial with alpha = {alpha:g}")
        return None, 0.0, None

    _derivative_failure = None

    # -- the iteration ---------------------------------------------------------------------
    def _derivatives(self, tr: ClosedLoopRollout, s: float) -> dict:
        """The augmented plant's derivatives at control-cost weight s (Gauss-Newton in the
        dynamics, the low level and h: a cost on the task's outputs gets H^T e_yy H, a cost
        on x its exact Hessian; :func:`hocp.highlevel.closedloop.state_cost_derivatives`).
        Projecting exact Hessians onto the positive semidefinite cone was tried and slowed
        convergence (the 2-link arm of tests/specs/good/manipulator_fit_trajopt.yaml ended
        at 0.051 instead of 1.3e-4 in 30 iterations); dropping h's curvature does not (the
        same 1.29e-4), and it is what lets a 4-5 link arm's reach converge at all."""
        return self.plant.derivatives(tr, s)

    def _stage(self, tr: ClosedLoopRollout, s: float, history: list) -> StageOutcome:
        """iLQR at control-cost weight s from ``tr`` (:func:`hocp.highlevel.stage.run_stage`)."""
        return run_stage(self, tr, s, history)

    def solve(self, v_init=None) -> TrajOptResult:
        """Optimise v from ``v_init``: None (v = 0, and with ``starts="auto"`` the LQ start
        too, the lower cost kept; module docstring), an (N, n_v) array, or a policy
        ``policy(k, y)`` (e.g. an AffinePolicy from :func:`design_reduced_lq`) rolled out
        closed loop to give the initial v; through the continuation stages."""
        if v_init is not None:
            return self._solve_once(v_init)
        t0 = time.perf_counter()
        lq = self.lq_policy if self.starts == "auto" and len(self.schedule) == 1 else None
        zero = dataclasses.replace(self._solve_once(None), start="zero")
        if lq is None:
            return zero
        runs = {"zero": zero}
        record = []
        try:
            runs["lq"] = dataclasses.replace(self._solve_once(lq), start="lq")
        except HocpError as exc:       # the LQ start's rollout diverged: v = 0 stands
            record.append({"start": "lq", "cost": float("nan"), "status": f"error: {exc}", "iterations": 0})
        ok = {k: r for k, r in runs.items() if r.status != "error"}
        best = min(ok.values(), key=lambda r: r.cost.total) if ok else zero
        record[:0] = [{"start": k, "cost": float(r.cost.total), "status": r.status,
                       "iterations": int(r.iterations)} for k, r in runs.items()]
        return dataclasses.replace(best, starts=tuple(record), solve_time_s=time.perf_counter() - t0,
                                   rollouts=dict(self.plant.counts))

    @functools.cached_property
    def lq_policy(self) -> AffinePolicy | None:
        """The reduced LQ on the outputs' kinematics (:func:`hocp.highlevel.lq.lq_start`): the
        second start and a candidate of :meth:`tuned_policy`; None where there is none."""
        return lq_start(self.lowlevel)

    def _solve_once(self, v_init) -> TrajOptResult:
        t0 = time.perf_counter()
        tr = self._initial(v_init, self.schedule[0])
        history, stages, total = [], [], 0
        for s in self.schedule:
            if tr.J != tr.J or s != self.schedule[0]:
                tr = self.rollout(tr.v, s=s, warm=(tr.lo, tr.up)) or tr
            if s == 1.0:
                history.append(tr.J)
            out = self._stage(tr, s, history)
            tr, D, bw, mu, status, message = out.tr, out.D, out.bw, out.mu, out.status, out.message
            stages.append({"scale": s, "iterations": out.iterations, "status": status})
            total += out.iterations
            if status == "error":
                break
        mu_fb, sigma_fb = mu, 0.0
        if bw is not None and status != "error":
            bw_fb, mu_b = feedback_pass(self, tr, D, bw, mu, self.noise_sigma)
            if bw_fb is not None:
                bw, mu_fb, sigma_fb = bw_fb, mu_b, self.noise_sigma
        K_x = bw[1] if bw is not None else np.zeros((self.N, self.n_v, self.n_x))
        return _result(self, tr, K_x, history, status, message, total, mu, time.perf_counter() - t0,
                       mu_fb, sigma_fb, tuple(stages))

    def policy(self, result: TrajOptResult, noise_sigma: float) -> AffinePolicy:
        """The feedback policy around ``result`` for noise ``noise_sigma`` (:func:`hocp.highlevel.gains.policy`)."""
        return policy(self, result, noise_sigma)

    def choose_policy(self, candidates: dict, sigma: float, eps: np.ndarray) -> tuple[str, dict]:
        """The candidate gains with the lowest mean cost on ``eps`` (:func:`hocp.highlevel.gains.choose_policy`)."""
        return choose_policy(self, candidates, sigma, eps)

    def tuned_policy(self, result: TrajOptResult, sigma: float, rng: np.random.Generator,
                     rollouts: int = TRAINING_ROLLOUTS) -> tuple[AffinePolicy, dict]:
        """Gains for ``result``'s nominal under noise ``sigma`` (:func:`hocp.highlevel.gains.tuned_policy`)."""
        return tuned_policy(self, result, sigma, rng, rollouts)

    def feedback_on_y(self, xs: np.ndarray, K_x: np.ndarray) -> np.ndarray:
        """K = -K_x H(x_k)^+ (:func:`hocp.highlevel.gains.feedback_on_y`)."""
        return feedback_on_y(self, xs, K_x)

    def controller(self, result: TrajOptResult, label: str = "hierarchical-trajopt") -> HierarchicalController:
        """The two-level controller: ``result.policy`` on y driving this low level."""
        return HierarchicalController(self.lowlevel, result.policy, label=label)

    def __repr__(self) -> str:
        return (f"HighLevelTrajOpt({self.lowlevel!r}, steps={self.N}, max_iter={self.max_iter}, "
                f"continuation={self.schedule})")


def _result(opt, tr: ClosedLoopRollout, K_x, history, status, message, it, mu, elapsed,
            mu_fb: float, sigma_fb: float, stages: tuple) -> TrajOptResult:
    xs, us, vs = tr.x, tr.u, tr.v
    pr = opt.problem
    P = np.repeat(opt.plant.p.reshape(-1, 1), opt.N + 1, axis=1)
    ys = np.array(opt._h(xs.T, P), float).T
    policy = AffinePolicy(v_bar=vs.copy(), K=opt.feedback_on_y(xs, K_x), y_bar=ys[:-1].copy())
    return TrajOptResult(status=status, message=message, iterations=it,
                         cost_history=np.array(history), t=pr.times, x=xs, u=us, v=vs, y=ys,
                         K_x=K_x, policy=policy, cost=pr.evaluate_cost(xs, us),
                         solve_time_s=elapsed, regularization=mu,
                         state_names=pr.plant.sym.states, control_names=pr.plant.sym.controls,
                         output_names=pr.task.outputs, feedback_regularization=float(mu_fb),
                         noise_sigma=float(sigma_fb), stages=stages,
                         rollouts=dict(opt.plant.counts))


def continuation_schedule(continuation, activations: bool) -> tuple[float, ...]:
    """The control-cost weights of the stages: ``continuation`` None / False (one stage at 1),
    "auto" (:data:`CONTINUATION` on plants with activation states, else one stage) or a
    sequence of finite weights >= 1 ending in 1."""
    if continuation is None or continuation is False:
        return (1.0,)
    if isinstance(continuation, str):
        if continuation != "auto":
            raise ValueError(f"continuation: expected 'auto', None or a sequence of weights, got {continuation!r}")
        return CONTINUATION if activations else (1.0,)
    s = tuple(float(v) for v in continuation)
    if not s or s[-1] != 1.0 or any(not (v >= 1 and np.isfinite(v)) for v in s):
        raise ValueError(f"continuation: weights must be finite, >= 1 and end in 1, got {continuation!r}")
    return s


def solve_trajopt(lowlevel: LowLevelController, *, v_init=None, **options) -> TrajOptResult:
    """One-shot: ``HighLevelTrajOpt(lowlevel, **options).solve(v_init)``."""
    return HighLevelTrajOpt(lowlevel, **options).solve(v_init)


def design_trajopt(lowlevel: LowLevelController, *, v_init=None, label: str = "hierarchical-trajopt",
                   tune_sigma: float = 0.0, tune_rng=None, **options) -> HierarchicalController:
    """High-level feedback policy by trajectory optimisation of v (eq. 37 and explicit models),
    composed with ``lowlevel``; analogous to :func:`~hocp.highlevel.lq.design_reduced_lq`.

    The optimisation result is attached as ``controller.trajopt`` (a :class:`TrajOptResult`).
    A failed optimisation (status ``error``) raises :class:`~hocp.errors.HocpError`. With
    ``tune_sigma > 0`` the feedback gains are chosen for that noise on training rollouts
    drawn from ``tune_rng`` (:meth:`HighLevelTrajOpt.tuned_policy`, what ``hocp run`` does),
    the choice attached as ``controller.gain_tuning``.
    """
    opt = HighLevelTrajOpt(lowlevel, **options)
    result = opt.solve(v_init)
    if result.status == "error":
        raise HocpError(f"design_trajopt: {result.message}")
    ctrl = opt.controller(result, label)
    ctrl.trajopt = result
    if tune_sigma > 0:
        ctrl.policy, ctrl.gain_tuning = opt.tuned_policy(result, tune_sigma, np.random.default_rng(tune_rng))
    return ctrl
