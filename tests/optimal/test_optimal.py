"""The reference optimum (hocp.optimal) against independent references.

- linear-quadratic problems: a finite-horizon discrete Riccati recursion written here, and
  scipy's / python-control's discrete algebraic Riccati solution for the long-horizon gains;
- a bounded linear problem: the same problem condensed into a QP and solved by Clarabel;
- derivatives of the TVLQR data: central finite differences on a nonlinear pendulum;
- other controllers' deterministic rollouts (state LQ, hierarchical), which the optimum must
  never lose to.
"""
from __future__ import annotations

import math

import casadi as ca
import clarabel
import control
import matplotlib.figure
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

import hocp
from hocp.errors import DimensionError, ModelError, SolverError
from hocp.optimal import (IPOPT_STATUS, OptimalControl, OptimalResult, active_bounds,
                          optimal_feedback, solve_optimal, trajectory_lq)
from hocp.plants import point_mass, redundant_sum

# --------------------------------------------------------------------------- problems

A_LIN = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -1.5]])
B_LIN = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
Q_LIN = np.diag([1.0, 0.5, 0.2])
R_LIN = np.array([[0.2, 0.05], [0.05, 0.1]])
QN_LIN = np.diag([3.0, 1.0, 0.5])
X0_LIN = np.array([1.0, -0.5, 0.3])


def linear_problem(*, dt=0.05, steps=40, integrator="euler", time_varying=True):
    """x' = A x + B u, q = w(t) 1/2 x^T Q x with w(t) = 1 + t (or 1), terminal 1/2 x^T QN x."""
    S = hocp.symbols(["x1", "x2", "x3"], ["u1", "u2"])
    pl = hocp.Plant(S, ca.mtimes(ca.DM(A_LIN), S.x), ca.DM(B_LIN), name="linear3")
    task = hocp.Task(pl, S["x1"], outputs=["y"])
    w = (1 + S.t) if time_varying else 1.0
    cost = hocp.Cost(S, q=w * 0.5 * ca.bilin(ca.DM(Q_LIN), S.x, S.x), R=R_LIN,
                     terminal=0.5 * ca.bilin(ca.DM(QN_LIN), S.x, S.x))
    return hocp.Problem(pl, task, cost, dt=dt, steps=steps, x0=X0_LIN, integrator=integrator)


def discrete_linear(dt, integrator):
    """Exact one-step maps of Euler and RK4 on x' = A x + B u with zero-order-hold u."""
    if integrator == "euler":
        return np.eye(3) + dt * A_LIN, dt * B_LIN
    M = dt * A_LIN
    Ad = sum(np.linalg.matrix_power(M, j) / math.factorial(j) for j in range(5))
    Bd = dt * sum(np.linalg.matrix_power(M, j) / math.factorial(j + 1) for j in range(4)) @ B_LIN
    return Ad, Bd


def riccati(Ad, Bd, Qs, Rd, QN, sigma=0.0):
    """Finite-horizon Riccati recursion (u_k = -K_k x_k), with the iLQG noise term."""
    N = len(Qs)
    P, Ks, Ps = QN, [None] * N, [None] * (N + 1)
    Ps[N] = QN
    for k in range(N - 1, -1, -1):
        BPB = Bd.T @ P @ Bd
        K = np.linalg.solve(Rd + BPB + sigma**2 * np.diag(np.diag(BPB)), Bd.T @ P @ Ad)
        P = Qs[k] + Ad.T @ P @ (Ad - Bd @ K)
        P = 0.5 * (P + P.T)
        Ks[k], Ps[k] = K, P
    return np.array(Ks), Ps


def point_mass_problem(bound=None, *, steps=100, dt=0.01):
    """Section 3.2 point mass, reach p = 0.3: terminal 10 (p - target)^2, R = 1e-2."""
    pl = point_mass(extra_params={"target": 0.3})
    if bound is not None:
        pl = hocp.Plant(pl.sym, pl.a_expr, pl.B_expr, u_lb=-bound, u_ub=bound, name="point_mass")
    S = pl.sym
    task = hocp.Task(pl, S["p"], outputs=["pos"])
    cost = hocp.Cost(S, task=task, R=1e-2, terminal_y=10.0 * (task.y[0] - S["target"]) ** 2)
    return hocp.Problem(pl, task, cost, dt=dt, steps=steps, x0=[0.0, 0.0], name="point_mass")


def redundant_sum_problem(decay=0.0, *, steps=100, dt=0.01):
    """Figure 2 / Section 2.1: x1 + x2 -> target, unequal control weights."""
    pl = redundant_sum(extra_params={"target": 1.0}, decay=decay)
    S = pl.sym
    task = hocp.Task(pl, S["x1"] + S["x2"], outputs=["sum"])
    cost = hocp.Cost(S, task=task, R=[1e-2, 2e-2], terminal_y=5.0 * (task.y[0] - S["target"]) ** 2)
    return hocp.Problem(pl, task, cost, dt=dt, steps=steps, x0=[0.2, -0.1], name="redundant_sum")


