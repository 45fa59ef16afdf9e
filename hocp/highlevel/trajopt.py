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
1 (the true cost). On the Figure 6 arm a direct start at s = 1 stalls in local minima where
the high level "kicks" (u = 1 on two or three muscles for a single step, 59-64% of the
control cost); with the weight high, kicks are expensive and the optimiser finds smooth
recruitment first. Together with the low level's recruitment potential (eq. 12,
:class:`~hocp.lowlevel.LowLevelController`) this took the y = [p; pd] gap from +130% to ~1%.
``"auto"`` (the default) uses the schedule 1000, 300, 100, 30, 10, 3, 1 on plants with
activation states and no continuation elsewhere.

Two starts (``starts="auto"``, the default, where there is no continuation and the costs are
written on the outputs): from v = 0 and from the reduced LQ of eq. 59 on the outputs' own
kinematics (:func:`hocp.highlevel.lq.lq_start`: a point mass for y = [p; pd]), the lower
cost kept (``result.starts`` records both). v = 0 does not know where the target is; on a
planar 3-link arm's reach it settled in a basin at +1783% of the optimum where the LQ start
found +22% (benchmarks/RESULTS.md). The design time is that of both runs.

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
from .._fast import FastFunction
from ..controllers import HierarchicalController
from ..errors import DimensionError, HocpError, SolverError
from ..lowlevel import LowLevelController
from ..model import CostBreakdown
from ..simulate import first_bad, describe_state
from .augmented import AugmentedPlant, Trajectory
from .ilqr import ALPHAS, backward_pass
from .lq import lq_start
from ..interface import AffinePolicy

#: training rollouts of :meth:`HighLevelTrajOpt.tuned_policy`, and its candidate gains
TRAINING_ROLLOUTS, GAIN_CANDIDATES = 20, ("trajopt", "lq", "none")

__all__ = ["HighLevelTrajOpt", "TrajOptResult", "design_trajopt", "solve_trajopt",
           "CONTINUATION"]

