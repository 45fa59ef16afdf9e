"""Low-level controller u(v, x) (Section 3.1): each form against an independent reference."""
import casadi as ca
import numpy as np
import pytest

import hocp
from hocp.lowlevel import kkt_residuals, penalty_solve, potential_solve, weighted_pinv_solve
from conftest import nonlinear_plant, point_mass_problem


def make_problem(bounded=False, g=None, lb=None, ub=None, seed=1):
    pl, task, cost = nonlinear_plant(bounded=bounded, seed=seed)
    if lb is not None:
        pl = hocp.Plant(pl.sym, pl.a_expr, pl.B_expr, u_lb=lb, u_ub=ub)
        task = hocp.Task(pl, task.h_expr, g=g)
        cost = hocp.Cost(pl.sym, task=task, terminal_y=ca.sumsqr(task.y), R=cost.R_expr)
    elif g is not None:
        task = hocp.Task(pl, task.h_expr, g=g(pl.sym.x))
        cost = hocp.Cost(pl.sym, task=task, terminal_y=ca.sumsqr(task.y), R=cost.R_expr)
    x0 = np.random.default_rng(seed).uniform(-0.5, 0.5, pl.n_x)
    return hocp.Problem(pl, task, cost, dt=0.01, steps=50, x0=x0)


def kkt_direct(X, c, W, d):
    n_y, n_u = X.shape
    K = np.block([[W, X.T], [X, np.zeros((n_y, n_y))]])
    return np.linalg.solve(K, np.concatenate([-d, c]))[:n_u]


def test_explicit_equals_closed_form_and_qp_without_active_bounds(rng):
    """Eq. 11 vs (i) W^-1 X^T (X W^-1 X^T)^-1 c computed densely, (ii) Clarabel's QP with
    bounds that are not active: equal to 1e-7."""
    wide = [-1e3] * 6, [1e3] * 6
    prob_e = make_problem()
    prob_q = make_problem(lb=wide[0], ub=wide[1])
    model_e = hocp.HighLevelModel.integrator(prob_e.task)
    model_q = hocp.HighLevelModel.integrator(prob_q.task)
    ll_e = hocp.LowLevelController(prob_e, model_e, form="explicit")
    ll_q = hocp.LowLevelController(prob_q, model_q, form="qp")
    for _ in range(20):
        x = rng.uniform(-1, 1, 10)
        v = rng.standard_normal(2)
        se, sq = ll_e.step(v, x), ll_q.step(v, x)
        X, c, W, _, _, _ = ll_e.evaluate(v, x)
        Wi = np.linalg.inv(W)
        ref = Wi @ X.T @ np.linalg.inv(X @ Wi @ X.T) @ c
        np.testing.assert_allclose(se.u, ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(sq.u, se.u, atol=1e-7 * max(1, np.abs(se.u).max()))
        assert se.form == "explicit" and sq.form == "qp" and sq.status == "optimal"
        assert not sq.active_lower.any() and not sq.active_upper.any()
        assert se.residual < 1e-10 and sq.residual < 1e-7


def test_potential_form_equals_direct_kkt(rng):
    """Eq. 13-14 ([X; N^T W] u = [c; -N^T d]) equals the KKT solve of
    min 1/2 u^T W u + d^T u s.t. X u = c, and the step uses d = B^T grad g."""
    for _ in range(10):
        X = rng.standard_normal((2, 6))
        c = rng.standard_normal(2)
        Q = rng.standard_normal((6, 6))
        W = Q @ Q.T + np.eye(6)
        d = rng.standard_normal(6)
        np.testing.assert_allclose(potential_solve(X, c, W, d), kkt_direct(X, c, W, d), atol=1e-10)
    prob = make_problem(g=lambda x: ca.sumsqr(x[2:]) + x[0] * x[1])
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task), form="potential")
    x, v = rng.uniform(-1, 1, 10), rng.standard_normal(2)
    X, c, W, d, _, _ = ll.evaluate(v, x)
    grad = np.array(ca.Function("g", [prob.plant.sym.x], [ca.gradient(prob.task.g_expr, prob.plant.sym.x)])(x)).ravel()
    np.testing.assert_allclose(d, np.array(prob.plant.B(x, prob.p)).T @ grad, atol=1e-12)
    step = ll.step(v, x)
    np.testing.assert_allclose(step.u, kkt_direct(X, c, W, d), atol=1e-10)
    assert step.residual < 1e-10
    # the potential changes u only in the null space of X
    u0 = weighted_pinv_solve(X, c, W)
    np.testing.assert_allclose(X @ (step.u - u0), 0, atol=1e-10)


