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
so is the curvature of h in costs declared on y (:func:`_state_cost_derivatives`).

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
from .._codegen import compiled_function
from .._fast import FastFunction
from ..lowlevel import LowLevelController
from ..lowlevel.active_rows import qp_solve_rows_sx
from ..lowlevel.active_set import qp_solve_sx
from ..lowlevel.sensitivity import sensitivity_expressions
from .ilqr import CompiledBackward

__all__ = ["AugmentedPlant", "Trajectory"]

#: threads of the mapped derivative evaluation in the CasADi VM (bitwise the same results)
_THREADS = max(1, min(4, os.cpu_count() or 1))


@dataclass
class Trajectory:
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


def _well_conditioned(X, W):
    """1 when X W^-1 X^T has a Cholesky factor whose smallest squared pivot exceeds 1e-10 of
    the largest (and of its largest entry): the test of the stepwise explicit solve."""
    S = ca.mtimes(X, ca.solve(W, X.T))
    n = S.shape[0]
    L = [[ca.SX(0)] * n for _ in range(n)]
    piv = []
    for j in range(n):
        s = S[j, j] - sum((L[j][k] ** 2 for k in range(j)), ca.SX(0))
        piv.append(s)
        r = ca.sqrt(ca.fmax(s, 1e-300))
        L[j][j] = r
        for i in range(j + 1, n):
            L[i][j] = (S[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))) / r
    piv = ca.vertcat(*piv)
    return ca.logic_and(ca.mmin(piv) > 0,
                        ca.mmin(piv) > 1e-10 * ca.fmax(ca.mmax(piv), ca.mmax(ca.fabs(S))))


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
        self._stage_cost = self._stage_cost_function()
        self._cost = self._cost_function()
        self._terminal = FastFunction(self._terminal_function())
        # the derivatives dominate an iteration in the VM (the Jacobians of X = H B~ through
        # the QP): there the steps are spread over the machine's cores (a thread map, the same
        # numbers to the bit; fig6 design 1.3x faster, benchmarks/RESULTS.md); the C code
        # stays a serial map
        deriv = self._derivative_function()
        self._deriv = self._wrap(deriv.map(self.N) if self.codegen else
                                 deriv.map(self.N, "thread", _THREADS))
        #: the backward pass of iLQR on this plant, compiled (hocp.highlevel.ilqr)
        self.backward = CompiledBackward(self.n_x, self.n_u, self.n_v, self.N, self._wrap)
        supported = lowlevel.form in ("qp", "explicit", "potential")
        self._rollout = self._wrap(self._step_function().mapaccum("rollout", self.N)) \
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

    def _deliver_expr(self, u):
        return u if self.noise is None else self.noise.mean_expr(u)

    def _wrap(self, fn: ca.Function):
        return FastFunction(compiled_function(fn) if self.codegen else fn)

    def bind(self, lowlevel: LowLevelController) -> "AugmentedPlant":
        """The same Functions for another low level of the same plant, task and cost (another
        target: only the parameter vector differs)."""
        other = object.__new__(AugmentedPlant)
        other.__dict__.update(self.__dict__)
        other.lowlevel, other.problem, other.p = lowlevel, lowlevel.problem, np.asarray(lowlevel.p, float)
        other.counts = {"compiled": 0, "stepwise": 0, "resumed_steps": 0}
        return other

    # -- Functions -----------------------------------------------------------------------
    def _symbols(self):
        sym = self.problem.plant.sym
        return sym.t, sym.x, sym.u, sym.p, ca.SX.sym("s")

    def _running(self, t, x, u, p, s):
        c, dt = self.problem.cost, self.problem.dt
        q = ca.substitute(c.q_expr, ca.vertcat(self.problem.plant.sym.t), ca.vertcat(t))
        return dt * (q + 0.5 * s * ca.bilin(c.R_expr, u, u))

    def _stage_cost_function(self) -> ca.Function:
        t, x, u, p, s = self._symbols()
        return ca.Function("l_s", [t, x, u, p, s], [self._running(t, x, u, p, s)])

    def _cost_function(self) -> FastFunction:
        """(T, X, U, p, s) -> J_s, exactly as Problem.evaluate_cost at s = 1."""
        N, n_x, n_u = self.N, self.n_x, self.n_u
        lmap = self._stage_cost.map(N)
        T, Xs = ca.MX.sym("T", 1, N), ca.MX.sym("X", n_x, N + 1)
        U, P, s = ca.MX.sym("U", n_u, N), ca.MX.sym("P", self.p.size), ca.MX.sym("s")
        J = ca.sum2(lmap(T, Xs[:, :-1], U, ca.repmat(P, 1, N), ca.repmat(s, 1, N))) \
            + self.problem.cost.terminal(Xs[:, -1], P)
        return FastFunction(ca.Function("J_s", [T, Xs, U, P, s], [ca.densify(J)]))

    def _terminal_function(self) -> ca.Function:
        sym, c = self.problem.plant.sym, self.problem.cost
        px, pxx = _state_cost_derivatives(c.terminal_expr, c.terminal_y_expr, self.problem.task, sym.x)
        return ca.Function("terminal", [sym.x, sym.p], [ca.densify(px), ca.densify(pxx)])

    def _derivative_function(self) -> ca.Function:
        """(t, x, v, p, lo, up, mode, s) -> A, B, F_u, S_v, S_x, l_x, l_v, l_xx, l_vv, l_vx."""
        t, x, usym, p, s = self._symbols()
        v = ca.SX.sym("v", self.n_v)
        lo, up, mode = ca.SX.sym("lo", self.n_a), ca.SX.sym("up", self.n_a), ca.SX.sym("mode")
        u, _ = sensitivity_expressions(self.lowlevel, x, v, p, lo, up, mode)
        Sx, Sv = ca.jacobian(u, x), ca.jacobian(u, v)
        wsym = ca.SX.sym("w", self.n_u)             # the delivered control
        Fw = ca.jacobian(self.problem.F(x, wsym, p), wsym)
        xn = self.problem.F(x, self._deliver_expr(usym), p)
        Fx, Fu = ca.jacobian(xn, x), ca.jacobian(xn, usym)
        l = self._running(t, x, usym, p, s)
        c, dt = self.problem.cost, self.problem.dt
        lxx, lx = ca.hessian(l, x)
        if c.q_y_expr is not None:      # Gauss-Newton through h (_state_cost_derivatives)
            tsub = lambda e: ca.substitute(e, ca.vertcat(self.problem.plant.sym.t), ca.vertcat(t))  # noqa: E731
            lxx = lxx - dt * _dropped_curvature(tsub(c.q_expr), tsub(c.q_y_expr), self.problem.task, x)
        luu, lu = ca.hessian(l, usym)
        lux = ca.jacobian(ca.gradient(l, usym), x)
        Fw = ca.substitute(Fw, wsym, self._deliver_expr(usym))
        part = ca.Function("part", [t, x, usym, p, s], [Fx, Fu, lx, lu, lxx, lux, luu, Fw])
        Fx, Fu, lx, lu, lxx, lux, luu, Fw = part(t, x, u, p, s)
        # Fu: the control's effect through the (mean) dynamics; Fw: the delivered control's,
        # which carries the noise (equal without a noise model)
        outs = [Fx + ca.mtimes(Fu, Sx), ca.mtimes(Fu, Sv), Fw if self.noise is not None else Fu, Sv, Sx,
                lx + ca.mtimes(Sx.T, lu), ca.mtimes(Sv.T, lu),
                lxx + ca.mtimes(Sx.T, lux) + ca.mtimes(lux.T, Sx) + ca.mtimes([Sx.T, luu, Sx]),
                ca.mtimes([Sv.T, luu, Sv]), ca.mtimes(Sv.T, lux + ca.mtimes(luu, Sx))]
        return ca.Function("augmented_derivatives", [t, x, v, p, lo, up, mode, s],
                           [ca.densify(o) for o in outs])

    def _step_function(self) -> ca.Function:
        """One compiled closed-loop step: (x, [v_bar; k; vec K; x_bar; lo0; up0], alpha, p, t, s)
        -> (x+, u, v, lo, up, mode, ok, l)."""
        ll, pr = self.lowlevel, self.problem
        n_x, n_v, n_u, n_a = self.n_x, self.n_v, self.n_u, self.n_a
        t, x, _, p, s = self._symbols()
        col = ca.SX.sym("col", 2 * n_v + n_v * n_x + n_x + 2 * n_a)
        alpha = ca.SX.sym("alpha")
        o = 2 * n_v + n_v * n_x
        vb, kf = col[:n_v], col[n_v:2 * n_v]
        K = ca.reshape(col[2 * n_v:o], n_v, n_x)
        xb, lo0, up0 = col[o:o + n_x], col[o + n_x:o + n_x + n_a], col[o + n_x + n_a:]
        v = vb + alpha * kf + ca.mtimes(K, x - xb)
        X, c, W, d = ll.terms(x, v, p)[:4]
        if ll.form == "qp":
            u, lo, up, mode, ok = _qp_sx(X, c, W, d, ll, lo0, up0, _limit_rows(ll, x, p))
        else:
            zero = ca.SX.zeros(n_u, 1)
            u, _ = sensitivity_expressions(ll, x, v, p, zero, zero, ca.SX(1))
            lo, up, mode = zero, zero, ca.SX(1)
            # the stepwise twin takes a pseudo-inverse where X W^-1 X^T is near singular (relative
            # pivot <= 1e-10, hocp.lowlevel.solvers): those steps are left to it
            ok = _well_conditioned(X, W) if X.shape[0] else ca.SX(1)
        xn = pr.F(x, self._deliver_expr(u), p)
        return ca.Function("closed_loop_step", [x, col, alpha, p, t, s],
                           [xn, u, v, lo, up, mode, ok, self._running(t, x, u, p, s)])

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
                warm=None) -> Trajectory | None:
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
        return Trajectory(xs, us, vs, lo, up, mode, self.cost(xs, us, s))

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
        return Trajectory(xs, us, vs, lo, up, mode, self.cost(xs, us, s), compiled=False)

    def _rollout_stepwise(self, v_bar, x_bar, k_ff, K, alpha, s) -> Trajectory | None:
        def command(k, x):
            v = v_bar[k].copy()
            if k_ff is not None:
                v += alpha * k_ff[k] + K[k] @ (x - x_bar[k])
            return v
        return self._stepwise(command, s)

    def rollout_policy(self, policy, s: float = 1.0) -> Trajectory | None:
        """Closed-loop rollout of a high-level policy v_k = policy(k, y_k) (stepwise)."""
        h = FastFunction(self.problem.task.h)
        return self._stepwise(lambda k, x: np.atleast_1d(policy(k, h(x, self.p)[0].ravel())), s)

    def _stepwise(self, command, s) -> Trajectory | None:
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
        return Trajectory(xs, us, vs, lo, up, mode, self.cost(xs, us, s), compiled=False)

    @property
    def has_output_costs(self) -> bool:
        """Whether a cost is declared on the task's outputs (its Hessian is Gauss-Newton)."""
        c = self.problem.cost
        return c.q_y_expr is not None or c.terminal_y_expr is not None

    def _curvature_functions(self):
        """(mapped (T, X, P) -> dt (q_xx - q_xx^GN) per step, (x, p) -> phi_xx - phi_xx^GN):
        the curvature of h in the output costs that the iteration's Gauss-Newton Hessians drop
        (:func:`_state_cost_derivatives`), built when first asked for."""
        if not self._curv:
            pr, sym = self.problem, self.problem.plant.sym
            c, t, x, p = pr.cost, sym.t, sym.x, sym.p
            parts = [ca.densify(_dropped_curvature(e_x, e_y, pr.task, x))
                     for e_x, e_y in ((c.q_expr, c.q_y_expr), (c.terminal_expr, c.terminal_y_expr))]
            run = ca.Function("q_curvature", [t, x, p], [pr.dt * parts[0]]).map(self.N)
            self._curv.extend([FastFunction(run), FastFunction(ca.Function("phi_curvature", [x, p], [parts[1]]))])
        return self._curv

    def derivatives(self, tr: Trajectory, s: float = 1.0) -> dict[str, np.ndarray]:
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

    def with_exact_cost(self, D: dict, tr: Trajectory) -> dict:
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


