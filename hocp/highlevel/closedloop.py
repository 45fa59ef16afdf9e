"""The CasADi Functions of the plant closed by the low level (:mod:`hocp.highlevel.augmented`):
its running cost J_s, one compiled closed-loop step, and the derivatives along a trajectory
(A = dx+/dx, B = dx+/dv through u(v, x) at a fixed active set, the Gauss-Newton cost
derivatives). With ``noise`` (a clipped :class:`~hocp.noise.ControlNoise`) the dynamics are
driven by the mean delivered control, the noisy plant's mean model.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..lowlevel import LowLevelController
from ..lowlevel.active_rows import qp_solve_rows_sx
from ..lowlevel.active_set import qp_solve_sx
from ..lowlevel.sensitivity import sensitivity_expressions
from ..model import Problem

__all__ = ["symbols", "running_cost", "cost_function", "terminal_function", "derivative_function",
           "step_function", "curvature_functions", "state_cost_derivatives", "qp_sx", "limit_rows", "flags"]


def _delivered(noise):
    """u -> what drives the dynamics: u, or its mean delivered value under ``noise``."""
    return (lambda u: u) if noise is None else noise.mean_expr


def symbols(problem: Problem):
    """(t, x, u, p, s): the plant's symbols and the control-cost weight s."""
    sym = problem.plant.sym
    return sym.t, sym.x, sym.u, sym.p, ca.SX.sym("s")


def running_cost(problem: Problem, t, x, u, p, s):
    """dt [q(t, x) + s/2 u^T R u]."""
    c, dt = problem.cost, problem.dt
    q = ca.substitute(c.q_expr, ca.vertcat(problem.plant.sym.t), ca.vertcat(t))
    return dt * (q + 0.5 * s * ca.bilin(c.R_expr, u, u))


def cost_function(problem: Problem, n_p: int) -> ca.Function:
    """(T, X, U, p, s) -> J_s, exactly as Problem.evaluate_cost at s = 1."""
    N, n_x, n_u = problem.steps, problem.plant.n_x, problem.plant.n_u
    t, x, u, p, s = symbols(problem)
    lmap = ca.Function("l_s", [t, x, u, p, s], [running_cost(problem, t, x, u, p, s)]).map(N)
    T, Xs = ca.MX.sym("T", 1, N), ca.MX.sym("X", n_x, N + 1)
    U, P, s = ca.MX.sym("U", n_u, N), ca.MX.sym("P", n_p), ca.MX.sym("s")
    J = ca.sum2(lmap(T, Xs[:, :-1], U, ca.repmat(P, 1, N), ca.repmat(s, 1, N))) + problem.cost.terminal(Xs[:, -1], P)
    return ca.Function("J_s", [T, Xs, U, P, s], [ca.densify(J)])


def terminal_function(problem: Problem) -> ca.Function:
    """(x, p) -> the terminal cost's gradient and (Gauss-Newton) Hessian."""
    sym, c = problem.plant.sym, problem.cost
    px, pxx = state_cost_derivatives(c.terminal_expr, c.terminal_y_expr, problem.task, sym.x)
    return ca.Function("terminal", [sym.x, sym.p], [ca.densify(px), ca.densify(pxx)])