def test_penalty_form_approaches_constrained_solution(rng):
    X = rng.standard_normal((2, 6))
    c = rng.standard_normal(2)
    W = np.diag(rng.uniform(0.5, 2, 6))
    d = np.zeros(6)
    exact = weighted_pinv_solve(X, c, W)
    inf = np.full(6, np.inf)
    errs = [np.abs(penalty_solve(X, c, W, d, -inf, inf, lam, 0.0)[0] - exact).max()
            for lam in (1e0, 1e2, 1e4, 1e6, 1e8)]
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 1e-7
    np.testing.assert_allclose(errs[2] / errs[3], 100, rtol=0.05)     # error ~ 1 / lambda1


def test_every_qp_step_satisfies_kkt(rng):
    """Bounded QP (eq. 7) along random states and commands, many with active bounds."""
    prob = make_problem(bounded=True)
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task), form="qp")
    n_active = 0
    for _ in range(60):
        x = rng.uniform(-1, 1, 10)
        X, c0, W, d, _, _ = ll.evaluate(np.zeros(2), x)
        # command a change of y that a control inside [0, 1] can produce
        u_feas = rng.uniform(0, 1, 6)
        v = X @ u_feas - c0       # integrator model: c = v - H a, so X u_feas = c
        s = ll.step(v, x)
        if s.fallback:
            continue
        X, c, W, d, _, _ = ll.evaluate(v, x)
        r = kkt_residuals(X, c, W, d, ll.lb, ll.ub, s.u, s.duals)
        scale = 1 + np.abs(s.duals).max()
        assert r["stationarity"] < 1e-6 * scale, r
        assert r["primal_eq"] < 1e-6 and r["primal_bounds"] < 1e-8, r
        assert r["dual_sign"] < 1e-8 and r["complementarity"] < 1e-6 * scale, r
        n_active += int(s.active_lower.any() or s.active_upper.any())
        assert np.all(s.u >= 0) and np.all(s.u <= 1)
    assert n_active >= 20          # the test exercised active bounds
    assert ll._qp.rebuilds == 1     # warm path: the solver was built once and updated


def test_infeasible_qp_falls_back_to_penalty(rng):
    prob = make_problem(bounded=True)
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task), form="qp")
    x = rng.uniform(-1, 1, 10)
    s = ll.step(np.array([1e4, -1e4]), x)       # far beyond what u in [0, 1] can produce
    assert s.form == "penalty" and s.fallback.startswith("qp ") and s.status == "infeasible"
    assert np.isfinite(s.u).all() and np.all(s.u >= 0) and np.all(s.u <= 1)
    # the penalty solution is the bounded least-squares compromise: no feasible u does better
    X, c, W, d, _, _ = ll.evaluate(np.array([1e4, -1e4]), x)
    best = np.linalg.norm(X @ s.u - c)
    for _ in range(200):
        assert np.linalg.norm(X @ rng.uniform(0, 1, 6) - c) >= best - 1e-6


def test_rank_deficient_explicit_falls_back_and_never_nan():
    """Point mass with predictive='never': H B = 0, eq. 11 does not exist."""
    prob = point_mass_problem()
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task), predictive="never")
    s = ll.step([1.0], np.array([0.0, 0.0]))
    assert s.fallback == "inconsistent rank-deficient X" and s.form == "penalty" and s.rank == 0
    assert np.isfinite(s.u).all()
    # with predictive (auto) the same command is realised exactly: H B~ u = v - H a~
    ll2 = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task))
    s2 = ll2.step([1.0], np.array([0.0, 0.0]))
    assert s2.fallback is None and s2.rank == 1
    np.testing.assert_allclose(s2.u, [1.0 / (prob.dt / 2)])


def test_implicit_variant_eq37(rng):
    prob = make_problem()
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(prob.task))
    x, v = rng.uniform(-1, 1, 10), rng.standard_normal(2)
    X, c, W, _, _, _ = ll.evaluate(v, x)
    np.testing.assert_allclose(c, v)            # G = I, no f - H a term
    np.testing.assert_allclose(ll.step(v, x).u, np.linalg.solve(W, X.T) @ np.linalg.solve(X @ np.linalg.solve(W, X.T), v), atol=1e-10)


def test_bad_inputs_are_clear_errors():
    prob = point_mass_problem()
    model = hocp.HighLevelModel.integrator(prob.task)
    with pytest.raises(ValueError, match="form"):
        hocp.LowLevelController(prob, model, form="magic")
    with pytest.raises(hocp.DimensionError, match="potential"):
        hocp.LowLevelController(prob, model, form="potential")
    ll = hocp.LowLevelController(prob, model)
    with pytest.raises(hocp.DimensionError, match="v must have 1"):
        ll.step([1.0, 2.0], prob.x0)
    with pytest.raises(TypeError, match="clarabel"):
        hocp.LowLevelController(prob, model, clarabel={"max_iter": 5})


