"""Locally optimal feedback around the reference optimum (TVLQR, or iLQG under noise).

:func:`optimal_feedback` linearises ``problem.F`` along the optimum and runs the
time-varying LQR (iLQG when ``noise_sigma`` > 0) on the second-order expansion of the
running and terminal costs (Gauss-Newton on the dynamics: no dynamics curvature, as in iLQG).
Controls at an active bound are held fixed in the Riccati recursion (their columns of B are
dropped at that step), which is what :class:`~hocp.controllers.StateFeedback` does online by
zeroing their gain rows.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from .._codegen import compiled_if
from .._fast import FastFunction
from ..controllers import StateFeedback
from ..errors import DimensionError, HocpError, SolverError
from ..lqr import tvlqr
from ..model import Problem
from .nlp import OptimalResult

__all__ = ["TrajectoryLQ", "active_bounds", "optimal_feedback", "trajectory_lq", "trajectory_lq_batch"]


@dataclass(frozen=True)
class TrajectoryLQ:
    """Linear-quadratic model along a trajectory (the data of the TVLQR).

    dx_{k+1} = A[k] dx_k + B[k] du_k; stage cost 1/2 dx^T Q[k] dx + du^T S[k] dx
    + 1/2 du^T R[k] du with Q, S, R the Hessians of dt * l(t_k, x, u) at (x_k, u_k),
    l = q + 1/2 u^T R(x) u; terminal 1/2 dx^T QN dx with QN the Hessian of phi at x_N.
    """

    A: np.ndarray   # (N, n_x, n_x)  dF/dx
    B: np.ndarray   # (N, n_x, n_u)  dF/du
    Q: np.ndarray   # (N, n_x, n_x)
    S: np.ndarray   # (N, n_u, n_x)
    R: np.ndarray   # (N, n_u, n_u)  = dt R(x_k)
    QN: np.ndarray  # (n_x, n_x)
    q: np.ndarray = None   # (N, n_x) gradients of dt * l in x
    r: np.ndarray = None   # (N, n_u) gradients of dt * l in u
    qN: np.ndarray = None  # (n_x,) gradient of phi


def _stack(out, N: int, rows: int, cols: int, batch: int = 1) -> np.ndarray:
    """map output [M_0 M_1 ...] (rows, batch*N*cols) -> (batch, N, rows, cols)."""
    return np.asarray(out, float).reshape(rows, batch, N, cols).transpose(1, 2, 0, 3)


@lru_cache(maxsize=32)
def _lq_functions(plant, task, cost, dt: float, integrator: str, N: int, nb: int = 1,
                  codegen: bool = False) -> tuple[FastFunction, FastFunction]:
    """The stage derivatives mapped over N stages (of ``nb`` trajectories side by side) and the
    terminal ones over ``nb`` final states, dense, evaluated into numpy buffers (built once per
    plant, task, cost and horizon; every target reuses them; compiled to C with ``codegen``)."""
    from ..model import discretize
    sym = plant.sym
    n_x = sym.n_x
    xs, us, ps, ts = sym.x, sym.u, sym.p, sym.t
    ud = ca.SX.sym("u_dynamics", sym.n_u)
    xn = discretize(plant, dt, integrator)(xs, ud, ps)
    running = dt * (cost.q_expr + 0.5 * ca.bilin(cost.R_expr, us, us))
    H, g = ca.hessian(running, ca.vertcat(xs, us))
    outs = [ca.jacobian(xn, xs), ca.jacobian(xn, ud), H[:n_x, :n_x], H[n_x:, :n_x], H[n_x:, n_x:], g[:n_x], g[n_x:]]
    stage = ca.Function("lq_stage", [ts, xs, us, ud, ps], [ca.densify(o) for o in outs]).map(N)
    HN, gN = ca.hessian(cost.terminal_expr, xs)
    term = ca.Function("lq_term", [xs, ps], [ca.densify(HN), ca.densify(gN)])
    return (FastFunction(compiled_if(stage, codegen)),
            FastFunction(compiled_if(term if nb == 1 else term.map(nb), codegen)))


def trajectory_lq(problem: Problem, x: np.ndarray, u: np.ndarray, u_dynamics: np.ndarray | None = None,
                  codegen: bool = False) -> TrajectoryLQ:
    """Jacobians of ``problem.F`` and cost Hessians (and gradients) along (x (N+1, n_x), u (N, n_u));
    with ``u_dynamics`` the Jacobians of F are taken at those controls instead (the mean
    delivered control of a noisy plant, :mod:`hocp.optimal.ilqg`), the cost at u; ``codegen``:
    the derivatives compiled to C (:func:`hocp._codegen.compiled_function`)."""
    sym, N = problem.plant.sym, problem.steps
    x, u = np.asarray(x, float), np.asarray(u, float)
    if x.shape != (N + 1, sym.n_x) or u.shape != (N, sym.n_u):
        raise DimensionError(f"trajectory_lq: expected x {(N + 1, sym.n_x)} and u {(N, sym.n_u)}, "
                             f"got {x.shape} and {u.shape}")
    ud = None if u_dynamics is None else np.asarray(u_dynamics, float)[None]
    lq = trajectory_lq_batch(problem, x[None], u[None], ud, codegen=codegen)
    return TrajectoryLQ(**{f.name: getattr(lq, f.name)[0] for f in dataclasses.fields(TrajectoryLQ)})


def trajectory_lq_batch(problem: Problem, x: np.ndarray, u: np.ndarray, u_dynamics: np.ndarray | None = None,
                        codegen: bool = False) -> TrajectoryLQ:
    """:func:`trajectory_lq` of B trajectories at once, x (B, N+1, n_x), u (B, N, n_u): every
    field with a leading batch axis (one mapped evaluation of the stage derivatives)."""
    sym, N = problem.plant.sym, problem.steps
    n_x, n_u, nb = sym.n_x, sym.n_u, x.shape[0]
    stage, term = _lq_functions(problem.plant, problem.task, problem.cost, problem.dt,
                                problem.integrator, N * nb, nb, codegen)
    P = np.repeat(problem.p.reshape(-1, 1), N * nb, axis=1)
    ud = u if u_dynamics is None else u_dynamics
    t = np.tile(problem.times[:-1], nb).reshape(1, -1)
    flat = lambda a: a.reshape(nb * N, -1).T  # noqa: E731
    A, B, Q, S, R, qx, ru = stage(t, flat(x[:, :-1]), flat(u), flat(ud), P)
    HN, gN = term(x[:, -1].T, np.repeat(problem.p.reshape(-1, 1), nb, axis=1))
    QN = HN.reshape(n_x, nb, n_x).transpose(1, 0, 2)
    qN = gN.T.reshape(nb, n_x)
    sym2 = lambda M: 0.5 * (M + np.swapaxes(M, -1, -2))  # noqa: E731
    return TrajectoryLQ(A=_stack(A, N, n_x, n_x, nb), B=_stack(B, N, n_x, n_u, nb),
                        Q=sym2(_stack(Q, N, n_x, n_x, nb)), S=_stack(S, N, n_u, n_x, nb),
                        R=sym2(_stack(R, N, n_u, n_u, nb)), QN=sym2(QN),
                        q=qx.T.reshape(nb, N, n_x), r=ru.T.reshape(nb, N, n_u),
                        qN=qN)


def active_bounds(u: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                  tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Controls within ``tol * (1 + |bound|)`` of a finite bound, and u snapped onto them."""
    u = np.clip(np.asarray(u, float), lb, ub)
    near_lb = np.isfinite(lb) & (u - lb <= tol * (1.0 + np.abs(np.where(np.isfinite(lb), lb, 0))))
    near_ub = np.isfinite(ub) & (ub - u <= tol * (1.0 + np.abs(np.where(np.isfinite(ub), ub, 0))))
    snapped = np.where(near_lb, np.broadcast_to(lb, u.shape), u)
    snapped = np.where(near_ub, np.broadcast_to(ub, u.shape), snapped)
    return near_lb | near_ub, snapped