def derivative_function(ll: LowLevelController, n_a: int, noise=None) -> ca.Function:
    """(t, x, v, p, lo, up, mode, s) -> A, B, F_u, S_v, S_x, l_x, l_v, l_xx, l_vv, l_vx."""
    problem, deliver = ll.problem, _delivered(noise)
    t, x, usym, p, s = symbols(problem)
    v = ca.SX.sym("v", ll.n_v)
    lo, up, mode = ca.SX.sym("lo", n_a), ca.SX.sym("up", n_a), ca.SX.sym("mode")
    u, _ = sensitivity_expressions(ll, x, v, p, lo, up, mode)
    Sx, Sv = ca.jacobian(u, x), ca.jacobian(u, v)
    wsym = ca.SX.sym("w", problem.plant.n_u)             # the delivered control
    Fw = ca.jacobian(problem.F(x, wsym, p), wsym)
    xn = problem.F(x, deliver(usym), p)
    Fx, Fu = ca.jacobian(xn, x), ca.jacobian(xn, usym)
    l = running_cost(problem, t, x, usym, p, s)
    c, dt = problem.cost, problem.dt
    lxx, lx = ca.hessian(l, x)
    if c.q_y_expr is not None:      # Gauss-Newton through h (state_cost_derivatives)
        tsub = lambda e: ca.substitute(e, ca.vertcat(problem.plant.sym.t), ca.vertcat(t))  # noqa: E731
        lxx = lxx - dt * _dropped_curvature(tsub(c.q_expr), tsub(c.q_y_expr), problem.task, x)
    luu, lu = ca.hessian(l, usym)
    lux = ca.jacobian(ca.gradient(l, usym), x)
    Fw = ca.substitute(Fw, wsym, deliver(usym))
    part = ca.Function("part", [t, x, usym, p, s], [Fx, Fu, lx, lu, lxx, lux, luu, Fw])
    Fx, Fu, lx, lu, lxx, lux, luu, Fw = part(t, x, u, p, s)
    # Fu: the control's effect through the (mean) dynamics; Fw: the delivered control's,
    # which carries the noise (equal without a noise model)
    outs = [Fx + ca.mtimes(Fu, Sx), ca.mtimes(Fu, Sv), Fw if noise is not None else Fu, Sv, Sx,
            lx + ca.mtimes(Sx.T, lu), ca.mtimes(Sv.T, lu),
            lxx + ca.mtimes(Sx.T, lux) + ca.mtimes(lux.T, Sx) + ca.mtimes([Sx.T, luu, Sx]),
            ca.mtimes([Sv.T, luu, Sv]), ca.mtimes(Sv.T, lux + ca.mtimes(luu, Sx))]
    return ca.Function("augmented_derivatives", [t, x, v, p, lo, up, mode, s], [ca.densify(o) for o in outs])


def step_function(ll: LowLevelController, n_a: int, noise=None) -> ca.Function:
    """One compiled closed-loop step: (x, [v_bar; k; vec K; x_bar; lo0; up0], alpha, p, t, s)
    -> (x+, u, v, lo, up, mode, ok, l)."""
    pr, deliver = ll.problem, _delivered(noise)
    n_x, n_v, n_u = pr.plant.n_x, ll.n_v, pr.plant.n_u
    t, x, _, p, s = symbols(pr)
    col = ca.SX.sym("col", 2 * n_v + n_v * n_x + n_x + 2 * n_a)
    alpha = ca.SX.sym("alpha")
    o = 2 * n_v + n_v * n_x
    vb, kf = col[:n_v], col[n_v:2 * n_v]
    K = ca.reshape(col[2 * n_v:o], n_v, n_x)
    xb, lo0, up0 = col[o:o + n_x], col[o + n_x:o + n_x + n_a], col[o + n_x + n_a:]
    v = vb + alpha * kf + ca.mtimes(K, x - xb)
    X, c, W, d = ll.terms(x, v, p)[:4]
    if ll.form == "qp":
        u, lo, up, mode, ok = qp_sx(X, c, W, d, ll, lo0, up0, limit_rows(ll, x, p))
    else:
        zero = ca.SX.zeros(n_u, 1)
        u, _ = sensitivity_expressions(ll, x, v, p, zero, zero, ca.SX(1))
        lo, up, mode = zero, zero, ca.SX(1)
        # the stepwise twin takes a pseudo-inverse where X W^-1 X^T is near singular (relative
        # pivot <= 1e-10, hocp.lowlevel.solvers): those steps are left to it
        ok = _well_conditioned(X, W) if X.shape[0] else ca.SX(1)
    xn = pr.F(x, deliver(u), p)
    return ca.Function("closed_loop_step", [x, col, alpha, p, t, s],
                       [xn, u, v, lo, up, mode, ok, running_cost(pr, t, x, u, p, s)])