def pendulum_problem(bound=None, *, steps=60, dt=0.02):
    """A nonlinear plant with state-dependent B(x) and R(x), time-varying q, RK4."""
    S = hocp.symbols(["th", "om"], ["tau"], {"g": 9.81, "l": 1.0, "b": 0.1, "m": 1.0})
    th, om = S["th"], S["om"]
    a = ca.vertcat(om, -S["g"] / S["l"] * ca.sin(th) - S["b"] * om)
    B = ca.vertcat(0, 1 / (S["m"] * S["l"] ** 2 * (1 + 0.2 * ca.cos(th) ** 2)))
    kw = {} if bound is None else {"u_lb": -bound, "u_ub": bound}
    pl = hocp.Plant(S, a, B, name="pendulum", **kw)
    task = hocp.Task(pl, th, outputs=["angle"])
    cost = hocp.Cost(S, q=(1 + S.t) * 0.5 * (th - 1.0) ** 2 + 0.05 * ca.sin(th) ** 2 * om ** 2,
                     R=0.05 * (1 + 0.5 * ca.sin(th) ** 2),
                     terminal=10 * (1 - ca.cos(th - 1.0)) ** 2 + om ** 2 + 0.03 * th ** 4)
    return hocp.Problem(pl, task, cost, dt=dt, steps=steps, x0=[0.1, 0.0], integrator="rk4")


def hierarchical(problem):
    ll = hocp.LowLevelController(problem, hocp.HighLevelModel.integrator(problem.task))
    return hocp.design_reduced_lq(ll)


def no_worse(j_opt, j_other, rtol=1e-7):
    return j_opt <= j_other + rtol * abs(j_other) + 1e-12


# --------------------------------------------------------------------------- LQ references

@pytest.mark.parametrize("integrator,expand", [("euler", True), ("rk4", False)])
def test_linear_quadratic_equals_riccati(integrator, expand):
    pr = linear_problem(integrator=integrator)
    res = OptimalControl(pr, expand=expand).solve()
    assert res.status == "optimal" and res.message == "Solve_Succeeded"
    Ad, Bd = discrete_linear(pr.dt, integrator)
    Qs = [pr.dt * (1 + t) * Q_LIN for t in pr.times[:-1]]
    K, P = riccati(Ad, Bd, Qs, pr.dt * R_LIN, QN_LIN)
    xs, us = [X0_LIN], []
    for k in range(pr.steps):
        us.append(-K[k] @ xs[-1])
        xs.append(Ad @ xs[-1] + Bd @ us[-1])
    xs, us = np.array(xs), np.array(us)
    np.testing.assert_allclose(res.x, xs, atol=1e-6)
    np.testing.assert_allclose(res.u, us, atol=1e-6)
    j_ref = 0.5 * X0_LIN @ P[0] @ X0_LIN
    assert res.cost.total == pytest.approx(j_ref, rel=1e-6)
    # the NLP objective is the hocp cost convention, to round-off
    assert res.objective == pytest.approx(res.cost.total, rel=1e-12, abs=1e-15)
    assert res.constraint_violation < 1e-10


def test_feedback_gains_match_riccati_and_dare():
    pr = linear_problem(steps=300, time_varying=False)
    res = OptimalControl(pr).solve()
    Ad, Bd = discrete_linear(pr.dt, "euler")
    Qd, Rd = pr.dt * Q_LIN, pr.dt * R_LIN
    fb = optimal_feedback(pr, res)
    K_fin, _ = riccati(Ad, Bd, [Qd] * pr.steps, Rd, QN_LIN)
    np.testing.assert_allclose(fb.K, K_fin, rtol=1e-8, atol=1e-10)
    P = sla.solve_discrete_are(Ad, Bd, Qd, Rd)
    K_are = np.linalg.solve(Rd + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    K_ctl, _, _ = control.dlqr(Ad, Bd, Qd, Rd)
    np.testing.assert_allclose(K_ctl, K_are, rtol=1e-8)
    np.testing.assert_allclose(fb.K[0], K_are, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(fb.x_bar, res.x[:-1])
    np.testing.assert_allclose(fb.u_bar, res.u)


def test_noise_sigma_is_the_ilqg_riccati():
    pr = linear_problem(steps=50)
    res = OptimalControl(pr).solve()
    Ad, Bd = discrete_linear(pr.dt, "euler")
    Qs = [pr.dt * (1 + t) * Q_LIN for t in pr.times[:-1]]
    K_noisy, _ = riccati(Ad, Bd, Qs, pr.dt * R_LIN, QN_LIN, sigma=0.8)
    fb = optimal_feedback(pr, res, noise_sigma=0.8, label="iLQG")
    np.testing.assert_allclose(fb.K, K_noisy, rtol=1e-8, atol=1e-10)
    assert fb.label == "iLQG" and fb.info["noise_sigma"] == 0.8
    assert np.abs(fb.K - optimal_feedback(pr, res).K).max() > 1e-3  # the noise term matters


# --------------------------------------------------------------------------- vs other controllers

@pytest.mark.parametrize("bound", [None, 0.7])
def test_point_mass_optimum_never_worse(bound):
    pr = point_mass_problem(bound)
    res = OptimalControl(pr).solve()
    assert res.status == "optimal"
    j_lq = hocp.simulate(pr, hocp.design_state_lq(pr, x_target=[0.3, 0.0])).cost_total[0]
    j_h = hocp.simulate(pr, hierarchical(pr)).cost_total[0]
    assert no_worse(res.cost.total, j_lq) and no_worse(res.cost.total, j_h)
    if bound is None:  # linear-quadratic: the state LQ about the target is itself optimal
        assert res.cost.total == pytest.approx(j_lq, rel=1e-8)
    assert j_h > 10 * res.cost.total  # y = p on a point mass: dynamic incompatibility (3.2)


def test_pendulum_optimum_never_worse_than_state_lq():
    pr = pendulum_problem(bound=2.0)
    res = OptimalControl(pr).solve()
    j_lq = hocp.simulate(pr, hocp.design_state_lq(pr, x_target=[1.0, 0.0])).cost_total[0]
    j_lq0 = hocp.simulate(pr, hocp.design_state_lq(pr)).cost_total[0]
    assert res.status == "optimal"
    assert no_worse(res.cost.total, j_lq) and no_worse(res.cost.total, j_lq0)


@pytest.mark.parametrize("decay", [0.0, 1.0])
def test_redundant_sum_optimum_never_worse(decay):
    pr = redundant_sum_problem(decay)
    res = OptimalControl(pr).solve()
    assert res.status == "optimal"
    j_h = hocp.simulate(pr, hierarchical(pr)).cost_total[0]
    j_lq = hocp.simulate(pr, hocp.design_state_lq(pr, x_target=[0.5, 0.5])).cost_total[0]
    assert no_worse(res.cost.total, j_h) and no_worse(res.cost.total, j_lq)
    if decay == 0.0:
        # y' = u1 + u2 exactly, and R_v = (X W^-1 X^T)^-1 is the exact cost of u = X_W^+ v
        # (eq. 11, 34): the hierarchical controller is optimal here (Section 2.1, Figure 2).
        assert res.cost.total == pytest.approx(j_h, rel=1e-7)
    # minimal intervention: the optimum ends on the task manifold, not at a fixed point
    np.testing.assert_allclose(res.u[:, 0] / res.u[:, 1], 2.0, rtol=1e-6)  # u_i ~ 1 / R_i


# --------------------------------------------------------------------------- bounds

def condensed_point_mass_qp(pr, bound):
    """The bounded point-mass problem as a QP in u (x_N = A^N x0 + G u), solved by Clarabel."""
    N, dt = pr.steps, pr.dt
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[0.0], [dt]])
    g = np.hstack([np.linalg.matrix_power(A, N - 1 - k) @ B for k in range(N)])[0]
    w, r, target = 10.0, 1e-2, 0.3
    P = dt * r * np.eye(N) + 2 * w * np.outer(g, g)
    q = -2 * w * target * g
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(P)), q,
                                    sp.vstack([sp.eye(N), -sp.eye(N)]).tocsc(),
                                    np.full(2 * N, bound), [clarabel.NonnegativeConeT(2 * N)],
                                    settings)
    sol = solver.solve()
    assert str(sol.status).endswith("Solved")
    u = np.array(sol.x)
    return u, 0.5 * u @ P @ u + q @ u + w * target**2