def _limit_rows(ll: LowLevelController, x, p):
    """The low level's state-limit rows (E, l, h, fin_l, fin_h) as SX, or None."""
    if ll.limits is None:
        return None
    E, lo, hi = ll.limits.expressions(x, p)
    return E, lo, hi, ca.DM(ll.limits.fin_lo.astype(float)), ca.DM(ll.limits.fin_hi.astype(float))


def _qp_sx(X, c, W, d, ll: LowLevelController, lo0, up0, rows):
    """The low level's compiled QP solve (u, lo, up, mode, ok): with its state-limit rows
    (:func:`hocp.lowlevel.active_rows.qp_solve_rows_sx`) or without them."""
    if rows is None:
        return qp_solve_sx(X, c, W, d, ll.lb, ll.ub, lo0, up0)
    return qp_solve_rows_sx(X, c, W, d, ll.lb, ll.ub, lo0, up0, rows)


def _flags(st) -> tuple[np.ndarray, np.ndarray]:
    """A step's active flags: the controls', then its state-limit rows' when it has them."""
    if st.rows_lower is None:
        return st.active_lower, st.active_upper
    return np.r_[st.active_lower, st.rows_lower], np.r_[st.active_upper, st.rows_upper]


def _dropped_curvature(e_x: ca.SX, e_y: ca.SX | None, task, x: ca.SX) -> ca.SX:
    """The exact minus the Gauss-Newton Hessian in x of a state cost: sum_i de/dy_i
    d^2 h_i/dx^2 for a cost on the outputs (:func:`_state_cost_derivatives`), zero on x."""
    return ca.hessian(e_x, x)[0] - _state_cost_derivatives(e_x, e_y, task, x)[1]


