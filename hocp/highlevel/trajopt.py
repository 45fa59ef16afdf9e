"""Trajectory optimisation of the high-level control v through the augmented plant (Section 3.4).

The augmented plant is the plant closed by the low level (eq. 7, 11, 37):

    x_{k+1} = F(x_k, u(v_k, x_k)),     J = phi(x_N) + dt sum_k [q(t_k, x_k) + 1/2 u_k^T R u_k]

with F = ``problem.F`` and J the problem's true cost (the convention of :mod:`hocp.model`).
With the implicit model (eq. 37) the high level is given H a online through this plant; with
an explicit model (f, G prescribed or fitted) the same optimisation refines v for the
low level that compensates f - H a. Either way the optimiser works on v only (n_v controls).

Method: iLQR (Li & Todorov 2004, the paper's ref. 46) on v. The derivatives of the augmented
dynamics and cost are chain rules through u(v, x),

    A_k = F_x + F_u du/dx,   B_k = F_u du/dv,   l_v = du/dv^T l_u, ...

with du/dv, du/dx from the KKT sensitivity of the low-level problem
(:mod:`hocp.sensitivity`, exact on the active set). Second derivatives of F and of u(v, x)
are dropped (Gauss-Newton, as in iLQR); on a linear plant with a linear low level the
model is exact and one step reaches the LQ optimum.

Globalisation: Levenberg-Marquardt regularisation mu I on Q_vv, 0 (a pure Gauss-Newton step)
while that works, raised to 1e-6 times the mean diagonal of l_vv and then x10 on a
non-positive-definite Q_vv or a failed line search, lowered x0.1 (back to 0 below that
floor) after a success; a backtracking line search on the feed-forward step
(v = v_bar + alpha k + K (x - x_bar), alpha from 1 down to 1e-3, starting at 4x the last
accepted alpha) accepts a step only if the true cost decreases (Armijo ratio > 1e-4), so the
cost history is strictly decreasing.

Compiled rollout: with the explicit low level (eq. 11) on a plant without control bounds the
whole closed-loop rollout v -> u(v, x) -> F is one CasADi ``mapaccum`` Function, evaluated in
one call instead of N Python-level steps (``compiled=False`` turns it off). Each step's
S = X W^-1 X^T is returned and checked as the Python step checks it (a well-conditioned
Cholesky factor); if any step is rank deficient, that rollout is redone step by step, where
the minimum-norm solution of a consistent rank-deficient X is taken (eq. 52).

Status (hocp vocabulary): ``optimal`` when the expected decrease of the next step is below
``tol * max(1, |J|)`` (smooth convergence), or when two accepted steps in a row decreased J
by less than ``ftol * max(1, |J|)`` (with a bounded QP the local model is valid only until
the active set changes, so steps shrink instead of the expected decrease vanishing; the
message says which); ``max-iterations``; ``inaccurate`` when no step decreases the cost with
mu up to ``mu_max``; ``error`` for non-finite derivatives. A non-finite initial rollout
raises :class:`~hocp.errors.HocpError`.

Feedback on y (the choice documented here): iLQR returns dv = K_x dx. The high level sees
only y, so dx is replaced by the minimum-norm state deviation consistent with dy,
dx = H(x_bar_k)^+ dy, giving K_y = K_x H^+ (Moore-Penrose). The component K_x N_H acting on
redundant directions is dropped: that is the information the high level does not have by
construction. As :class:`~hocp.highlevel.AffinePolicy`: v = v_bar - K (y - y_bar), K = -K_y.
The gains are those of a last backward pass at the final trajectory with the least
regularisation (``mu0``, raised only as far as Q_vv needs): the line search's mu is a
step-size device and would shrink them.

Noise-aware gains (``noise_sigma`` = sigma > 0; Todorov & Li's iLQG, the paper's method): the
plant is driven by u (1 + sigma eps), eps ~ N(0, I) (:func:`hocp.simulate`), so the expected
cost-to-go gains 1/2 sigma^2 sum_i u_i^2 F_u,i^T V_xx' F_u,i. With u = u_bar + S_v dv + S_x dx
its quadratic part adds sigma^2 S^T D S, D = diag(F_u,i^T V_xx' F_u,i), to Q_vv, Q_vx and
Q_xx of that last backward pass. The nominal trajectory stays the deterministic optimum,
as for :func:`hocp.optimal.optimal_feedback` with ``noise_sigma``; for a linear plant and low
level the gains are then the optimal linear feedback of the multiplicative-noise LQ problem.
Beyond the linearisation they are a model, not a guarantee: for the 2-link arm and the
``implicit`` controller of tests/specs/good/manipulator_fit_trajopt.yaml (y = [p; pd]), run
under 50% noise with 200 rollouts, they lower the median cost by 21% (5.9e-4 vs 7.5e-4), but
3 rollouts diverge instead of 1 (that path folds the elbow through the singular q2 = pi).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

from .._fast import FastFunction
from ..controllers import HierarchicalController
from ..errors import DimensionError, HocpError
from ..lowlevel import LowLevelController, LowLevelSensitivity, chol_rank_ok_batch
from ..model import CostBreakdown
from .models import AffinePolicy

__all__ = ["HighLevelTrajOpt", "TrajOptResult", "design_trajopt", "solve_trajopt"]

_ALPHAS = tuple(0.5 ** i for i in range(11))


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

    ``max_iter`` accepted steps at most; ``tol`` (expected decrease) and ``ftol`` (actual
    decrease of two successive steps), both relative to max(1, |J|), for convergence;
    ``mu0`` / ``mu_max`` the Levenberg-Marquardt range; ``noise_sigma`` makes the feedback
    gains iLQG-style noise-aware for control-multiplicative noise of that level (module
    docstring).
    """

    def __init__(self, lowlevel: LowLevelController, *, max_iter: int = 100, tol: float = 1e-9,
                 ftol: float = 1e-6, mu0: float = 0.0, mu_max: float = 1e10,
                 cost_scale: float = 1.0, noise_sigma: float = 0.0, compiled: bool = True):
        if not isinstance(lowlevel, LowLevelController):
            raise TypeError(f"HighLevelTrajOpt: expected a LowLevelController, got {type(lowlevel).__name__}")
        if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
            raise ValueError(f"max_iter: must be an integer >= 1, got {max_iter!r}")
        if not (tol > 0 and ftol >= 0 and 0 <= mu0 < mu_max and cost_scale > 0
                and 0 <= noise_sigma < np.inf):
            raise ValueError(f"trajopt: need tol > 0, ftol >= 0, 0 <= mu0 < mu_max, cost_scale > 0 and "
                             f"a finite noise_sigma >= 0, got tol={tol}, ftol={ftol}, mu0={mu0}, "
                             f"mu_max={mu_max}, cost_scale={cost_scale}, noise_sigma={noise_sigma}")
        self.lowlevel, self.problem = lowlevel, lowlevel.problem
        self.max_iter, self.tol, self.ftol = int(max_iter), float(tol), float(ftol)
        self.mu0, self.mu_max = float(mu0), float(mu_max)
        #: tol and ftol are relative to max(cost_scale, |J|): give the cost's magnitude when it is << 1
        self.cost_scale = float(cost_scale)
        self.noise_sigma = float(noise_sigma)
        self.sens = LowLevelSensitivity(lowlevel)
        pr = self.problem
        self.N, self.n_x, self.n_u, self.n_v = pr.steps, pr.plant.n_x, pr.plant.n_u, lowlevel.n_v
        self._F = FastFunction(pr.F)
        self._stage, self._terminal, self._cost = self._cost_functions()
        self._h = pr.task.h.map(self.N + 1)
        self._H = lowlevel.derivation.H.map(self.N)
        #: the compiled rollout and the rows of X it drops (None: rollouts are stepwise)
        self._compiled, self._dropped_rows = (self._compile_rollout()
                                              if compiled and lowlevel.form == "explicit"
                                              and not pr.plant.bounded else (None, []))
        #: rollouts done by the compiled Function / redone step by step (rank-deficient S)
        self.rollout_counts = {"compiled": 0, "stepwise": 0}

    def _compile_rollout(self) -> tuple[FastFunction | None, list[int]]:
        """(x0, [v_bar; k; vec K; x_bar] per step, alpha, p) -> x, u, v, vec S, c over the
        horizon, the explicit low level (eq. 11) solved symbolically at each step; and the
        structurally zero rows of X it leaves out."""
        ll, pr = self.lowlevel, self.problem
        n_x, n_v = self.n_x, self.n_v
        x, p = ll.problem.plant.sym.x, ll.problem.plant.sym.p
        col = ca.SX.sym("col", 2 * n_v + n_v * n_x + n_x)
        alpha = ca.SX.sym("alpha")
        vb, kf = col[:n_v], col[n_v:2 * n_v]
        K = ca.reshape(col[2 * n_v:2 * n_v + n_v * n_x], n_v, n_x)
        xb = col[2 * n_v + n_v * n_x:]
        v = vb + alpha * kf + ca.mtimes(K, x - xb)
        X, c, W, _, _, _ = ll.terms(x, v, p)
        # rows of X that are structurally zero (y = [p; pd] without the predictive step, eq. 52)
        # carry no control: they are dropped, and their c must vanish (checked per rollout)
        rows = [i for i in range(X.size1()) if not X[i, :].is_zero()]
        if not rows:
            return None, []
        dropped = [i for i in range(X.size1()) if i not in rows]
        Xr, cr = X[rows, :], c[rows]
        WiXt = ca.mtimes(ca.DM(ll.W_inv), Xr.T) if ll.W_inv is not None else ca.solve(W, Xr.T)
        S = ca.mtimes(Xr, WiXt)
        u = ca.mtimes(WiXt, ca.solve(S, cr))
        xn = pr.F(x, u, p)
        step = ca.Function("step", [x, col, alpha, p], [xn, u, v, ca.vec(S), c])
        return FastFunction(step.mapaccum("rollout", self.N)), dropped

    def _cost_functions(self) -> tuple[FastFunction, FastFunction, FastFunction]:
        """Stage derivatives (mapped over N), terminal derivatives, and the true cost J."""
        pr = self.problem
        sym, c = pr.plant.sym, pr.cost
        t, x, u, p = sym.t, sym.x, sym.u, sym.p
        xn = pr.F(x, u, p)
        l = pr.dt * (c.q_expr + 0.5 * ca.bilin(c.R_expr, u, u))
        lxx, lx = ca.hessian(l, x)
        luu, lu = ca.hessian(l, u)
        lux = ca.jacobian(ca.gradient(l, u), x)
        outs = [ca.jacobian(xn, x), ca.jacobian(xn, u), lx, lu, lxx, lux, luu]
        stage = ca.Function("stage", [t, x, u, p], [ca.densify(o) for o in outs]).map(self.N)
        pxx, px = ca.hessian(c.terminal_expr, x)
        terminal = ca.Function("terminal", [x, p], [ca.densify(px), ca.densify(pxx)])
        # J exactly as Problem.evaluate_cost: dt [q + 1/2 u^T R u] summed, plus phi(x_N)
        lmap = ca.Function("l", [t, x, u, p], [l]).map(self.N)
        T, Xs = ca.MX.sym("T", 1, self.N), ca.MX.sym("X", self.n_x, self.N + 1)
        U, P = ca.MX.sym("U", self.n_u, self.N), ca.MX.sym("P", p.numel())
        J = ca.sum2(lmap(T, Xs[:, :-1], U, ca.repmat(P, 1, self.N))) + pr.cost.terminal(Xs[:, -1], P)
        cost = ca.Function("J", [T, Xs, U, P], [ca.densify(J)])
        return FastFunction(stage), FastFunction(terminal), FastFunction(cost)

    # -- rollouts --------------------------------------------------------------------------
    def rollout(self, v_bar, x_bar=None, k_ff=None, K=None, alpha: float = 1.0):
        """Closed-loop rollout v_k = v_bar_k + alpha k_k + K_k (x_k - x_bar_k) through the
        low level; returns (x, u, v, active) or None when the state becomes non-finite."""
        if self._compiled is not None:
            out = self._rollout_compiled(v_bar, x_bar, k_ff, K, alpha)
            if out is not False:
                self.rollout_counts["compiled"] += 1
                return out
        self.rollout_counts["stepwise"] += 1
        N, p = self.N, self.lowlevel.p
        xs = np.zeros((N + 1, self.n_x))
        us, vs = np.zeros((N, self.n_u)), np.zeros((N, self.n_v))
        active = np.zeros((N, self.n_u), dtype=bool)
        xs[0] = self.problem.x0
        for k in range(N):
            v = v_bar[k].copy()
            if k_ff is not None:
                v += alpha * k_ff[k] + K[k] @ (xs[k] - x_bar[k])
            s = self.lowlevel.step(v, xs[k])
            us[k], vs[k], active[k] = s.u, v, self.sens.active_set(s)
            xs[k + 1] = self._F(xs[k], s.u, p)[0].ravel()
            if not np.isfinite(xs[k + 1]).all():
                return None
        return xs, us, vs, active

    def _rollout_compiled(self, v_bar, x_bar, k_ff, K, alpha):
        """The compiled rollout; False when a step's S is not safely positive definite."""
        N, n_x, n_v = self.N, self.n_x, self.n_v
        if k_ff is None:
            k_ff, K, x_bar, alpha = np.zeros((N, n_v)), np.zeros((N, n_v, n_x)), np.zeros((N + 1, n_x)), 0.0
        cols = np.hstack([v_bar, k_ff, K.transpose(0, 2, 1).reshape(N, -1), x_bar[:N]]).T
        P = np.repeat(self.lowlevel.p.reshape(-1, 1), N, axis=1)     # mapaccum: one column per step
        xn, us, vs, S, c = self._compiled(self.problem.x0, cols, np.full((1, N), float(alpha)), P)
        n_r = self.problem.task.n_y - len(self._dropped_rows)
        S = S.T.reshape(N, n_r, n_r)
        if not np.isfinite(S).all():
            return False
        if self._dropped_rows and np.abs(c[self._dropped_rows]).max() > 1e-9 * (np.abs(c).max() + 1e-300):
            return False          # inconsistent: X u = c has no solution at some step
        if not chol_rank_ok_batch(0.5 * (S + S.transpose(0, 2, 1))):
            return False
        xs = np.vstack([self.problem.x0, xn.T])
        if not np.isfinite(xs).all():
            return None
        return xs, us.T.copy(), vs.T.copy(), np.zeros((N, self.n_u), dtype=bool)

    def _initial(self, v_init):
        N, n_v = self.N, self.n_v
        if v_init is None:
            return self.rollout(np.zeros((N, n_v)))
        if isinstance(v_init, AffinePolicy) or callable(v_init):
            return self._rollout_policy(v_init)
        v0 = np.asarray(v_init, float)
        if v0.shape != (N, n_v):
            raise DimensionError(f"trajopt v_init: expected shape {(N, n_v)}, got {v0.shape}")
        return self.rollout(v0)

    def _rollout_policy(self, policy):
        """Closed-loop rollout of a high-level policy v_k = policy(k, y_k)."""
        h, p = FastFunction(self.problem.task.h), self.lowlevel.p
        xs = np.zeros((self.N + 1, self.n_x))
        us, vs = np.zeros((self.N, self.n_u)), np.zeros((self.N, self.n_v))
        active = np.zeros((self.N, self.n_u), dtype=bool)
        xs[0] = self.problem.x0
        for k in range(self.N):
            vs[k] = np.atleast_1d(policy(k, h(xs[k], p)[0].ravel()))
            s = self.lowlevel.step(vs[k], xs[k])
            us[k], active[k] = s.u, self.sens.active_set(s)
            xs[k + 1] = self._F(xs[k], s.u, p)[0].ravel()
            if not np.isfinite(xs[k + 1]).all():
                return None
        return xs, us, vs, active

    def cost(self, xs, us) -> float:
        """The problem's true cost J of a trajectory (the convention of hocp.model)."""
        pr = self.problem
        return float(self._cost(pr.times[:-1], xs.T, us.T, pr.p)[0][0, 0])

    # -- derivatives and backward pass -----------------------------------------------------
    def derivatives(self, xs, us, vs, active) -> dict[str, np.ndarray]:
        """Augmented A, B and cost derivatives in (x, v) along a trajectory."""
        N, n_x, n_u = self.N, self.n_x, self.n_u
        pr = self.problem
        P = np.repeat(pr.p.reshape(-1, 1), N, axis=1)
        out = self._stage(pr.times[:-1], xs[:-1].T, us.T, P)
        blk = lambda a, cols: a.reshape(a.shape[0], N, cols).transpose(1, 0, 2)  # noqa: E731
        Fx, Fu, lx, lu = blk(out[0], n_x), blk(out[1], n_u), out[2].T, out[3].T
        lxx, lux, luu = blk(out[4], n_x), blk(out[5], n_x), blk(out[6], n_u)
        Sv, Sx, _ = self.sens.batch(vs, xs[:-1], us, active)
        SxT, SvT = Sx.transpose(0, 2, 1), Sv.transpose(0, 2, 1)
        luu_Sx = luu @ Sx
        px, pxx = self._terminal(xs[-1], pr.p)
        return {"A": Fx + Fu @ Sx, "B": Fu @ Sv, "Fu": Fu, "Sv": Sv, "Sx": Sx,
                "lx": lx + np.einsum("nij,ni->nj", Sx, lu), "lv": np.einsum("nij,ni->nj", Sv, lu),
                "lxx": lxx + SxT @ lux + lux.transpose(0, 2, 1) @ Sx + SxT @ luu_Sx,
                "lvv": SvT @ luu @ Sv, "lvx": SvT @ (lux + luu_Sx),
                "px": px.reshape(-1), "pxx": pxx}

    def backward(self, D: dict, mu: float, noise_sigma: float = 0.0):
        """Riccati sweep; (k, K, expected-decrease coefficients) or None if Q_vv + mu I is
        not positive definite at some step. ``noise_sigma`` > 0 adds the quadratic terms of
        control-multiplicative noise (module docstring): the gains K become noise-aware; k
        and the expected decrease stay those of the deterministic model."""
        N, n_v = self.N, self.n_v
        Vx, Vxx = D["px"], D["pxx"]
        k_ff, K = np.zeros((N, n_v)), np.zeros((N, n_v, self.n_x))
        d1 = d2 = 0.0
        mu_eye = mu * np.eye(n_v)
        AT, BT = D["A"].transpose(0, 2, 1), D["B"].transpose(0, 2, 1)
        for t in range(N - 1, -1, -1):
            A, B = D["A"][t], D["B"][t]
            VA, BV = Vxx @ A, BT[t] @ Vxx
            Qx, Qv = D["lx"][t] + AT[t] @ Vx, D["lv"][t] + BT[t] @ Vx
            Qxx, Qvx = D["lxx"][t] + AT[t] @ VA, D["lvx"][t] + BT[t] @ VA
            Qvv = D["lvv"][t] + BV @ B
            if noise_sigma > 0:
                Fu, Sv, Sx = D["Fu"][t], D["Sv"][t], D["Sx"][t]
                d = noise_sigma**2 * np.einsum("ij,ik,kj->j", Fu, Vxx, Fu)   # F_u,i^T V' F_u,i
                SvD, SxD = Sv.T * d, Sx.T * d
                Qvv, Qvx, Qxx = Qvv + SvD @ Sv, Qvx + SvD @ Sx, Qxx + SxD @ Sx
            L, info = dpotrf(0.5 * (Qvv + Qvv.T) + mu_eye, lower=1, clean=0)
            if info != 0:
                return None
            sol = dpotrs(L, np.column_stack([Qv, Qvx]), lower=1)[0]
            k, Kt = -sol[:, 0], -sol[:, 1:]
            KQ = Kt.T @ Qvv
            d1 += k @ Qv
            d2 += 0.5 * k @ Qvv @ k
            Vx = Qx + KQ @ k + Kt.T @ Qv + Qvx.T @ k
            Vxx = Qxx + KQ @ Kt + Kt.T @ Qvx + Qvx.T @ Kt
            Vxx = 0.5 * (Vxx + Vxx.T)
            k_ff[t], K[t] = k, Kt
        return k_ff, K, (d1, d2)

    @staticmethod
    def _mu_floor(D: dict) -> float:
        """Smallest nonzero regularisation: 1e-6 of the mean diagonal of l_vv."""
        return max(1e-6 * float(np.mean(np.diagonal(D["lvv"], axis1=1, axis2=2))), 1e-12)

    def _raise_mu(self, mu: float, D: dict) -> float:
        return max(10.0 * mu, self._mu_floor(D))

    def _lower_mu(self, mu: float, D: dict) -> float:
        mu = 0.1 * mu
        return mu if mu >= self._mu_floor(D) else self.mu0

    def _backward_regularized(self, D, mu, noise_sigma: float = 0.0):
        while mu <= self.mu_max:
            out = self.backward(D, mu, noise_sigma)
            if out is not None:
                return out, mu
            mu = self._raise_mu(mu, D)
        return None, mu

    def _line_search(self, traj, J, bw, alpha0: float = 1.0):
        """Backtracking from ``alpha0``; (new trajectory, J, alpha) or (None, J, 0)."""
        xs, _, vs, _ = traj
        k_ff, K, (d1, d2) = bw
        for alpha in (a for a in _ALPHAS if a <= alpha0 * (1 + 1e-12)):
            new = self.rollout(vs, xs, k_ff, K, alpha)
            if new is None:
                continue
            Jn = self.cost(new[0], new[1])
            expected = -(alpha * d1 + alpha**2 * d2)
            if np.isfinite(Jn) and Jn < J and (expected <= 0 or (J - Jn) > 1e-4 * expected):
                return new, Jn, alpha
        return None, J, 0.0

    # -- the iteration ---------------------------------------------------------------------
    def solve(self, v_init=None) -> TrajOptResult:
        """Optimise v from ``v_init``: None (v = 0), an (N, n_v) array, or a policy
        ``policy(k, y)`` (e.g. an AffinePolicy from :func:`design_reduced_lq`) rolled out
        closed loop to give the initial v."""
        t0 = time.perf_counter()
        traj = self._initial(v_init)
        if traj is None:
            raise HocpError("trajopt: the initial rollout diverged (non-finite state); "
                            "give a better v_init")
        J = self.cost(traj[0], traj[1])
        history, mu, it, small, alpha0 = [J], self.mu0, 0, 0, 1.0
        status, message = "max-iterations", f"{self.max_iter} accepted steps without convergence"
        D = self.derivatives(*traj)
        while True:
            if not all(np.isfinite(a).all() for a in D.values()):
                status, message, bw = "error", "non-finite derivatives along the trajectory", None
                break
            bw, mu = self._backward_regularized(D, mu)
            if bw is None:
                status, message = "inaccurate", "Q_vv not positive definite up to mu_max"
                break
            if -(bw[2][0] + bw[2][1]) <= self.tol * max(self.cost_scale, abs(J)):
                status, message = "optimal", "expected decrease below tolerance"
                break
            if it >= self.max_iter:
                break
            new, Jn, alpha = self._line_search(traj, J, bw, alpha0)
            if new is None:
                mu, alpha0 = self._raise_mu(mu, D), 1.0
                if mu > self.mu_max:
                    status, message = "inaccurate", "no step decreased the cost with mu up to mu_max"
                    bw, mu = self._backward_regularized(D, self.mu0)
                    break
                continue
            small = small + 1 if (J - Jn) <= self.ftol * max(self.cost_scale, abs(J)) else 0
            traj, J, it = new, Jn, it + 1
            history.append(J)
            D = self.derivatives(*traj)
            mu, alpha0 = self._lower_mu(mu, D), min(1.0, 4.0 * alpha)
            if small >= 2:
                bw, mu = self._backward_regularized(D, mu)
                status, message = "optimal", (f"cost decrease below ftol = {self.ftol:g} twice "
                                              "(the local model stops at active-set changes)")
                break
        mu_fb, sigma_fb = mu, 0.0
        if bw is not None and status != "error":
            # feedback gains at the final trajectory with the least regularisation: a large
            # line-search mu would shrink them toward zero (it is a step-size device, not a model)
            if mu == self.mu0 and self.noise_sigma == 0:    # the last pass already is that one
                bw_fb, mu_b = bw, mu
            else:
                bw_fb, mu_b = self._backward_regularized(D, self.mu0, self.noise_sigma)
            if bw_fb is not None:
                bw, mu_fb, sigma_fb = bw_fb, mu_b, self.noise_sigma
        K_x = bw[1] if bw is not None else np.zeros((self.N, self.n_v, self.n_x))
        return self._result(traj, K_x, history, status, message, it, mu, time.perf_counter() - t0,
                            mu_fb, sigma_fb)

    def feedback_on_y(self, xs: np.ndarray, K_x: np.ndarray) -> np.ndarray:
        """AffinePolicy gains K = -K_x H(x_k)^+ (module docstring), shape (N, n_v, n_y)."""
        N, n_y = self.N, self.problem.task.n_y
        P = np.repeat(self.lowlevel.p.reshape(-1, 1), N, axis=1)
        H = np.array(self._H(xs[:-1].T, P), float).reshape(n_y, N, self.n_x).transpose(1, 0, 2)
        return -K_x @ np.linalg.pinv(H, rcond=1e-10)

    def _result(self, traj, K_x, history, status, message, it, mu, elapsed,
                mu_fb: float, sigma_fb: float) -> TrajOptResult:
        xs, us, vs, _ = traj
        pr = self.problem
        P = np.repeat(pr.p.reshape(-1, 1), self.N + 1, axis=1)
        ys = np.array(self._h(xs.T, P), float).T
        policy = AffinePolicy(v_bar=vs.copy(), K=self.feedback_on_y(xs, K_x), y_bar=ys[:-1].copy())
        return TrajOptResult(status=status, message=message, iterations=it,
                             cost_history=np.array(history), t=pr.times, x=xs, u=us, v=vs, y=ys,
                             K_x=K_x, policy=policy, cost=pr.evaluate_cost(xs, us),
                             solve_time_s=elapsed, regularization=mu,
                             state_names=pr.plant.sym.states, control_names=pr.plant.sym.controls,
                             output_names=pr.task.outputs, feedback_regularization=float(mu_fb),
                             noise_sigma=float(sigma_fb))

    def controller(self, result: TrajOptResult, label: str = "hierarchical-trajopt") -> HierarchicalController:
        """The two-level controller: ``result.policy`` on y driving this low level."""
        return HierarchicalController(self.lowlevel, result.policy, label=label)

    def __repr__(self) -> str:
        return f"HighLevelTrajOpt({self.lowlevel!r}, steps={self.N}, max_iter={self.max_iter})"


def solve_trajopt(lowlevel: LowLevelController, *, v_init=None, **options) -> TrajOptResult:
    """One-shot: ``HighLevelTrajOpt(lowlevel, **options).solve(v_init)``."""
    return HighLevelTrajOpt(lowlevel, **options).solve(v_init)


def design_trajopt(lowlevel: LowLevelController, *, v_init=None, label: str = "hierarchical-trajopt",
                   **options) -> HierarchicalController:
    """High-level feedback policy by trajectory optimisation of v (eq. 37 and explicit models),
    composed with ``lowlevel``; analogous to :func:`~hocp.controllers.design_reduced_lq`.

    The optimisation result is attached as ``controller.trajopt`` (a :class:`TrajOptResult`).
    A failed optimisation (status ``error``) raises :class:`~hocp.errors.HocpError`.
    """
    opt = HighLevelTrajOpt(lowlevel, **options)
    result = opt.solve(v_init)
    if result.status == "error":
        raise HocpError(f"design_trajopt: {result.message}")
    ctrl = opt.controller(result, label)
    ctrl.trajopt = result
    return ctrl