def test_consistent_rank_deficient_constraint_is_solved_exactly():
    """y = [p; pd] on the point mass with f = [pd; 0], G = [0; 1] (eq. 51-52): H B = [0; 1]
    has rank 1 < 2, the first row 0 u = pd - v is satisfied identically; auto keeps a, B
    (prediction does not raise the rank) and eq. 11 gives u = mass * v exactly."""
    import casadi as ca
    from hocp.plants import make_plant
    pl = make_plant("point_mass", {"mass": 2.0})
    S = pl.sym
    task = hocp.Task(pl, ca.vertcat(S["p"], S["v"]), outputs=["pos", "vel"])
    cost = hocp.Cost(S, task=task, terminal_y=ca.sumsqr(task.y), R=1.0)
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=10, x0=[0.3, -0.2])
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.point_mass(task))
    assert ll.report.rank_HB == 1 and ll.report.rank_HB_tilde == 1 and not ll.report.predictive
    s = ll.step([0.7], np.array([0.3, -0.2]))
    assert s.fallback is None and s.form == "explicit" and s.rank == 1
    np.testing.assert_allclose(s.u, [2.0 * 0.7], rtol=1e-12)


def test_simulation_names_where_a_controller_step_failed():
    """A low-level failure inside simulate says which controller, rollout, step and state size."""
    from hocp.errors import SolverError
    pr = point_mass_problem()

    class Failing:
        label = "failing"

        def reset(self):
            pass

        def step(self, x, k):
            if k == 3:
                raise SolverError("low-level step produced a non-finite control")
            return np.zeros(1), None

    with pytest.raises(SolverError, match=r"simulation of 'failing', rollout 0, step 3 \(t = 0.03, max \|x\| = "):
        hocp.simulate(pr, Failing())


def test_min_singular_ratio_flags_a_task_singularity():
    """simulate reports min sigma_min / sigma_max of X over the steps. 2-link arm, y = hand
    position, H B~ = dt/2 J M^-1: at the stretched pose q2 = 0 it is exactly singular (ratio 0);
    the reference is numpy's SVD of J M^-1 at the states the rollout visited. Exactly zero rows
    (y = [p; pd], eq. 52) are left out: the point mass gives 1."""
    from hocp.plants import make_plant, manipulator_functions
    arm = make_plant("planar_manipulator", {"n": 2})
    task = hocp.Task(arm, ca.vertcat(arm.signals["hand_x"], arm.signals["hand_y"]), outputs=["px", "py"])
    cost = hocp.Cost(arm.sym, task=task, R=1e-3, terminal_y=ca.sumsqr(task.y))
    for q2, expect_zero in ((0.0, True), (1.2, False)):
        pr = hocp.Problem(arm, task, cost, dt=0.01, steps=5, x0=[0.3, q2, 0.0, 0.0])
        ll = hocp.LowLevelController(pr, hocp.HighLevelModel.integrator(task))
        pol = hocp.AffinePolicy(np.zeros((5, 2)), np.zeros((5, 2, 2)), np.zeros((5, 2)))
        ro = hocp.simulate(pr, hocp.HierarchicalController(ll, pol))
        ratio = ro.diagnostics["min_singular_ratio"]
        f = manipulator_functions(2)
        ref = []
        for x in ro.x[0, :-1]:
            b = f.batch(x[None, :2], x[None, 2:])
            s = np.linalg.svd(b["J"][0] @ np.linalg.inv(b["M"][0]), compute_uv=False)
            ref.append(s[-1] / s[0])
        if expect_zero:
            assert ratio < 1e-12
        else:
            assert ratio == pytest.approx(min(ref), rel=1e-6)
    pm = hocp.Problem(*point_mass_pd_parts(), dt=0.01, steps=5, x0=[0.0, 0.0])
    ll = hocp.LowLevelController(pm, hocp.HighLevelModel.point_mass(pm.task), predictive="never")
    ro = hocp.simulate(pm, hocp.design_reduced_lq(ll))
    assert ro.diagnostics["min_singular_ratio"] == 1.0


def point_mass_pd_parts():
    from hocp.plants import make_plant
    pl = make_plant("point_mass", {"mass": 2.0})
    task = hocp.Task(pl, ca.vertcat(pl.sym["p"], pl.sym["v"]), outputs=["pos", "vel"])
    return pl, task, hocp.Cost(pl.sym, task=task, R=0.01, terminal_y=ca.sumsqr(task.y - ca.DM([1.0, 0.0])))