def _state_cost_derivatives(e_x: ca.SX, e_y: ca.SX | None, task, x: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Gradient and Hessian in x of a state cost. A cost declared on the task's outputs,
    e(x) = e_y(h(x)), gets the Gauss-Newton Hessian H^T e_yy H (the curvature of h is
    dropped, as the dynamics' and the low level's are): the exact Hessian adds
    sum_i de/dy_i d^2 h_i/dx^2, which is indefinite wherever the output is away from its
    target. On a 4-link arm reaching with a terminal cost on the hand, that term made the
    Riccati model predict almost no decrease (J 0.225 -> 0.142 in 100 full steps, the target
    never reached); with it dropped the same reaches converge in 0.2-0.4 s to +23% to +49%
    of the optimum (docs/reproduction.md, section 5). The feedback gains' last pass, at the
    converged trajectory, puts the curvature back (:meth:`AugmentedPlant.with_exact_cost`)."""
    if e_y is None:
        exx, ex = ca.hessian(e_x, x)
        return ex, exx
    y = task.y
    eyy, ey = ca.hessian(e_y, y)
    H = ca.jacobian(task.h_expr, x)
    sub = lambda e: ca.substitute(e, y, task.h_expr)  # noqa: E731
    return ca.mtimes(H.T, sub(ey)), ca.mtimes([H.T, sub(eyy), H])