def test_bounded_optimum_matches_qp_and_respects_bounds():
    bound = 0.7
    pr = point_mass_problem(bound)
    res = OptimalControl(pr).solve()
    u_ref, j_ref = condensed_point_mass_qp(pr, bound)
    assert res.status == "optimal"
    assert np.all(res.u <= bound) and np.all(res.u >= -bound)
    assert res.cost.total == pytest.approx(j_ref, rel=1e-6)
    np.testing.assert_allclose(res.u[:, 0], u_ref, atol=1e-4)
    assert res.objective == pytest.approx(res.cost.total, rel=1e-12)


def test_feedback_holds_controls_at_active_bounds():
    bound = 0.7
    pr = point_mass_problem(bound)
    res = OptimalControl(pr).solve()
    fb = optimal_feedback(pr, res)
    active = fb.info["active"][:, 0]
    assert 5 <= active.sum() <= pr.steps - 5  # the bound is active early, not throughout
    u_ref, _ = condensed_point_mass_qp(pr, bound)  # independent active set
    np.testing.assert_array_equal(active, u_ref >= bound - 1e-6)
    assert np.all(fb.K[active] == 0.0)
    # free steps have feedback, except the last: u_{N-1} moves only v_N, which costs nothing
    assert np.all(np.abs(fb.K[~active][:-1]).sum(axis=(1, 2)) > 0) and np.all(fb.K[-1] == 0)
    assert np.all(fb.u_bar[active] == bound)
    k_on, k_off = int(np.argmax(active)), int(np.argmax(~active))
    dx = np.array([-0.01, -0.05])  # behind the plan: an unbounded law would push harder
    u_on, _ = fb.step(fb.x_bar[k_on] + dx, k_on)
    u_off, _ = fb.step(fb.x_bar[k_off] + dx, k_off)
    assert u_on[0] == bound
    assert u_off[0] != pytest.approx(fb.u_bar[k_off, 0], abs=1e-6)
    # noise-free, the feedback reproduces the optimum it was designed about
    ro = hocp.simulate(pr, fb)
    np.testing.assert_allclose(ro.x[0], res.x, atol=1e-6)
    assert ro.cost_total[0] == pytest.approx(res.cost.total, rel=1e-6)


def test_feedback_reduces_cost_under_noise():
    pr = point_mass_problem(None)
    res = OptimalControl(pr).solve()
    fb = optimal_feedback(pr, res, noise_sigma=0.5)
    open_loop = hocp.StateFeedback(u_bar=res.u, K=np.zeros_like(fb.K), x_bar=fb.x_bar,
                                   lb=pr.plant.u_lb, ub=pr.plant.u_ub, label="open-loop")
    j_fb = hocp.simulate(pr, fb, sigma=0.5, rollouts=100, rng=np.random.default_rng(0))
    j_ol = hocp.simulate(pr, open_loop, sigma=0.5, rollouts=100, rng=np.random.default_rng(0))
    assert j_fb.cost_total.mean() < 0.8 * j_ol.cost_total.mean()