def curvature_functions(problem: Problem) -> tuple[ca.Function, ca.Function]:
    """(mapped (T, X, P) -> dt (q_xx - q_xx^GN) per step, (x, p) -> phi_xx - phi_xx^GN): the
    curvature of h in the output costs that the Gauss-Newton Hessians drop."""
    sym, c = problem.plant.sym, problem.cost
    t, x, p = sym.t, sym.x, sym.p
    parts = [ca.densify(_dropped_curvature(e_x, e_y, problem.task, x))
             for e_x, e_y in ((c.q_expr, c.q_y_expr), (c.terminal_expr, c.terminal_y_expr))]
    run = ca.Function("q_curvature", [t, x, p], [problem.dt * parts[0]]).map(problem.steps)
    return run, ca.Function("phi_curvature", [x, p], [parts[1]])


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


def limit_rows(ll: LowLevelController, x, p):
    """The low level's state-limit rows (E, l, h, fin_l, fin_h) as SX, or None."""
    if ll.limits is None:
        return None
    E, lo, hi = ll.limits.expressions(x, p)
    return E, lo, hi, ca.DM(ll.limits.fin_lo.astype(float)), ca.DM(ll.limits.fin_hi.astype(float))


def qp_sx(X, c, W, d, ll: LowLevelController, lo0, up0, rows, fallback_start: bool = False):
    """The low level's compiled QP solve (u, lo, up, mode, ok): with its state-limit rows
    (:func:`hocp.lowlevel.active_rows.qp_solve_rows_sx`) or without them (``fallback_start``:
    :func:`hocp.lowlevel.active_set.qp_solve_sx`'s last attempt)."""
    if rows is None:
        return qp_solve_sx(X, c, W, d, ll.lb, ll.ub, lo0, up0, fallback_start=fallback_start)
    return qp_solve_rows_sx(X, c, W, d, ll.lb, ll.ub, lo0, up0, rows)


def flags(st) -> tuple[np.ndarray, np.ndarray]:
    """A step's active flags: the controls', then its state-limit rows' when it has them."""
    if st.rows_lower is None:
        return st.active_lower, st.active_upper
    return np.r_[st.active_lower, st.rows_lower], np.r_[st.active_upper, st.rows_upper]


def _dropped_curvature(e_x: ca.SX, e_y: ca.SX | None, task, x: ca.SX) -> ca.SX:
    """The exact minus the Gauss-Newton Hessian in x of a state cost: sum_i de/dy_i
    d^2 h_i/dx^2 for a cost on the outputs (:func:`state_cost_derivatives`), zero on x."""
    return ca.hessian(e_x, x)[0] - state_cost_derivatives(e_x, e_y, task, x)[1]


def state_cost_derivatives(e_x: ca.SX, e_y: ca.SX | None, task, x: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Gradient and Hessian in x of a state cost. A cost declared on the task's outputs,
    e(x) = e_y(h(x)), gets the Gauss-Newton Hessian H^T e_yy H (the curvature of h is
    dropped, as the dynamics' and the low level's are): the exact Hessian adds
    sum_i de/dy_i d^2 h_i/dx^2, which is indefinite wherever the output is away from its
    target and stalls the Riccati model's predicted decrease (docs/reproduction.md, section
    10). The feedback gains' last pass, at the
    converged trajectory, puts the curvature back (:meth:`AugmentedPlant.with_exact_cost`)."""
    if e_y is None:
        exx, ex = ca.hessian(e_x, x)
        return ex, exx
    y = task.y
    eyy, ey = ca.hessian(e_y, y)
    H = ca.jacobian(task.h_expr, x)
    sub = lambda e: ca.substitute(e, y, task.h_expr)  # noqa: E731
    return ca.mtimes(H.T, sub(ey)), ca.mtimes([H.T, sub(eyy), H])
