"""The augmented plant the high level controls (Figure 1): the plant closed by the low level,

    x_{k+1} = F(x_k, u(v_k, x_k)),   J_s = phi(x_N) + dt sum_k [q(t_k, x_k) + s/2 u_k^T R u_k],

with u(v, x) the low level's solution (:mod:`hocp.lowlevel`) and s a weight on the control
cost (1: the problem's true cost; the optimiser's continuation starts higher). Rollouts
and derivatives along a trajectory are what trajectory optimisation of v needs
(:mod:`hocp.highlevel.trajopt`).

Two rollouts, held equal by the tests ("a compiled path has a reference twin"):

- **compiled**: the whole closed-loop rollout is one CasADi ``mapaccum`` Function; at each
  step the low level is solved inside it, the bounded QP by the warm-started active-set
  method of :mod:`hocp.lowlevel.active_set` (exact, checked) and the explicit forms in
  closed form. A step whose solve does not check out (the active set did not settle, or an
  inconsistent rank-deficient X) makes that rollout run again stepwise.
- **stepwise**: N Python-level steps of :meth:`LowLevelController.step` (Clarabel and the
  active-set polish for the QP), the reference.

Derivatives (A = dx+/dx and B = dx+/dv of the closed loop, the chain rule through u(v, x),
and the Gauss-Newton cost derivatives) are one mapped CasADi Function of the trajectory and
its active sets: u is differentiated exactly with the active set held fixed
(:mod:`hocp.lowlevel.sensitivity`), second derivatives of F and u are dropped (iLQR), and
so is the curvature of h in costs declared on y
(:func:`hocp.highlevel.closedloop.state_cost_derivatives`).

Every Function takes the parameter vector p as an input, so one augmented plant serves
every target of a study (:meth:`AugmentedPlant.bind`); with ``codegen`` the Functions are
compiled to C (:mod:`hocp._codegen`, cached on disk, the VM as the fallback).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import _interrupt
from .._codegen import compiled_if
from .._fast import FastFunction
from ..lowlevel import LowLevelController
from . import closedloop
from .closedloop import flags as _flags
from .ilqr import CompiledBackward

__all__ = ["AugmentedPlant", "ClosedLoopRollout"]

#: threads of the mapped derivative evaluation in the CasADi VM (bitwise the same results)
_THREADS = max(1, min(4, os.cpu_count() or 1))


@dataclass
class ClosedLoopRollout:
    """One closed-loop rollout: states, controls, commands, active sets and modes, cost J_s."""

    x: np.ndarray        # (N+1, n_x)
    u: np.ndarray        # (N, n_u)
    v: np.ndarray        # (N, n_v)
    lo: np.ndarray       # (N, n_u [+ n_limits]) bool: held at the lower bound (controls, then
    up: np.ndarray       # the low level's state-limit rows when it has them)
    mode: np.ndarray     # (N,) 1: eq. 7 (or the explicit form), 0: eq. 15, -1: eq. 15 with the limits penalised
    J: float             # J_s at the weight s of the rollout
    compiled: bool = True

    @property
    def active(self) -> np.ndarray:
        return self.lo | self.up


class AugmentedPlant:
    """Rollouts, costs and derivatives of the plant closed by ``lowlevel`` (module doc)."""

    def __init__(self, lowlevel: LowLevelController, *, compiled: bool = True,
                 codegen: bool = False, noise=None):
        self.lowlevel, self.problem = lowlevel, lowlevel.problem
        #: with a :class:`~hocp.noise.ControlNoise` the plant is the noisy plant's mean model,
        #: x_{k+1} = F(x_k, m(u_k)) with m the mean delivered control (hocp.highlevel.noisy)
        self.noise = noise if noise is not None and noise.clipped else None
        pr = self.problem
        self.N, self.n_x, self.n_u, self.n_v = pr.steps, pr.plant.n_x, pr.plant.n_u, lowlevel.n_v
        #: active-set flags per step: the controls' and the low level's state-limit rows'
        self.n_a = self.n_u + lowlevel.n_limits
        self.p = np.asarray(lowlevel.p, float)
        self.codegen = bool(codegen)
        self._F = FastFunction(pr.F)
        self._h = FastFunction(pr.task.h)
        self._cost = FastFunction(closedloop.cost_function(pr, self.p.size))
        self._terminal = FastFunction(closedloop.terminal_function(pr))
        # the derivatives dominate an iteration in the VM (the Jacobians of X = H B~ through
        # the QP): there the steps are spread over the machine's cores (a thread map, the same
        # numbers to the bit; fig6 design 1.3x faster, benchmarks/RESULTS.md); the C code
        # stays a serial map
        deriv = closedloop.derivative_function(lowlevel, self.n_a, self.noise)
        self._deriv = self._wrap(deriv.map(self.N) if self.codegen else
                                 deriv.map(self.N, "thread", _THREADS))
        #: the backward pass of iLQR on this plant, compiled (hocp.highlevel.ilqr)
        self.backward = CompiledBackward(self.n_x, self.n_u, self.n_v, self.N, self._wrap)
        supported = lowlevel.form in ("qp", "explicit", "potential")
        self._rollout = self._wrap(closedloop.step_function(lowlevel, self.n_a, self.noise)
                                   .mapaccum("rollout", self.N)) \
            if compiled and supported else None
        self.counts = {"compiled": 0, "stepwise": 0, "resumed_steps": 0}
        self._noisy, self._noisy_R = None, 0     # the compiled Monte Carlo (hocp.highlevel.montecarlo), once needed
        self._curv = []     # built when first needed, shared by bound copies

    @property
    def compiled(self) -> bool:
        """Whether rollouts run as the compiled closed loop (else stepwise)."""
        return self._rollout is not None

    def _deliver(self, u: np.ndarray) -> np.ndarray:
        """What the dynamics are driven by: u, or its mean delivered value in the mean model."""
        return u if self.noise is None else self.noise.expected_control(u)

    def _wrap(self, fn: ca.Function):
        return FastFunction(compiled_if(fn, self.codegen))

    def bind(self, lowlevel: LowLevelController) -> "AugmentedPlant":
        """The same Functions for another low level of the same plant, task and cost (another
        target: only the parameter vector differs)."""
        other = object.__new__(AugmentedPlant)
        other.__dict__.update(self.__dict__)
        other.lowlevel, other.problem, other.p = lowlevel, lowlevel.problem, np.asarray(lowlevel.p, float)
        other.counts = {"compiled": 0, "stepwise": 0, "resumed_steps": 0}
        return other

    # -- the closed loop's CasADi Functions are built by hocp.highlevel.closedloop ----------
    # -- evaluation ----------------------------------------------------------------------
    def cost(self, xs, us, s: float = 1.0) -> float:
        """J_s of a trajectory (J, the problem's true cost, at s = 1)."""
        return float(self._cost(self.problem.times[:-1], xs.T, us.T, self.p, s)[0][0, 0])

    def _cols(self, v_bar, x_bar, k_ff, K, warm):
        N, n_x, n_v, n_u = self.N, self.n_x, self.n_v, self.n_a
        if k_ff is None:
            k_ff, K, x_bar = np.zeros((N, n_v)), np.zeros((N, n_v, n_x)), np.zeros((N + 1, n_x))
        lo, up = (np.zeros((N, n_u)), np.zeros((N, n_u))) if warm is None else warm
        return np.hstack([v_bar, k_ff, K.transpose(0, 2, 1).reshape(N, -1), x_bar[:N],
                          lo.astype(float), up.astype(float)]).T

    def rollout(self, v_bar, x_bar=None, k_ff=None, K=None, alpha: float = 1.0, s: float = 1.0,
                warm=None) -> ClosedLoopRollout | None:
        """Closed-loop rollout of v_k = v_bar_k + alpha k_k + K_k (x_k - x_bar_k); None when the
        state becomes non-finite. Compiled where the plant has the compiled rollout: a step
        whose compiled solve does not check out is solved by the stepwise low level
        (Clarabel and the exact polish) and the compiled rollout resumes after it; after
        ``MAX_RESUMES`` such steps the rest is stepwise. ``warm`` (lo, up) per step: the
        active sets the compiled QP starts from."""
        if self._rollout is None:
            self.counts["stepwise"] += 1
            return self._rollout_stepwise(v_bar, x_bar, k_ff, K, alpha, s)
        N, n_x, n_u = self.N, self.n_x, self.n_u
        cols = self._cols(v_bar, x_bar, k_ff, K, warm)
        P = np.repeat(self.p.reshape(-1, 1), N, axis=1)
        a = np.full((1, N), 0.0 if k_ff is None else float(alpha))
        T, S = self.problem.times[:-1].reshape(1, -1), np.full((1, N), float(s))
        xs = np.zeros((N + 1, n_x))
        us, vs = np.zeros((N, n_u)), np.zeros((N, self.n_v))
        lo, up, mode = np.zeros((N, self.n_a), bool), np.zeros((N, self.n_a), bool), np.ones(N)
        xs[0], start, resumes = self.problem.x0, 0, 0
        while start < N:
            _interrupt.check()
            pad = lambda M: np.hstack([M[:, start:], M[:, :start]])  # noqa: E731  (tail unused)
            out = self._rollout(xs[start], pad(cols), a, P, pad(T), S)
            n = N - start
            ok = out[6].ravel()[:n] > 0.5
            good = n if ok.all() else int(np.argmin(ok))
            sl = slice(start, start + good)
            xs[start + 1:start + good + 1] = out[0][:, :good].T
            us[sl], vs[sl] = out[1][:, :good].T, out[2][:, :good].T
            lo[sl], up[sl], mode[sl] = out[3][:, :good].T > 0.5, out[4][:, :good].T > 0.5, out[5].ravel()[:good]
            if not (np.isfinite(xs[:start + good + 1]).all() and np.isfinite(us[:start + good]).all()):
                return None
            start += good
            if start == N:
                break
            resumes += 1
            k = start          # the step whose compiled solve did not check out: stepwise
            v = v_bar[k].copy()
            if k_ff is not None:
                v += alpha * k_ff[k] + K[k] @ (xs[k] - x_bar[k])
            st = self.lowlevel.step(v, xs[k])
            us[k], vs[k], mode[k] = st.u, v, st.mode
            lo[k], up[k] = _flags(st)
            xs[k + 1] = self._F(xs[k], self._deliver(st.u), self.p)[0].ravel()
            if not np.isfinite(xs[k + 1]).all():
                return None
            start = k + 1
            if resumes > self.MAX_RESUMES:
                return self._finish_stepwise(xs, us, vs, lo, up, mode, start, v_bar, x_bar, k_ff, K, alpha, s)
        self.counts["compiled"] += 1
        self.counts["resumed_steps"] += resumes
        return ClosedLoopRollout(xs, us, vs, lo, up, mode, self.cost(xs, us, s))

    #: steps a compiled rollout hands to the stepwise solve before it finishes stepwise
    MAX_RESUMES = 8

    def _finish_stepwise(self, xs, us, vs, lo, up, mode, start, v_bar, x_bar, k_ff, K, alpha, s):
        self.counts["stepwise"] += 1
        for k in range(start, self.N):
            _interrupt.check()
            v = v_bar[k].copy()
            if k_ff is not None:
                v += alpha * k_ff[k] + K[k] @ (xs[k] - x_bar[k])
            st = self.lowlevel.step(v, xs[k])
            us[k], vs[k], mode[k] = st.u, v, st.mode
            lo[k], up[k] = _flags(st)
            xs[k + 1] = self._F(xs[k], self._deliver(st.u), self.p)[0].ravel()
            if not np.isfinite(xs[k + 1]).all():
                return None
        return ClosedLoopRollout(xs, us, vs, lo, up, mode, self.cost(xs, us, s), compiled=False)

    def _rollout_stepwise(self, v_bar, x_bar, k_ff, K, alpha, s) -> ClosedLoopRollout | None:
        def command(k, x):
            v = v_bar[k].copy()
            if k_ff is not None:
                v += alpha * k_ff[k] + K[k] @ (x - x_bar[k])
            return v
        return self._stepwise(command, s)

    def rollout_policy(self, policy, s: float = 1.0) -> ClosedLoopRollout | None:
        """Closed-loop rollout of a high-level policy v_k = policy(k, y_k) (stepwise)."""
        h = FastFunction(self.problem.task.h)
        return self._stepwise(lambda k, x: np.atleast_1d(policy(k, h(x, self.p)[0].ravel())), s)

    def _stepwise(self, command, s) -> ClosedLoopRollout | None:
        N, ll = self.N, self.lowlevel
        xs = np.zeros((N + 1, self.n_x))
        us, vs = np.zeros((N, self.n_u)), np.zeros((N, self.n_v))
        lo, up = np.zeros((N, self.n_a), bool), np.zeros((N, self.n_a), bool)
        mode = np.ones(N)
        xs[0] = self.problem.x0
        with np.errstate(over="ignore", invalid="ignore"):      # a diverging rollout returns None
            for k in range(N):
                _interrupt.check()
                vs[k] = command(k, xs[k])
                st = ll.step(vs[k], xs[k])
                us[k], mode[k] = st.u, st.mode
                if ll.form in ("qp", "penalty"):
                    lo[k], up[k] = _flags(st)
                xs[k + 1] = self._F(xs[k], self._deliver(st.u), self.p)[0].ravel()
                if not np.isfinite(xs[k + 1]).all():
                    return None
        return ClosedLoopRollout(xs, us, vs, lo, up, mode, self.cost(xs, us, s), compiled=False)

    @property
    def has_output_costs(self) -> bool:
        """Whether a cost is declared on the task's outputs (its Hessian is Gauss-Newton)."""
        c = self.problem.cost
        return c.q_y_expr is not None or c.terminal_y_expr is not None

    def _curvature_functions(self):
        """(mapped (T, X, P) -> dt (q_xx - q_xx^GN) per step, (x, p) -> phi_xx - phi_xx^GN):
        the curvature of h in the output costs that the iteration's Gauss-Newton Hessians drop
        (:func:`hocp.highlevel.closedloop.state_cost_derivatives`), built when first asked for."""
        if not self._curv:
            self._curv.extend(FastFunction(f) for f in closedloop.curvature_functions(self.problem))
        return self._curv

    def derivatives(self, tr: ClosedLoopRollout, s: float = 1.0) -> dict[str, np.ndarray]:
        """Augmented A, B, the low level's sensitivities and the cost derivatives along a
        trajectory (module docstring); costs on the outputs with their Gauss-Newton Hessians
        (:meth:`with_exact_cost` puts the curvature of h back)."""
        N, n_x, n_u, n_v = self.N, self.n_x, self.n_u, self.n_v
        P = np.repeat(self.p.reshape(-1, 1), N, axis=1)
        out = self._deriv(self.problem.times[:-1].reshape(1, -1), tr.x[:-1].T, tr.v.T, P,
                          tr.lo.T.astype(float), tr.up.T.astype(float), tr.mode.reshape(1, -1),
                          np.full((1, N), float(s)))
        blk = lambda a, cols: a.reshape(a.shape[0], N, cols).transpose(1, 0, 2)  # noqa: E731
        A, B, Fu, Sv, Sx = blk(out[0], n_x), blk(out[1], n_v), blk(out[2], n_u), blk(out[3], n_v), blk(out[4], n_x)
        px, pxx = self._terminal(tr.x[-1], self.p)
        return {"A": A, "B": B, "Fu": Fu, "Sv": Sv, "Sx": Sx, "lx": out[5].T, "lv": out[6].T,
                "lxx": blk(out[7], n_x), "lvv": blk(out[8], n_v), "lvx": blk(out[9], n_x),
                "px": px.reshape(-1), "pxx": pxx}

    def with_exact_cost(self, D: dict, tr: ClosedLoopRollout) -> dict:
        """``D`` (Gauss-Newton, along ``tr``) with the exact Hessians of the output costs (the
        feedback gains' last pass at a converged trajectory, :mod:`hocp.highlevel.trajopt`)."""
        if not self.has_output_costs:
            return D
        run, term = self._curvature_functions()
        N, n_x = self.N, self.n_x
        P = np.repeat(self.p.reshape(-1, 1), N, axis=1)
        c = run(self.problem.times[:-1].reshape(1, -1), tr.x[:-1].T, P)[0]
        return {**D, "lxx": D["lxx"] + c.reshape(n_x, N, n_x).transpose(1, 0, 2),
                "pxx": D["pxx"] + term(tr.x[-1], self.p)[0]}