def test_active_bounds_snaps_within_tolerance():
    lb, ub = np.array([-1.0, -np.inf]), np.array([1.0, np.inf])
    u = np.array([[1.0 - 1e-8, 0.3], [-1.0 + 1e-3, 5.0], [1.0 + 1e-9, -7.0]])
    active, snapped = active_bounds(u, lb, ub, tol=1e-6)
    np.testing.assert_array_equal(active, [[True, False], [False, False], [True, False]])
    np.testing.assert_array_equal(snapped[:, 0], [1.0, -1.0 + 1e-3, 1.0])


# --------------------------------------------------------------------------- infeasibility

def test_x0_outside_state_bounds_is_infeasible():
    pr = point_mass_problem(0.5)
    res = OptimalControl(pr, x_lb=[0.1, -10.0], x_ub=[1.0, 10.0]).solve()
    assert res.status == "infeasible" and res.message == "Infeasible_Problem_Detected"
    assert res.constraint_violation > 1e-3
    assert res.summary()["status"] == "infeasible"


def test_unreachable_state_bound_is_infeasible():
    pr = point_mass_problem(0.5)  # |f| <= 0.5 for 1 s: p(T) <= 0.25 from rest
    x_lb = np.full((pr.steps + 1, 2), -np.inf)
    x_lb[-1, 0] = 0.3
    res = OptimalControl(pr, x_lb=x_lb).solve()
    assert res.status == "infeasible"
    # a reachable terminal bound is feasible, respected, and active (the cost pulls to 0.3)
    x_ub = np.full((pr.steps + 1, 2), np.inf)
    x_ub[-1, 0] = 0.2
    res = OptimalControl(pr, x_ub=x_ub).solve()
    assert res.status == "optimal"
    assert 0.2 - 1e-7 < res.x[-1, 0] <= 0.2


# --------------------------------------------------------------------------- derivatives

def _fd_jac(fun, z, h=1e-6):
    cols = []
    for i in range(z.size):
        e = np.zeros(z.size)
        e[i] = h
        cols.append((fun(z + e) - fun(z - e)) / (2 * h))
    return np.column_stack(cols)


def _fd_hess(fun, z, h=1e-4):
    n = z.size
    H = np.zeros((n, n))
    E = np.eye(n) * h
    for i in range(n):
        for j in range(n):
            H[i, j] = (fun(z + E[i] + E[j]) - fun(z + E[i] - E[j]) - fun(z - E[i] + E[j])
                       + fun(z - E[i] - E[j])) / (4 * h * h)
    return H


