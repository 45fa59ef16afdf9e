"""Closed-loop controllers that :func:`hocp.simulate.simulate` runs, and their design.

(The high-level designs that produce a HierarchicalController live in :mod:`hocp.highlevel`.)
Every controller has ``label``, ``reset()`` and ``step(x, k) -> (u, info)``.

- :class:`HierarchicalController`: a high-level policy v(k, y) driving a low-level u(v, x).
- :class:`StateFeedback`: u_k = u_bar[k] - K[k] (x - x_bar[k]), clamped to the bounds, with
  the gain rows of controls at an active bound zeroed (used by the optimum's TVLQR and by
  full-state baselines).
- :func:`design_state_lq`: finite-horizon LQ on the plant linearised at (x0, u = 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from typing import TYPE_CHECKING

from ._fast import FastFunction
from .errors import SolverError
from .lqr import tvlqr
from .model import Problem

if TYPE_CHECKING:
    from .lowlevel import LowLevelController

__all__ = ["HierarchicalController", "StateFeedback", "design_state_lq"]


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
    """u_k = u_bar[k] - K[k] (x - x_bar[k]), clamped to [lb, ub]; with ``hold_at_bounds``
    (default) the gains of controls whose nominal is at a bound are zeroed (they stay there),
    without it the clamp makes such feedback one-sided (it can leave the bound inward)."""

    u_bar: np.ndarray            # (N, n_u)
    K: np.ndarray                # (N, n_u, n_x)
    x_bar: np.ndarray            # (N, n_x)
    lb: np.ndarray
    ub: np.ndarray
    label: str = "state-feedback"
    info: dict = field(default_factory=dict)
    hold_at_bounds: bool = True

    def reset(self) -> None:
        return None

    def step(self, x: np.ndarray, k: int):
        k = min(k, self.u_bar.shape[0] - 1)
        ub_, lb_ = self.ub, self.lb
        du = -(self.K[k] @ (x - self.x_bar[k]))
        if self.hold_at_bounds:
            du[(self.u_bar[k] <= lb_) | (self.u_bar[k] >= ub_)] = 0.0
        return np.clip(self.u_bar[k] + du, lb_, ub_), None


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
    with np.errstate(invalid="ignore", over="ignore"):     # non-finite gains are raised below
        sol = tvlqr(A, B, Q, R, QN, c=c + A @ xt - xt, N=N)
    if not (np.isfinite(sol.K).all() and np.isfinite(sol.k).all()):
        raise SolverError("state LQ: the gains are not finite (are the cost Hessians or the linearised "
                          f"plant at x_target = {xt.tolist()} finite?)")
    return StateFeedback(u_bar=sol.k.copy(), K=-sol.K, x_bar=np.broadcast_to(xt, (N, xt.size)).copy(),
                         lb=plant.u_lb, ub=plant.u_ub, label=label)