#: with ``short_steps``, an accepted step shorter than this raises mu instead of lowering it
SHORT_STEP = 0.1
#: a stage stops (status ``inaccurate``) after CRAWL_STEPS accepted steps in a row shorter than
#: SHORT_STEP that together lowered J by at most CRAWL_FTOL of it: the local model fails at the
#: low level's active-set changes and the iteration crawls (the UR5's default design on a
#: 0.2 m reach: 280 steps at alpha ~1e-3, 100 s, for 3.7% of J)
CRAWL_STEPS, CRAWL_FTOL = 10, 1e-2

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
                 short_steps: bool = False, crawl_steps: int = CRAWL_STEPS):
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
        self.schedule = self._schedule(continuation)
        if starts not in ("auto", None):
            raise ValueError(f"starts: expected 'auto' or None, got {starts!r}")
        self.starts = starts
        #: raise mu after a step accepted at alpha < SHORT_STEP (and do not count it toward
        #: ftol): what the null-space refinement needs (hocp.highlevel.auto), where the
        #: iteration otherwise crawls at alpha ~1e-3; elsewhere it slowed convergence
        self.short_steps = bool(short_steps)
        #: stop a stage that crawls (CRAWL_STEPS, CRAWL_FTOL); 0: never
        self.crawl_steps = int(crawl_steps)
        #: ftol of the intermediate continuation stages (they only carry v to the next stage)
        self.stage_ftol = max(float(stage_ftol), self.ftol)
        self.plant = (augmented.bind(lowlevel) if augmented is not None
                      else AugmentedPlant(lowlevel, compiled=compiled, codegen=codegen))
        self._backward = self.plant.backward if compiled else backward_pass
        pr = self.problem
        self.N, self.n_x, self.n_u, self.n_v = pr.steps, pr.plant.n_x, pr.plant.n_u, lowlevel.n_v
        self._h = pr.task.h.map(self.N + 1)
        self._H = lowlevel.derivation.H.map(self.N)

    def _schedule(self, continuation) -> tuple[float, ...]:
        if continuation is None or continuation is False:
            return (1.0,)
        if isinstance(continuation, str):
            if continuation != "auto":
                raise ValueError(f"continuation: expected 'auto', None or a sequence of weights, got {continuation!r}")
            return CONTINUATION if self.lowlevel.activations else (1.0,)
        s = tuple(float(v) for v in continuation)
        if not s or s[-1] != 1.0 or any(not (v >= 1 and np.isfinite(v)) for v in s):
            raise ValueError(f"continuation: weights must be finite, >= 1 and end in 1, got {continuation!r}")
        return s

    @property
    def rollout_counts(self) -> dict:
        """Rollouts run by the compiled Function / redone step by step."""
        return self.plant.counts

    def cost(self, xs, us) -> float:
        """The problem's true cost J of a trajectory (the convention of hocp.model)."""
        return self.plant.cost(xs, us, 1.0)

    # -- rollouts --------------------------------------------------------------------------
    def rollout(self, v_bar, x_bar=None, k_ff=None, K=None, alpha: float = 1.0, s: float = 1.0,
                warm=None) -> Trajectory | None:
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
        """Where a failed trial rollout left the finite states: the step, time and state,
        found stepwise (only when a message needs it)."""
        trial = trial or self.last_failed_trial
        if trial is None:
            return ""
        v_bar, x_bar, k_ff, K, alpha, why = trial
        x = self.problem.x0.copy()
        F, p, names = FastFunction(self.problem.F), self.plant.p, self.problem.plant.sym.states
        for k in range(self.N):
            v = v_bar[k].copy()
            if k_ff is not None:
                v = v + alpha * k_ff[k] + K[k] @ (x - x_bar[k])
            try:
                with np.errstate(all="ignore"):
                    u = self.lowlevel.step(v, x).u
                    xn = F(x, u, p)[0].ravel()
            except Exception as exc:  # noqa: BLE001 - described, not raised
                return (f"the trial rollout with alpha = {alpha:g} failed at step {k} (t = {k * self.problem.dt:g}; "
                        f"{describe_state(names, x)}): {type(exc).__name__}: {exc}")
            i = first_bad(xn)
            if i is not None:
                return (f"the trial rollout with alpha = {alpha:g} diverged at step {k} (t = {k * self.problem.dt:g}): "
                        f"{names[i]} = {xn[i]:.3g} after the step, from {describe_state(names, x)}")
            x = xn
        return f"the trial rollout with alpha = {alpha:g} failed ({why or 'no step identified'})"

    def _initial(self, v_init, s: float) -> Trajectory:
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
            raise HocpError(self._diverged_message(v_init))
        return tr

    def _diverged_message(self, v_init) -> str:
        """Where the initial rollout left the finite states (stepwise, to name the step)."""
        v0 = np.zeros((self.N, self.n_v)) if v_init is None or callable(v_init) else np.asarray(v_init, float)
        x = self.problem.x0.copy()
        F, p = FastFunction(self.problem.F), self.plant.p
        for k in range(self.N):
            _interrupt.check()
            try:
                u = self.lowlevel.step(v0[k], x).u
            except SolverError as exc:
                return f"trajopt: the initial rollout failed at step {k}: {exc}"
            xn = F(x, u, p)[0].ravel()
            if not np.isfinite(xn).all():
                i = int(np.argmax(~np.isfinite(xn)))
                return (f"trajopt: the initial rollout diverged at step {k} (t = {k * self.problem.dt:g}, "
                        f"{self.problem.plant.sym.states[i]} = {xn[i]:.3g} after it, "
                        f"max |x| = {np.abs(x).max():.3g} before the step); give a better v_init")
            x = xn
        return "trajopt: the initial rollout diverged (non-finite state); give a better v_init"

    # -- regularisation and line search ----------------------------------------------------
    @staticmethod
    def _mu_floor(D: dict) -> float:
        """Smallest nonzero regularisation: 1e-6 of the mean diagonal of l_vv."""
        return max(1e-6 * float(np.mean(np.diagonal(D["lvv"], axis1=1, axis2=2))), 1e-300)

    def _raise_mu(self, mu: float, D: dict) -> float:
        return max(10.0 * mu, self._mu_floor(D))

    def _lower_mu(self, mu: float, D: dict) -> float:
        mu = 0.1 * mu
        return mu if mu >= self._mu_floor(D) else self.mu0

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
            mu = self._raise_mu(mu, D)
        return None, mu

    def _line_search(self, tr: Trajectory, bw, s: float, alpha0: float = 1.0):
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
                bad = _nonfinite_step(D)
                if bad is None:
                    return new, alpha, D
                self.last_failed_trial = None
                self._derivative_failure = self._derivative_message(new, bad, f"the trial with alpha = {alpha:g}")
        return None, 0.0, None

    _derivative_failure = None

    def _derivative_message(self, tr: Trajectory, bad: tuple, what: str) -> str:
        k, key = bad
        names = self.problem.plant.sym.states
        state = describe_state(names, tr.x[min(k, self.N)])
        where = "the terminal cost" if k == self.N else f"step {k} (t = {k * self.problem.dt:g})"
        return f"non-finite derivatives ({key}) along {what} at {where}; {state}"

    # -- the iteration ---------------------------------------------------------------------
    def _derivatives(self, tr: Trajectory, s: float) -> dict:
        """The augmented plant's derivatives at control-cost weight s (Gauss-Newton in the
        dynamics, the low level and h: a cost on the task's outputs gets H^T e_yy H, a cost
        on x its exact Hessian; :func:`hocp.highlevel.augmented._state_cost_derivatives`).
        Projecting exact Hessians onto the positive semidefinite cone was tried and slowed
        convergence (the 2-link arm of tests/specs/good/manipulator_fit_trajopt.yaml ended
        at 0.051 instead of 1.3e-4 in 30 iterations); dropping h's curvature does not (the
        same 1.29e-4), and it is what lets a 4-5 link arm's reach converge at all."""
        return self.plant.derivatives(tr, s)

    def _stage(self, tr: Trajectory, s: float, history: list):
        """iLQR at control-cost weight s from ``tr``; (tr, D, bw, mu, status, message, its)."""
        mu, it, small, alpha0 = self.mu0, 0, 0, 1.0
        crawl, J_crawl = 0, tr.J          # accepted short steps in a row, J before the first
        ftol = self.ftol if s == 1.0 else self.stage_ftol
        status, message = "max-iterations", f"{self.max_iter} accepted steps without convergence"
        D = self._derivatives(tr, s)
        self.last_failed_trial = self._derivative_failure = None
        while True:
            _interrupt.check()
            bad = _nonfinite_step(D)
            if bad is not None:
                return tr, D, None, mu, "error", self._derivative_message(tr, bad, "the trajectory"), it
            bw, mu = self._backward_regularized(D, mu)
            if bw is None:
                return tr, D, None, mu, "inaccurate", "Q_vv not positive definite up to mu_max", it
            scale = max(self.cost_scale, abs(tr.J))
            if -(bw[2][0] + bw[2][1]) <= self.tol * scale:
                return tr, D, bw, mu, "optimal", "expected decrease below tolerance", it
            if it >= self.max_iter:
                return tr, D, bw, mu, status, message, it
            new, alpha, D_new = self._line_search(tr, bw, s, alpha0)
            if new is None:
                mu, alpha0 = self._raise_mu(mu, D), 1.0
                if mu > self.mu_max:
                    bw, mu = self._backward_regularized(D, self.mu0)
                    why = self._derivative_failure or self.explain_trial()
                    return tr, D, bw, mu, "inaccurate", ("no step decreased the cost with mu up to mu_max"
                                                         + (f"; the last failed trial: {why}" if why else "")), it
                continue
            # a step accepted only at alpha < SHORT_STEP means the quadratic model is poor at
            # this mu: raise it (and such a step says nothing about convergence), otherwise
            # the iteration crawls at alpha ~1e-3 (null-space refinements of 4-5 link arms)
            short = self.short_steps and alpha < SHORT_STEP
            small = small if short else (small + 1 if (tr.J - new.J) <= ftol * scale else 0)
            crawl, J_crawl = (crawl + 1, J_crawl if crawl else tr.J) if alpha < SHORT_STEP else (0, new.J)
            tr, it = new, it + 1
            if s == 1.0:
                history.append(tr.J)
            D = D_new
            mu = self._raise_mu(mu, D) if short else self._lower_mu(mu, D)
            alpha0 = min(1.0, 4.0 * alpha)
            if small >= 2:
                bw, mu = self._backward_regularized(D, mu)
                return tr, D, bw, mu, "optimal", (f"cost decrease below ftol = {ftol:g} twice "
                                                   "(the local model stops at active-set changes)"), it
            if self.crawl_steps and crawl >= self.crawl_steps:
                if J_crawl - tr.J <= CRAWL_FTOL * max(self.cost_scale, abs(tr.J)):
                    bw, mu = self._backward_regularized(D, mu)
                    return tr, D, bw, mu, "inaccurate", (
                        f"stalled: {crawl} accepted steps in a row shorter than alpha = {SHORT_STEP:g} lowered the "
                        f"cost by {(J_crawl - tr.J) / max(self.cost_scale, abs(tr.J), 1e-300):.2g} of it together (at most {CRAWL_FTOL:g}: the "
                        "local model fails at the low level's active-set changes)"), it
                crawl = 0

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
        ok = {k: r for k, r in runs.items() if r.success} or {k: r for k, r in runs.items() if r.status != "error"}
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
            tr, D, bw, mu, status, message, it = self._stage(tr, s, history)
            stages.append({"scale": s, "iterations": it, "status": status})
            total += it
            if status == "error":
                break
        mu_fb, sigma_fb = mu, 0.0
        if bw is not None and status != "error":
            bw_fb, mu_b = self._feedback_pass(tr, D, bw, mu, self.noise_sigma)
            if bw_fb is not None:
                bw, mu_fb, sigma_fb = bw_fb, mu_b, self.noise_sigma
        K_x = bw[1] if bw is not None else np.zeros((self.N, self.n_v, self.n_x))
        return self._result(tr, K_x, history, status, message, total, mu, time.perf_counter() - t0,
                            mu_fb, sigma_fb, tuple(stages))

    def _feedback_pass(self, tr: Trajectory, D: dict, bw, mu, noise_sigma: float):
        """The backward pass that gives the feedback gains at the final trajectory (module
        docstring): the least regularisation (a large line-search mu would shrink the gains
        toward zero: it is a step-size device, not a model), and the exact Hessians of costs
        on the outputs when that pass is positive definite at mu0 (the iteration's
        Gauss-Newton Hessians drop the curvature of h; at a converged trajectory the exact
        second-order model is the better one, as in iLQG), else the Gauss-Newton ones.
        (bw, mu) or (None, mu)."""
        if self.plant.has_output_costs:
            exact = self.backward(self.plant.with_exact_cost(D, tr), self.mu0, noise_sigma)
            if exact is not None:
                return exact, self.mu0
        if bw is not None and mu == self.mu0 and noise_sigma == 0:    # the last pass already is that one
            return bw, mu
        return self._backward_regularized(D, self.mu0, noise_sigma)

    def policy(self, result: TrajOptResult, noise_sigma: float) -> AffinePolicy:
        """The feedback policy around ``result``'s trajectory with gains designed for
        control-multiplicative noise ``noise_sigma`` (0: deterministic gains), from one more
        backward pass at the least regularisation (module docstring)."""
        tr = self.rollout(result.v, warm=None)
        if tr is None:
            raise HocpError("trajopt policy: the result's trajectory no longer rolls out")
        bw, _ = self._feedback_pass(tr, self._derivatives(tr, 1.0), None, None, noise_sigma)
        if bw is None:
            raise HocpError(f"trajopt policy: no positive-definite backward pass for sigma = {noise_sigma}")
        return AffinePolicy(v_bar=result.v.copy(), K=self.feedback_on_y(result.x, bw[1]),
                            y_bar=result.y[:-1].copy())

    def choose_policy(self, candidates: dict, sigma: float, eps: np.ndarray) -> tuple[str, dict]:
        """The candidate (name -> AffinePolicy on y, the same nominal) with the lowest mean cost
        under control-multiplicative noise ``sigma`` with the draws ``eps`` (R, N, n_u), in
        :func:`hocp.simulate`'s order: all rollouts of a candidate in one compiled call
        (:meth:`AugmentedPlant.noisy_costs`), a rollout whose steps do not all check out rerun
        stepwise (one that diverges or whose low level fails costs inf; without the compiled
        rollout, every rollout stepwise). (name, {name: mean cost}); all inf: the first."""
        means = {}
        for name, pol in candidates.items():
            if self.plant.compiled:
                J, good = self.plant.noisy_costs(pol, sigma, eps)
            else:
                J, good = np.zeros(eps.shape[0]), np.zeros(eps.shape[0], bool)
            for r in np.nonzero(~good)[0]:
                try:        # as hocp.simulate records a divergence: no overflow warnings
                    with np.errstate(over="ignore", invalid="ignore"):
                        J[r] = self.plant.noisy_cost_stepwise(pol, sigma, eps[r])
                except HocpError:
                    J[r] = np.inf
            means[name] = float(np.mean(J))
        return min(means, key=means.get), means

    def tuned_policy(self, result: TrajOptResult, sigma: float, rng: np.random.Generator,
                     rollouts: int = TRAINING_ROLLOUTS) -> tuple[AffinePolicy, dict]:
        """Feedback gains for ``result``'s nominal under noise ``sigma`` (:meth:`choose_policy`
        on ``rollouts`` training rollouts drawn from ``rng``, apart from any evaluation's)
        among :data:`GAIN_CANDIDATES`: the optimisation's own (K_x H^+), the reduced LQ's
        (:attr:`lq_policy`, where it has y's shape) and none. On a planar 4-link arm the
        first made every rollout diverge on 4 of 8 reaches even at 2% noise (the y feedback
        ignores the null-space states it cannot see); the LQ gains never diverged there.
        (policy, {chosen, training_mean_cost})."""
        pol = result.policy
        cands = {"trajopt": pol}
        if self.lq_policy is not None and self.lq_policy.K.shape == pol.K.shape:
            cands["lq"] = AffinePolicy(pol.v_bar, self.lq_policy.K.copy(), pol.y_bar)
        cands["none"] = AffinePolicy(pol.v_bar, np.zeros_like(pol.K), pol.y_bar)
        eps = rng.standard_normal((rollouts, self.N, self.n_u))
        name, means = self.choose_policy(cands, sigma, eps)
        return cands[name], {"chosen": name, "training_mean_cost": means}

    def feedback_on_y(self, xs: np.ndarray, K_x: np.ndarray) -> np.ndarray:
        """AffinePolicy gains K = -K_x H(x_k)^+ (module docstring), shape (N, n_v, n_y)."""
        N, n_y = self.N, self.problem.task.n_y
        P = np.repeat(self.plant.p.reshape(-1, 1), N, axis=1)
        H = np.array(self._H(xs[:-1].T, P), float).reshape(n_y, N, self.n_x).transpose(1, 0, 2)
        return -K_x @ np.linalg.pinv(H, rcond=1e-10)

    def _result(self, tr: Trajectory, K_x, history, status, message, it, mu, elapsed,
                mu_fb: float, sigma_fb: float, stages: tuple) -> TrajOptResult:
        xs, us, vs = tr.x, tr.u, tr.v
        pr = self.problem
        P = np.repeat(self.plant.p.reshape(-1, 1), self.N + 1, axis=1)
        ys = np.array(self._h(xs.T, P), float).T
        policy = AffinePolicy(v_bar=vs.copy(), K=self.feedback_on_y(xs, K_x), y_bar=ys[:-1].copy())
        return TrajOptResult(status=status, message=message, iterations=it,
                             cost_history=np.array(history), t=pr.times, x=xs, u=us, v=vs, y=ys,
                             K_x=K_x, policy=policy, cost=pr.evaluate_cost(xs, us),
                             solve_time_s=elapsed, regularization=mu,
                             state_names=pr.plant.sym.states, control_names=pr.plant.sym.controls,
                             output_names=pr.task.outputs, feedback_regularization=float(mu_fb),
                             noise_sigma=float(sigma_fb), stages=stages,
                             rollouts=dict(self.plant.counts))

    def controller(self, result: TrajOptResult, label: str = "hierarchical-trajopt") -> HierarchicalController:
        """The two-level controller: ``result.policy`` on y driving this low level."""
        return HierarchicalController(self.lowlevel, result.policy, label=label)

    def __repr__(self) -> str:
        return (f"HighLevelTrajOpt({self.lowlevel!r}, steps={self.N}, max_iter={self.max_iter}, "
                f"continuation={self.schedule})")


def _nonfinite_step(D: dict) -> tuple[int, str] | None:
    """(first step, derivative name) where a derivative is not finite; step N: the terminal."""
    first = None
    for key, a in D.items():
        a = np.asarray(a)
        if np.isfinite(a).all():
            continue
        k = D["A"].shape[0] if key in ("px", "pxx") else int(np.argwhere(~np.isfinite(a))[0][0])
        if first is None or k < first[0]:
            first = (k, key)
    return first


def solve_trajopt(lowlevel: LowLevelController, *, v_init=None, **options) -> TrajOptResult:
    """One-shot: ``HighLevelTrajOpt(lowlevel, **options).solve(v_init)``."""
    return HighLevelTrajOpt(lowlevel, **options).solve(v_init)


def design_trajopt(lowlevel: LowLevelController, *, v_init=None, label: str = "hierarchical-trajopt",
                   tune_sigma: float = 0.0, tune_rng=None, **options) -> HierarchicalController:
    """High-level feedback policy by trajectory optimisation of v (eq. 37 and explicit models),
    composed with ``lowlevel``; analogous to :func:`~hocp.controllers.design_reduced_lq`.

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
