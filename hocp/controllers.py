"""Closed-loop controllers that :func:`hocp.simulate.simulate` runs, and their design.

Every controller has ``label``, ``reset()`` and ``step(x, k) -> (u, info)``.

- :class:`HierarchicalController`: a high-level policy v(k, y) driving a low-level u(v, x).
- :class:`StateFeedback`: u_k = u_bar[k] - K[k] (x - x_bar[k]), clamped to the bounds, with
  the gain rows of controls at an active bound zeroed (used by the optimum's TVLQR and by
  full-state baselines).
- :func:`design_reduced_lq`: finite-horizon LQ on the reduced (high-level) problem, eq. 59.
- :func:`design_state_lq`: finite-horizon LQ on the plant linearised at (x0, u = 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ._fast import FastFunction
from .errors import DimensionError, HocpError
from .highlevel import AffinePolicy
from .lowlevel import LowLevelController
from .lqr import tvlqr
from .model import Problem

__all__ = ["HierarchicalController", "StateFeedback", "design_reduced_lq", "design_state_lq",
           "quadratic_cost_on_y"]


class HierarchicalController:
    """High level + low level; ``step(x, k)`` returns u and the low-level diagnostics."""

    def __init__(self, lowlevel: LowLevelController, policy, *, label: str = "hierarchical"):
        self.lowlevel, self.policy, self.label = lowlevel, policy, label
        task = lowlevel.problem.task
        self._h = FastFunction(task.h)
        self.p = lowlevel.p

    def reset(self) -> None:
        return None

    def step(self, x: np.ndarray, k: int):
        y = self._h(x, self.p)[0].ravel()
        v = np.atleast_1d(self.policy(k, y))
        res = self.lowlevel.step(v, x)
        return res.u, res

    def __repr__(self) -> str:
        return f"HierarchicalController({self.label!r}, {self.lowlevel!r})"


@dataclass
class StateFeedback:
    """u_k = u_bar[k] - K[k] (x - x_bar[k]); clamp to [lb, ub], zero gains at active bounds."""

    u_bar: np.ndarray            # (N, n_u)
    K: np.ndarray                # (N, n_u, n_x)
    x_bar: np.ndarray            # (N, n_x)
    lb: np.ndarray
    ub: np.ndarray
    label: str = "state-feedback"
    info: dict = field(default_factory=dict)

    def reset(self) -> None:
        return None

    def step(self, x: np.ndarray, k: int):
        k = min(k, self.u_bar.shape[0] - 1)
        ub_, lb_ = self.ub, self.lb
        at_bound = (self.u_bar[k] <= lb_) | (self.u_bar[k] >= ub_)
        du = -(self.K[k] @ (x - self.x_bar[k]))
        du[at_bound] = 0.0
        return np.clip(self.u_bar[k] + du, lb_, ub_), None


def quadratic_cost_on_y(problem: Problem, times: np.ndarray, y0: np.ndarray):
    """Hessians and gradients of dt * q~(t, y) at y0 for each t, and of the terminal cost.

    The running cost must be declared on y (``Cost(q_y=...)``, eq. 4); a quadratic q~ is
    represented exactly, any other is replaced by its second-order expansion at y0.
    """
    cost, task = problem.cost, problem.task
    if cost.q_y_expr is None and not ca.SX(cost.q_expr).is_zero():
        raise HocpError("reduced LQ design needs the running state cost declared on y (q_y, eq. 4)")
    y, p, t = task.y, task.plant.sym.p, task.plant.sym.t
    qy = cost.q_y_expr if cost.q_y_expr is not None else ca.SX(0)
    ty = cost.terminal_y_expr
    if ty is None:
        if not ca.SX(cost.terminal_expr).is_zero():
            raise HocpError("reduced LQ design needs the terminal cost declared on y (terminal_y)")
        ty = ca.SX(0)
    Hq, gq = ca.hessian(qy, y)
    Ht, gt = ca.hessian(ty, y)
    fq = ca.Function("qy2", [t, y, p], [Hq, gq])
    ft = ca.Function("ty2", [y, p], [Ht, gt])
    Q, q = [], []
    for tk in times:
        H_, g_ = (np.array(v, float) for v in fq(tk, y0, problem.p))
        Q.append(problem.dt * H_)
        q.append(problem.dt * (g_.reshape(-1) - H_ @ y0))
    H_, g_ = (np.array(v, float) for v in ft(y0, problem.p))
    return np.array(Q), np.array(q), H_, g_.reshape(-1) - H_ @ y0


def design_reduced_lq(lowlevel: LowLevelController, *, R_v=None,
                      label: str = "hierarchical") -> HierarchicalController:
    """Finite-horizon LQ on y_{k+1} = y_k + dt (F y_k + f0 + G v_k) (eq. 59).

    The high-level model must be explicit (not implicit) and is linearised at y(x0)
    (exact for a linear model). ``R_v`` is the high-level control-cost Hessian; by default
    G^T (X W^-1 X^T)^-1 G at x0, i.e. the true control cost 1/2 u^T R u of the low-level
    solution u = X_W^dagger G v (eq. 34 at the initial state; a pseudo-inverse when rows of
    X vanish identically, as for y = [p; pd]).
    """
    problem, model = lowlevel.problem, lowlevel.model
    if model.implicit:
        raise HocpError("design_reduced_lq: the implicit model has no f(y); use trajectory "
                        "optimisation of v through the augmented plant instead")
    N, dt, p = problem.steps, problem.dt, problem.p
    y0 = np.array(problem.task.h(problem.x0, p), float).reshape(-1)
    F, f0, G = model.linearization(y0, p)
    n_y = y0.size
    A_d = np.eye(n_y) + dt * F
    B_d = dt * G
    c_d = dt * f0
    if R_v is None:
        X, _, W, _, _, _ = lowlevel.evaluate(np.zeros(model.n_v), problem.x0)
        S = X @ np.linalg.solve(W, X.T)
        R_v = G.T @ np.linalg.pinv(S, rcond=1e-10, hermitian=True) @ G   # rows of S that vanish: eq. 52
        if np.linalg.eigvalsh(0.5 * (R_v + R_v.T)).min() <= 0:
            raise HocpError("design_reduced_lq: the low level cannot realise every direction of "
                            "G v at x0 (G^T (X W^-1 X^T)^+ G is singular); give R_v explicitly")
    R_v = np.atleast_2d(np.asarray(R_v, float))
    if R_v.shape != (model.n_v, model.n_v):
        raise DimensionError(f"R_v: expected shape ({model.n_v}, {model.n_v}), got {R_v.shape}")
    Q, q, QN, qN = quadratic_cost_on_y(problem, problem.times[:-1], y0)
    sol = tvlqr(A_d, B_d, Q, dt * R_v, QN, c=c_d, q=q, qN=qN, N=N)
    policy = AffinePolicy(v_bar=sol.k.copy(), K=-sol.K, y_bar=np.zeros((N, n_y)))
    return HierarchicalController(lowlevel, policy, label=label)


def design_state_lq(problem: Problem, *, Q=None, QN=None, x_target=None,
                    label: str = "state-lq") -> StateFeedback:
    """Full-state LQ on the plant linearised at (x0, u = 0), driving x to ``x_target``.

    By default Q and QN are the Hessians of the declared running and terminal costs at x0.
    """
    plant, N, dt, p = problem.plant, problem.steps, problem.dt, problem.p
    sym = plant.sym
    x0 = problem.x0
    xt = x0 * 0 if x_target is None else np.asarray(x_target, float)
    jac = ca.Function("jF", [sym.x, sym.u, sym.p],
                      [ca.jacobian(problem.F(sym.x, sym.u, sym.p), sym.x),
                       ca.jacobian(problem.F(sym.x, sym.u, sym.p), sym.u),
                       problem.F(sym.x, sym.u, sym.p)])
    A, B, Fx = (np.array(v, float) for v in jac(xt, np.zeros(plant.n_u), p))
    c = Fx.reshape(-1) - A @ xt
    R = dt * np.array(problem.cost.R(xt, p), float)
    if Q is None or QN is None:
        Hq = ca.Function("Hq", [sym.t, sym.x, sym.p], [ca.hessian(problem.cost.q_expr, sym.x)[0]])
        Ht = ca.Function("Ht", [sym.x, sym.p], [ca.hessian(problem.cost.terminal_expr, sym.x)[0]])
        Qs = np.array([dt * np.array(Hq(t, xt, p), float) for t in problem.times[:-1]])
        Q = Qs if Q is None else dt * np.asarray(Q, float)
        QN = np.array(Ht(xt, p), float) if QN is None else np.asarray(QN, float)
    else:
        Q = dt * np.asarray(Q, float)
    # shift to deviation coordinates e = x - xt:  e+ = A e + B u + (c + A xt - xt)
    sol = tvlqr(A, B, Q, R, QN, c=c + A @ xt - xt, N=N)
    return StateFeedback(u_bar=sol.k.copy(), K=-sol.K, x_bar=np.broadcast_to(xt, (N, xt.size)).copy(),
                         lb=plant.u_lb, ub=plant.u_ub, label=label)
