"""The reduced (high-level) LQ design of Section 5.1, eq. 59: a finite-horizon LQ on the
linear(ised) high-level model y' = F y + f0 + G v with a quadratic cost on y and v."""
from __future__ import annotations

import casadi as ca
import numpy as np

from .. import _interrupt
from ..controllers import HierarchicalController
from ..errors import DimensionError, HocpError
from ..lowlevel import LowLevelController
from ..lqr import tvlqr
from ..model import Problem
from ..interface import AffinePolicy

__all__ = ["design_reduced_lq", "quadratic_cost_on_y", "lq_start"]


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
        _interrupt.check()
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
    y0 = np.array(problem.task.h(problem.x0, problem.p), float).reshape(-1)
    F, f0, G = model.linearization(y0, problem.p)
    return HierarchicalController(lowlevel, _lq_policy(lowlevel, F, f0, G, R_v, y0), label=label)


def lq_start(lowlevel: LowLevelController) -> AffinePolicy | None:
    """A start for the trajectory optimisation of v (:mod:`hocp.highlevel.trajopt`): the
    reduced LQ of eq. 59 on the outputs' own kinematics at x0, or None when the costs are not
    written on the outputs. For an explicit model its linearisation; for the implicit one
    (eq. 37, no f(y)) y' = F y + f0 + G v with F the implied rows (y_i' = y_j, as p' = pd,
    eq. 47) and f0 the drift H a at x0 (gravity, a moving start) on the others: a point
    mass for y = [p; pd], an integrator for y = p. Its v knows where the target is, which
    v = 0 does not, and reaches basins of the high level's cost that v = 0 misses
    (docs/reproduction.md, section 10)."""
    problem, model, task = lowlevel.problem, lowlevel.model, lowlevel.problem.task
    y0 = np.array(task.h(problem.x0, problem.p), float).reshape(-1)
    if not model.implicit:
        F, f0, G = model.linearization(y0, problem.p)
    else:
        n_y = task.n_y
        F = np.zeros((n_y, n_y))
        for i, j in lowlevel.derivation.implied_outputs(problem.x0, problem.p).items():
            F[i, j] = 1.0
        Ha = lowlevel.evaluate(np.zeros(lowlevel.n_v), problem.x0)[5]
        f0 = Ha - F @ y0
        G = np.array(model.fG(y0, problem.p)[1], float)
    try:       # HocpError: the costs are not written on the outputs (quadratic_cost_on_y)
        return _lq_policy(lowlevel, F, f0, G, None, y0)
    except (HocpError, np.linalg.LinAlgError):
        return None


def _lq_policy(lowlevel: LowLevelController, F, f0, G, R_v, y0) -> AffinePolicy:
    """The finite-horizon LQ policy on y_{k+1} = y_k + dt (F y_k + f0 + G v_k) (eq. 59); on a
    low level with null-space commands (``nullspace=True``) their entries are 0 (w = 0: the
    minimum-effort allocation of eq. 11)."""
    problem, model = lowlevel.problem, lowlevel.model
    N, dt = problem.steps, problem.dt
    n_y = y0.size
    A_d = np.eye(n_y) + dt * F
    B_d = dt * G
    c_d = dt * f0
    if R_v is None:
        X, _, W, _, _, _ = lowlevel.evaluate(np.zeros(lowlevel.n_v), problem.x0)
        S = X @ np.linalg.solve(W, X.T)
        Gr = G[list(lowlevel.rows)]                  # the constraint's rows (implied ones left out)
        R_v = Gr.T @ np.linalg.pinv(S, rcond=1e-10, hermitian=True) @ Gr   # rows of S that vanish: eq. 52
        if np.linalg.eigvalsh(0.5 * (R_v + R_v.T)).min() <= 0:
            raise HocpError("design_reduced_lq: the low level cannot realise every direction of "
                            "G v at x0 (G^T (X W^-1 X^T)^+ G is singular); give R_v explicitly")
    R_v = np.atleast_2d(np.asarray(R_v, float))
    if R_v.shape != (model.n_v, model.n_v):
        raise DimensionError(f"R_v: expected shape ({model.n_v}, {model.n_v}), got {R_v.shape}")
    Q, q, QN, qN = quadratic_cost_on_y(problem, problem.times[:-1], y0)
    sol = tvlqr(A_d, B_d, Q, dt * R_v, QN, c=c_d, q=q, qN=qN, N=N)
    n_w = lowlevel.n_v - model.n_v
    v_bar = np.concatenate([sol.k, np.zeros((N, n_w))], axis=1)
    K = np.concatenate([-sol.K, np.zeros((N, n_w, n_y))], axis=1)
    return AffinePolicy(v_bar=v_bar, K=K, y_bar=np.zeros((N, n_y)))