def test_tvlqr_data_match_finite_differences():
    pr = pendulum_problem()
    res = OptimalControl(pr).solve()
    assert res.status == "optimal"
    lq = trajectory_lq(pr, res.x, res.u)
    p, dt, n_x = pr.p, pr.dt, 2
    F = lambda xx, uu: np.array(pr.F(xx, uu, p), float).ravel()  # noqa: E731
    c = pr.cost
    for k in (0, 17, pr.steps - 1):
        x, u, t = res.x[k], res.u[k], pr.times[k]
        np.testing.assert_allclose(lq.A[k], _fd_jac(lambda z: F(z, u), x), rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(lq.B[k], _fd_jac(lambda z: F(x, z), u), rtol=1e-6, atol=1e-8)

        def stage(z):
            xx, uu = z[:n_x], z[n_x:]
            return dt * (float(c.q(t, xx, p)) + 0.5 * uu @ np.array(c.R(xx, p), float) @ uu)
        H = _fd_hess(stage, np.concatenate([x, u]))
        np.testing.assert_allclose(lq.Q[k], H[:n_x, :n_x], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(lq.S[k], H[n_x:, :n_x], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(lq.R[k], H[n_x:, n_x:], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(lq.R[k], dt * np.array(c.R(x, p), float), rtol=1e-12)
    HN = _fd_hess(lambda z: float(c.terminal(z, p)), res.x[-1])
    np.testing.assert_allclose(lq.QN, HN, rtol=1e-5, atol=1e-7)


def test_nonlinear_feedback_reproduces_optimum_and_objective_is_cost():
    pr = pendulum_problem(bound=2.0)
    res = OptimalControl(pr).solve()
    assert res.status == "optimal"
    assert res.objective == pytest.approx(res.cost.total, rel=1e-12)
    fb = optimal_feedback(pr, res)
    ro = hocp.simulate(pr, fb)
    np.testing.assert_allclose(ro.x[0], res.x, atol=1e-6)
    # expand=False (MX graph) and the one-shot form give the same optimum
    res2 = solve_optimal(pr, expand=False)
    assert res2.cost.total == pytest.approx(res.cost.total, rel=1e-9)


# --------------------------------------------------------------------------- warm start

def test_warm_start_from_hierarchical_rollout():
    pr = point_mass_problem(0.7)
    oc = OptimalControl(pr)
    cold = oc.solve()
    ro = hocp.simulate(pr, hierarchical(pr))
    assert ro.cost_total[0] > 10 * cold.cost.total  # a genuinely different starting point
    warm = oc.solve(ro)
    assert warm.status == "optimal"
    assert warm.cost.total == pytest.approx(cold.cost.total, rel=1e-7)
    # a start at (near) the optimum itself needs no more iterations than the zero start
    again = oc.solve((cold.x, cold.u))
    assert again.iterations <= cold.iterations
    assert again.cost.total == pytest.approx(cold.cost.total, rel=1e-7)


def test_warm_start_from_noisy_rollout_saves_iterations():
    pr = pendulum_problem()
    oc = OptimalControl(pr)
    cold = oc.solve()
    ro = hocp.simulate(pr, optimal_feedback(pr, cold), sigma=0.3, rng=np.random.default_rng(1))
    assert np.abs(ro.x[0] - cold.x).max() > 1e-2  # noise moved the rollout off the optimum
    warm = oc.solve(ro)
    assert warm.status == "optimal" and warm.iterations < cold.iterations
    assert warm.cost.total == pytest.approx(cold.cost.total, rel=1e-9)


def test_initial_guess_forms():
    pr = point_mass_problem(None, steps=10)
    oc = OptimalControl(pr)
    x, u = oc.initial_guess("zero")
    np.testing.assert_array_equal(x, np.tile(pr.x0, (11, 1)))
    np.testing.assert_array_equal(u, np.zeros((10, 1)))
    with pytest.raises(DimensionError, match=r"expected x \(11, 2\)"):
        oc.solve((np.zeros((10, 2)), np.zeros((10, 1))))
    with pytest.raises(DimensionError, match="non-finite"):
        oc.solve((np.full((11, 2), np.nan), np.zeros((10, 1))))
    with pytest.raises(TypeError, match="init"):
        oc.solve("hot")


# --------------------------------------------------------------------------- API and statuses

def test_unknown_keywords_and_bad_options():
    pr = point_mass_problem(None, steps=5)
    with pytest.raises(TypeError, match="tolerance"):
        OptimalControl(pr, tolerance=1e-3)
    with pytest.raises(TypeError, match="ipopt"):
        OptimalControl(pr, ipopt=[("tol", 1e-3)])
    with pytest.raises(SolverError, match="no_such_option"):
        OptimalControl(pr, ipopt={"no_such_option": 1})
    with pytest.raises(DimensionError, match="x_lb > x_ub"):
        OptimalControl(pr, x_lb=[0.0, 1.0], x_ub=[1.0, 0.0])
    with pytest.raises(DimensionError, match="x_ub"):
        OptimalControl(pr, x_ub=[1.0, 2.0, 3.0])


def test_ipopt_options_pass_through():
    pr = pendulum_problem()
    oc = OptimalControl(pr, ipopt={"max_iter": 2, "print_level": 0, "mu_init": 0.5})
    assert oc.options["ipopt.max_iter"] == 2 and oc.options["ipopt.mu_init"] == 0.5
    assert oc.options["print_time"] is False and oc.options["ipopt.tol"] == 1e-10
    res = oc.solve()
    assert res.status == "max-iterations" and res.message == "Maximum_Iterations_Exceeded"
    assert res.iterations == 2 and np.isfinite(res.cost.total)


def test_nan_is_reported_as_error_not_returned_silently():
    S = hocp.symbols(["x"], ["u"])
    pl = hocp.Plant(S, 0 * S["x"], 1.0)
    task = hocp.Task(pl, S["x"])
    # finite at x0 (t = 0), NaN later along the initial guess x = x0: log(x - t) with t > x0
    pr = hocp.Problem(pl, task, hocp.Cost(S, q=ca.log(S["x"] - S.t), R=1.0), dt=0.1, steps=10, x0=[0.5])
    res = OptimalControl(pr).solve()
    assert res.status == "error" and "Invalid_Number_Detected" in res.message
    assert not res.success
    # a model that is not finite at x0 itself is refused when the Problem is declared
    with pytest.raises(ModelError, match=r"cost q: not finite at x0 = \[-1.0\]"):
        hocp.Problem(pl, task, hocp.Cost(S, q=ca.log(S["x"]), R=1.0), dt=0.1, steps=5, x0=[-1.0])
    Sm = hocp.symbols(["p", "v"], ["f"], params={"mass": 0.0})
    plm = hocp.Plant(Sm, ca.vertcat(Sm["v"], 0), ca.vertcat(0, 1 / Sm["mass"]))
    with pytest.raises(ModelError, match=r"task H = dh/dx: not finite"):     # h = sqrt(x) at x = 0
        hocp.Problem(pl, hocp.Task(pl, ca.sqrt(S["x"])), hocp.Cost(S, R=1.0), dt=0.1, steps=5, x0=[0.0])
    with pytest.raises(ModelError, match="plant B: .*mass = 0"):
        hocp.Problem(plm, hocp.Task(plm, Sm["p"]), hocp.Cost(Sm, R=1.0), dt=0.1, steps=5, x0=[0.0, 0.0])


def test_status_map_is_explicit():
    assert IPOPT_STATUS["Solve_Succeeded"] == "optimal"
    assert IPOPT_STATUS["Solved_To_Acceptable_Level"] == "inaccurate"
    assert IPOPT_STATUS["Infeasible_Problem_Detected"] == "infeasible"
    assert IPOPT_STATUS["Restoration_Failed"] == "infeasible"
    assert IPOPT_STATUS["Maximum_Iterations_Exceeded"] == "max-iterations"
    assert set(IPOPT_STATUS.values()) <= {"optimal", "inaccurate", "infeasible", "max-iterations", "error"}


def test_result_summary_signal_and_plot():
    pr = redundant_sum_problem(steps=20)
    res = OptimalControl(pr).solve()
    assert isinstance(res, OptimalResult)
    s = res.summary()
    assert set(s) == {"cost_total", "cost_state", "cost_control", "cost_terminal", "status",
                      "message", "iterations", "solve_time_s"}
    assert s["cost_total"] == pytest.approx(s["cost_state"] + s["cost_control"] + s["cost_terminal"])
    assert s["cost_total"] == pytest.approx(pr.evaluate_cost(res.x, res.u).total, rel=1e-15)
    assert res.state_names == ("x1", "x2") and res.control_names == ("u1", "u2")
    np.testing.assert_array_equal(res.signal("u2"), res.u[:, 1])
    assert res.x.shape == (21, 2) and res.u.shape == (20, 2) and res.t.shape == (21,)
    with pytest.raises(Exception):
        res.status = "optimal"  # frozen
    assert isinstance(res.plot(), matplotlib.figure.Figure)


class _SendsInterrupt(ca.Callback):
    """f(x) = x^2 that delivers SIGINT to this process when IPOPT first evaluates it."""

    def __init__(self):
        ca.Callback.__init__(self)
        self.sent = False
        self.construct("sends_interrupt", {"enable_fd": True})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def eval(self, arg):
        import os
        import signal
        if not self.sent:
            self.sent = True
            os.kill(os.getpid(), signal.SIGINT)
        return [arg[0] ** 2]


def test_casadi_swallows_an_interrupt_and_the_guard_raises_it():
    """CasADi turns Ctrl-C inside IPOPT into a failed status; hocp's guard raises it again."""
    from hocp import _interrupt
    x = ca.MX.sym("x")
    cb = _SendsInterrupt()
    solver = ca.nlpsol("s", "ipopt", {"x": x, "f": cb(x)},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                        "ipopt.hessian_approximation": "limited-memory"})
    try:                       # the premise: without the guard the interrupt is lost
        solver(x0=1.0)
    except KeyboardInterrupt:  # pragma: no cover - a CasADi that no longer swallows it
        pass
    else:                      # CasADi 3.8.2 aborts (NonIpopt_Exception_Thrown); 3.8.1 (which
        # hocp[models] brings with biorbd-casadi) treats it as a failed gradient evaluation and
        # IPOPT recovers (Solve_Succeeded): either way the solve returns and Ctrl-C is lost
        assert solver.stats()["return_status"] in ("NonIpopt_Exception_Thrown", "Solve_Succeeded")
    cb.sent = False
    with pytest.raises(KeyboardInterrupt):
        with _interrupt.guard():
            solver(x0=1.0)
    import signal
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert not _interrupt.requested()          # consumed: the next solve is not interrupted
    with _interrupt.guard():
        solver(x0=1.0)
    assert solver.stats()["success"]


def test_optimal_solve_reraises_an_interrupt_swallowed_by_the_solver():
    import os
    import signal
    import time

    from hocp import _interrupt
    opt = OptimalControl(point_mass_problem(steps=20))
    real = opt.solver

    def swallowing(**kw):      # what CasADi does: the exception never leaves the solve
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        return real(**kw)

    opt.solver = swallowing
    with pytest.raises(KeyboardInterrupt):
        opt.solve()
    assert not _interrupt.requested()
    opt.solver = real
    assert opt.solve().status == "optimal"


# --------------------------------------------------------------------------- stage-wise NLP, fatrop, C

def _reference_nlp_optimum(pr, x_lb=None, x_ub=None):
    """The transcription hocp used before the stage-wise one, written out here as the reference
    twin: w = [vec X; vec U], g = [x_0 - x0; vec(x_{k+1} - F(x_k, u_k))], the same IPOPT options."""
    from hocp.optimal.solvers import ipopt_defaults
    sym, N, dt = pr.plant.sym, pr.steps, pr.dt
    n_x, n_u = sym.n_x, sym.n_u
    X, U = ca.MX.sym("X", n_x, N + 1), ca.MX.sym("U", n_u, N)
    P = ca.repmat(ca.DM(pr.p), 1, N)
    L = ca.Function("l", [sym.t, sym.x, sym.u, sym.p],
                    [dt * pr.cost.q_expr + dt * 0.5 * ca.bilin(pr.cost.R_expr, sym.u, sym.u)]).map(N)
    J = ca.sum2(L(ca.DM(pr.times[:-1].reshape(1, -1)), X[:, :-1], U, P)) + pr.cost.terminal(X[:, N], pr.p)
    g = ca.vertcat(X[:, 0] - pr.x0, ca.vec(X[:, 1:] - pr.F.map(N)(X[:, :-1], U, P)))
    opts = {"expand": True, "print_time": False, **{f"ipopt.{k}": v for k, v in ipopt_defaults(pr).items()}}
    solver = ca.nlpsol("reference", "ipopt", {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": J, "g": g}, opts)
    xl = np.broadcast_to(-np.inf if x_lb is None else np.asarray(x_lb, float), (N + 1, n_x))
    xu = np.broadcast_to(np.inf if x_ub is None else np.asarray(x_ub, float), (N + 1, n_x))
    w0 = np.concatenate([np.tile(pr.x0, N + 1), np.zeros(N * n_u)])
    sol = solver(x0=w0, lbg=0, ubg=0, lbx=np.concatenate([xl.ravel(), np.tile(pr.plant.u_lb, N)]),
                 ubx=np.concatenate([xu.ravel(), np.tile(pr.plant.u_ub, N)]))
    assert solver.stats()["return_status"] == "Solve_Succeeded"
    w = np.array(sol["x"]).ravel()
    return float(sol["f"]), w[:n_x * (N + 1)].reshape(N + 1, n_x), w[n_x * (N + 1):].reshape(N, n_u)


def _reachable_bound():
    pr = point_mass_problem(0.5)
    x_ub = np.full((pr.steps + 1, 2), np.inf)
    x_ub[-1, 0] = 0.2
    return pr, {"x_ub": x_ub}


#: the problems of this file the NLP is checked on (the state bound active at the end)
NLP_CASES = {
    "linear euler": lambda: (linear_problem(), {}),
    "linear rk4": lambda: (linear_problem(integrator="rk4"), {}),
    "point mass": lambda: (point_mass_problem(), {}),
    "point mass |f| <= 0.7": lambda: (point_mass_problem(0.7), {}),
    "pendulum |tau| <= 2": lambda: (pendulum_problem(bound=2.0), {}),
    "redundant sum, decay 1": lambda: (redundant_sum_problem(1.0), {}),
    "point mass, x_N <= 0.2": _reachable_bound,
}


@pytest.mark.parametrize("case", NLP_CASES)
def test_stagewise_nlp_has_the_optimum_of_the_previous_transcription(case):
    pr, kw = NLP_CASES[case]()
    res = OptimalControl(pr, **kw).solve()
    J_ref, x_ref, u_ref = _reference_nlp_optimum(pr, **kw)
    assert res.status == "optimal"
    assert res.cost.total == pytest.approx(J_ref, rel=1e-8)
    assert res.objective == pytest.approx(res.cost.total, rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(res.u, u_ref, atol=1e-6 * max(1.0, np.abs(u_ref).max()))
    np.testing.assert_allclose(res.x, x_ref, atol=1e-7)


def test_stagewise_layout_packs_and_orders_the_constraints_per_stage():
    from hocp.optimal.transcription import StageLayout, transcribe
    pr = pendulum_problem(steps=5)
    lay = StageLayout(5, 2, 1)
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(6, 2)), rng.normal(size=(5, 1))
    w = lay.pack(x, u)
    np.testing.assert_array_equal(w[:3], [*x[0], u[0, 0]])               # x_0, u_0, x_1, ...
    np.testing.assert_array_equal(w[-2:], x[-1])
    x2, u2 = lay.unpack(w)
    np.testing.assert_array_equal(x2, x)
    np.testing.assert_array_equal(u2, u)
    nlp = transcribe(pr)
    par = np.concatenate([pr.p, pr.x0, [1.0]])
    g = np.array(ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"]])(w, par)).ravel()
    F = lambda xx, uu: np.array(pr.F(xx, uu, pr.p)).ravel()  # noqa: E731
    init, gaps = lay.constraint_violations(g)
    np.testing.assert_allclose(g[:2], x[1] - F(x[0], u[0]), atol=1e-14)     # the gap of stage 0 first
    np.testing.assert_allclose(init, x[0] - pr.x0, atol=1e-14)             # then stage 0's x0 row
    np.testing.assert_allclose(gaps, [x[k + 1] - F(x[k], u[k]) for k in range(5)], atol=1e-14)
    f = float(ca.Function("f", [nlp["x"], nlp["p"]], [nlp["f"]])(w, par))
    assert f == pytest.approx(pr.evaluate_cost(x, u).total, rel=1e-14)


@pytest.mark.parametrize("case", NLP_CASES)
def test_fatrop_equals_ipopt(case):
    pr, kw = NLP_CASES[case]()
    a = OptimalControl(pr, **kw).solve()
    b = OptimalControl(pr, solver="fatrop", **kw).solve()
    assert a.status == b.status == "optimal" and b.message == "Fatrop_Converged"
    assert b.cost.total == pytest.approx(a.cost.total, rel=1e-8)
    assert b.objective == pytest.approx(b.cost.total, rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(b.x, a.x, atol=1e-6)
    # fatrop's own bound relaxation is undone: the declared bounds hold as IPOPT's do
    assert np.all(b.u <= pr.plant.u_ub + 1e-12) and np.all(b.u >= pr.plant.u_lb - 1e-12)
    if "x_ub" in kw:
        assert b.x[-1, 0] <= 0.2 + 1e-12
    assert b.constraint_violation < 1e-9


def test_fatrop_statuses_options_and_guards():
    from hocp.optimal import FATROP_STATUS
    assert FATROP_STATUS[0] == "optimal" and set(FATROP_STATUS.values()) <= {"optimal", "error"}
    pr = point_mass_problem(0.5)
    res = OptimalControl(pr, solver="fatrop", x_lb=[0.1, -10.0], x_ub=[1.0, 10.0]).solve()
    assert res.status == "infeasible" and "infeasible point" in res.message and res.constraint_violation > 1e-3
    res = OptimalControl(pendulum_problem(), solver="fatrop", fatrop={"max_iter": 2}).solve()
    assert res.status == "max-iterations" and np.isfinite(res.cost.total)
    # a start where the gradient is infinite: refused before fatrop runs (it would not stop)
    S = hocp.symbols(["x"], ["u"])
    pl = hocp.Plant(S, 0 * S["x"], 1.0)
    nan_pr = hocp.Problem(pl, hocp.Task(pl, S["x"]), hocp.Cost(S, q=ca.log(S["x"] - S.t), R=1.0),
                          dt=0.1, steps=10, x0=[0.5])
    res = OptimalControl(nan_pr, solver="fatrop").solve()
    assert res.status == "error" and "not finite at the initial guess" in res.message
    with pytest.raises(SolverError, match="no_such_option"):
        OptimalControl(pr, solver="fatrop", fatrop={"no_such_option": 1})
    with pytest.raises(TypeError, match="solver='fatrop'"):
        OptimalControl(pr, solver="fatrop", ipopt={"tol": 1e-6})
    with pytest.raises(ValueError, match="ipopt, fatrop"):
        OptimalControl(pr, solver="snopt")
    ocp = OptimalControl(pr, solver="fatrop")
    assert ocp.solver_name == "fatrop" and ocp.options["fatrop"]["tol"] == 1e-10
    assert ocp._obj_scale == pytest.approx(1 / pr.dt)            # as IPOPT's obj_scaling_factor, hocp's key
    scaled = OptimalControl(pr, solver="fatrop", fatrop={"obj_scaling_factor": 10.0})
    assert scaled._obj_scale == 10.0 and "obj_scaling_factor" not in scaled.options["fatrop"]
    assert scaled.solve().cost.total == pytest.approx(ocp.solve().cost.total, rel=1e-8)
    with pytest.raises(ValueError, match="obj_scaling_factor"):
        OptimalControl(pr, solver="fatrop", fatrop={"obj_scaling_factor": -1.0})
    # bind shares the solver: another target, nothing rebuilt
    other = ocp.bind(pr.with_params(target=0.2))
    assert other.solver is ocp.solver
    r = other.solve()
    ref = OptimalControl(pr.with_params(target=0.2)).solve()
    assert r.status == "optimal" and r.cost.total == pytest.approx(ref.cost.total, rel=1e-8)


def test_fatrop_rejecting_the_structure_falls_back_to_ipopt(monkeypatch):
    from hocp.optimal import nlp, solvers
    real = solvers.build_solver

    def rejecting(nlp_, solver, options, **kw):
        if solver == "fatrop":
            raise SolverError("Fatrop: specified structure of A does not correspond to what the interface can handle")
        return real(nlp_, solver, options, **kw)

    monkeypatch.setattr(nlp, "build_solver", rejecting)
    pr = point_mass_problem(0.7)
    with pytest.warns(UserWarning, match="structure detection rejected"):
        ocp = OptimalControl(pr, solver="fatrop")
    assert ocp.solver_name == "ipopt" and "ipopt.tol" in ocp.options
    res = ocp.solve()
    assert res.message == "Solve_Succeeded"
    assert res.cost.total == pytest.approx(OptimalControl(pr).solve().cost.total, rel=1e-12)


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_compiled_nlp_equals_the_vm_and_is_built_once(solver, tmp_path, monkeypatch):
    from hocp import _codegen
    monkeypatch.setenv("HOCP_CACHE_DIR", str(tmp_path))
    pr = point_mass_problem(0.7, steps=30)
    vm = OptimalControl(pr, solver=solver)
    if _codegen.compiler() is not None:
        c = OptimalControl(pr, solver=solver, codegen=True)
        libs = sorted(tmp_path.glob("nlp_*.so"))
        assert len(libs) == 1 and "external" in c.solver.oracle().class_name().lower()
        for init, r_scale in ((None, 1.0), (None, 10.0), ((vm.solve().x, vm.solve().u), 1.0)):
            a, b = vm.solve(init, r_scale=r_scale), c.solve(init, r_scale=r_scale)
            assert a.status == b.status == "optimal" and a.iterations == b.iterations
            assert b.cost.total == pytest.approx(a.cost.total, rel=1e-12)
            np.testing.assert_allclose(b.u, a.u, atol=1e-12)
        # another target and another x0 are parameters: the library is found, nothing compiled
        again = OptimalControl(pr.with_params(target=0.1), solver=solver, codegen=True)
        assert sorted(tmp_path.glob("nlp_*.so")) == libs
        ref = OptimalControl(pr.with_params(target=0.1), solver=solver).solve()
        assert again.solve().cost.total == pytest.approx(ref.cost.total, rel=1e-12)
    monkeypatch.setattr(_codegen, "compiler", lambda: None)
    with pytest.warns(UserWarning, match="no C compiler"):
        fallback = OptimalControl(pr, solver=solver, codegen=True)
    assert fallback.solve().cost.total == pytest.approx(vm.solve().cost.total, rel=1e-14)


def test_spec_solver_key():
    from hocp.errors import SpecError
    from hocp.spec.loader import build_study
    doc = {"plant": {"builtin": "point_mass"}, "task": {"h": {"pos": "p"}}, "horizon": {"steps": 10, "dt": 0.1},
           "x0": [0, 0], "controllers": [{"type": "optimal", "solver": "fatrop"}]}
    assert build_study(doc).controllers[0].options["solver"] == "fatrop"
    for bad in ("snopt", 3, None, ["ipopt"]):
        doc["controllers"] = [{"type": "optimal", "solver": bad}]
        with pytest.raises(SpecError, match=r"controllers\[0\]\.solver"):
            build_study(doc)
    doc["controllers"] = [{"type": "optimal", "solver": "fatrop", "ipopt": {"tol": 1e-6}}]
    with pytest.raises(SpecError, match=r"controllers\[0\]\.ipopt"):
        build_study(doc)


def test_spec_solver_reaches_the_nlp(tmp_path):
    from hocp.runner import run_study
    from hocp.spec.loader import build_study
    doc = {"plant": {"builtin": "point_mass"}, "task": {"h": {"pos": "p"}}, "horizon": {"steps": 10, "dt": 0.1},
           "x0": [0, 0], "cost": {"terminal": "(pos - 0.3)**2", "R": 0.01},
           "controllers": [{"type": "optimal", "solver": "fatrop", "starts": "none"}]}
    res = run_study(build_study(doc))
    assert "Fatrop" in res.summary["controllers"]["optimal"]["message"]