def optimal_feedback(problem: Problem, result: OptimalResult, *, noise_sigma: float = 0.0,
                     label: str = "optimal", bound_tol: float = 1e-6) -> StateFeedback:
    """Time-varying LQR (iLQG with ``noise_sigma`` > 0) around the optimum, as a StateFeedback.

    u_k = u*_k - K_k (x - x*_k). Controls within ``bound_tol`` (relative) of a bound are
    snapped onto it and held fixed in the Riccati recursion, so their gain rows are zero and
    the other gains account for them; StateFeedback then recognises them as active. State
    bounds are not represented in the feedback. ``info`` holds the LQRSolution, the active
    mask and the result's status. Raises :class:`~hocp.errors.SolverError` (from ``tvlqr``)
    if a control Hessian R + B^T P B is not positive definite (a cost non-convex enough
    along the trajectory) even after one retry with the state-cost Hessians projected onto
    the positive semidefinite cone (``info["convexified"]`` says whether it was used).
    """
    N, plant = problem.steps, problem.plant
    if result.x.shape != (N + 1, plant.n_x) or result.u.shape != (N, plant.n_u):
        raise DimensionError(f"optimal_feedback: the result's trajectory has shapes "
                             f"{result.x.shape}, {result.u.shape}; this problem needs "
                             f"{(N + 1, plant.n_x)}, {(N, plant.n_u)}")
    if not (np.isfinite(result.x).all() and np.isfinite(result.u).all()):
        raise HocpError(f"optimal_feedback: the result (status {result.status!r}, "
                        f"{result.message}) has no finite trajectory to linearise about")
    if noise_sigma < 0 or not np.isfinite(noise_sigma):
        raise DimensionError(f"noise_sigma: must be a finite number >= 0, got {noise_sigma}")
    lq = trajectory_lq(problem, result.x, result.u)
    active, u_bar = active_bounds(result.u, plant.u_lb, plant.u_ub, bound_tol)
    free = ~active
    B = lq.B * free[:, None, :]
    S = lq.S * free[:, :, None]
    # decouple held controls from free ones in R, so du_held = 0 exactly (no cross terms)
    same = (free[:, :, None] == free[:, None, :])
    convexified = False
    try:
        sol = tvlqr(lq.A, B, lq.Q, lq.R * same, lq.QN, S=S, N=N, control_noise=noise_sigma)
    except SolverError:
        # The state-cost Hessians of a nonlinear task map (e.g. |k(q) - p*|^2) are indefinite
        # along the redundant directions; with a small R that makes R + B^T P B indefinite.
        # Retry once with every Q, QN projected onto the PSD cone (Gauss-Newton-like).
        sol = tvlqr(lq.A, B, _psd(lq.Q), lq.R * same, _psd(lq.QN), S=S, N=N, control_noise=noise_sigma)
        convexified = True
    return StateFeedback(u_bar=u_bar, K=-sol.K, x_bar=result.x[:-1].copy(), lb=plant.u_lb,
                         ub=plant.u_ub, label=label,
                         info={"lqr": sol, "active": active, "noise_sigma": float(noise_sigma),
                               "status": result.status, "cost_optimal": result.cost.total,
                               "convexified": convexified})


def _psd(Q: np.ndarray) -> np.ndarray:
    """Symmetric matrices (one, or a stack) with their negative eigenvalues set to 0."""
    w, V = np.linalg.eigh(0.5 * (Q + np.swapaxes(Q, -1, -2)))
    return (V * np.maximum(w, 0.0)[..., None, :]) @ np.swapaxes(V, -1, -2)
