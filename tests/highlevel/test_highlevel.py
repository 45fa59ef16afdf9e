"""The high level (Sections 3.3-3.4): fitted models, condition 35/36, QP sensitivity, trajectory
optimisation of v, each against an independent reference."""
from pathlib import Path

import casadi as ca
import control
import numpy as np
import pytest
import scipy.linalg

import hocp
from hocp.highlevel.fitting import fit_highlevel, iterate_fit, passive_compatibility
from hocp.highlevel.trajopt import HighLevelTrajOpt, design_trajopt, solve_trajopt
from hocp.highlevel import closedloop
from hocp.optimal import OptimalControl
from hocp.plants import make_plant
from hocp.lowlevel.sensitivity import LowLevelSensitivity
from conftest import nonlinear_plant, point_mass_problem, random_linear_plant

ROOT = Path(__file__).resolve().parents[2]

TIGHT_QP = {"tol_gap_abs": 1e-13, "tol_gap_rel": 1e-13, "tol_feas": 1e-13, "tol_ktratio": 1e-10}


def compatible_linear(seed=3, steps=60, dt=0.01, q_y=None, terminal_y=None):
    """x' = A x + B u, y = H x with H A = M H (condition 36 holds exactly, Section 3.3)."""
    rng = np.random.default_rng(seed)
    n_x, n_u, n_y = 6, 4, 2
    H = rng.standard_normal((n_y, n_x))
    M = 0.8 * rng.standard_normal((n_y, n_y))
    Hp = np.linalg.pinv(H)
    A = Hp @ M @ H + (np.eye(n_x) - Hp @ H) @ (0.5 * rng.standard_normal((n_x, n_x)))
    B = rng.standard_normal((n_x, n_u))
    S = hocp.symbols([f"x{i}" for i in range(n_x)], [f"u{i}" for i in range(n_u)])
    pl = hocp.Plant(S, ca.mtimes(ca.DM(A), S.x), ca.DM(B))
    task = hocp.Task(pl, ca.mtimes(ca.DM(H), S.x), outputs=["ya", "yb"])
    target = ca.DM([1.0, -0.5])
    ty = 10 * ca.sumsqr(task.y - target) if terminal_y is None else terminal_y(task.y)
    cost = hocp.Cost(S, task=task, q_y=None if q_y is None else q_y(task.y), terminal_y=ty,
                     R=np.diag(rng.uniform(0.5, 2.0, n_u)))
    prob = hocp.Problem(pl, task, cost, dt=dt, steps=steps, x0=rng.uniform(-1, 1, n_x))
    return prob, dict(A=A, B=B, H=H, M=M)


def excitation_rollouts(prob, rng, n=3):
    """Noise-free rollouts of a two-level controller driven by random v (integrator model)."""
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task))
    N, n_y = prob.steps, prob.task.n_y
    xs, us = [], []
    for _ in range(n):
        pol = hocp.AffinePolicy(rng.standard_normal((N, n_y)), np.zeros((N, n_y, n_y)), np.zeros((N, n_y)))
        ro = hocp.simulate(prob, hocp.HierarchicalController(ll, pol))
        xs.append(ro.x[0])
        us.append(ro.u[0])
    return np.array(xs), np.array(us)


def test_exact_condition35_fit_recovers_f_G_and_implicit_equals_explicit(rng):
    """H A = M H: eq. 32-34 hold exactly, so the fit recovers F = M, f0 = 0, G = P^-1 (v~ =
    P H B u) and R_v = G^T (X R^-1 X^T)^-1 G with variance explained 1 (1e-8); the explicit
    reduced LQ (eq. 59) and the implicit method (eq. 37, trajopt) give the same trajectory."""
    prob, m = compatible_linear()
    P = np.array([[2.0, 0.5], [-0.3, 1.5]])
    sym = prob.plant.sym
    v_tilde = ca.mtimes(ca.DM(P @ m["H"] @ m["B"]), sym.u)
    x, u = excitation_rollouts(prob, rng)
    model, rep = fit_highlevel(prob, x, u, v_tilde)
    assert model.name == "fitted" and model.linear and not model.implicit
    np.testing.assert_allclose(rep.variance_explained, 1.0, atol=1e-8)
    assert abs(rep.variance_explained_cost - 1.0) < 1e-8 and rep.identifiable
    np.testing.assert_allclose(rep.F, m["M"], atol=1e-8)
    np.testing.assert_allclose(rep.f0, 0.0, atol=1e-8)
    G = np.linalg.inv(P)
    np.testing.assert_allclose(rep.G, G, atol=1e-8)
    X, R = m["H"] @ m["B"], np.array(prob.cost.R(prob.x0, prob.p))
    np.testing.assert_allclose(rep.R_v, G.T @ np.linalg.inv(X @ np.linalg.solve(R, X.T)) @ G, rtol=1e-8)
    assert passive_compatibility(prob)["holds"]
    _, sep = fit_highlevel(prob, x, u, v_tilde, method="separate")      # eq. 32 and 33 one by one
    for key in ("F", "f0", "G", "R_v"):
        np.testing.assert_allclose(getattr(sep, key), getattr(rep, key), atol=1e-8)

    explicit = hocp.design_reduced_lq(hocp.LowLevelController(prob, model), R_v=rep.R_v)
    implicit = design_trajopt(hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(prob.task)))
    assert implicit.trajopt.status == "optimal"
    traj_explicit = design_trajopt(hocp.LowLevelController(prob, model))
    ro = [hocp.simulate(prob, c) for c in (explicit, implicit, traj_explicit)]
    for r in ro[1:]:
        np.testing.assert_allclose(r.x, ro[0].x, atol=1e-8)
        np.testing.assert_allclose(r.u, ro[0].u, atol=1e-7)


def test_reduced_lq_matches_discrete_riccati():
    """design_reduced_lq vs (i) scipy's DARE and python-control's dlqr with the terminal cost
    set to the stationary P (every finite-horizon gain is then the stationary one), and (ii) an
    independently written affine recursion on z = [y; 1] for a target y* != 0."""
    prob0, m = compatible_linear()
    dt, G, R_v = prob0.dt, np.array([[1.0, 0.3], [0.0, 2.0]]), np.array([[0.5, 0.1], [0.1, 0.8]])
    Q = np.diag([3.0, 1.0])
    Ad, Bd, Qd, Rd = np.eye(2) + dt * m["M"], dt * G, dt * Q, dt * R_v
    Pinf = scipy.linalg.solve_discrete_are(Ad, Bd, Qd, Rd)
    K_inf = np.linalg.solve(Rd + Bd.T @ Pinf @ Bd, Bd.T @ Pinf @ Ad)
    K_ctrl, _, _ = control.dlqr(Ad, Bd, Qd, Rd)
    np.testing.assert_allclose(K_ctrl, K_inf, rtol=1e-8)
    prob, _ = compatible_linear(q_y=lambda y: 0.5 * ca.bilin(ca.DM(Q), y, y),
                                terminal_y=lambda y: 0.5 * ca.bilin(ca.DM(Pinf), y, y))
    model = hocp.HighLevelModel(prob.task, ca.mtimes(ca.DM(m["M"]), prob.task.y), ca.DM(G))
    pol = hocp.design_reduced_lq(hocp.LowLevelController(prob, model), R_v=R_v).policy
    np.testing.assert_allclose(pol.K, np.broadcast_to(K_inf, pol.K.shape), rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(pol.v_bar, 0.0, atol=1e-12)
    # (ii) target t, running 1/2 (y-t)^T Q (y-t), terminal 5 |y - t|^2, N = 40
    t, N = np.array([0.7, -0.2]), 40
    prob, _ = compatible_linear(steps=N, q_y=lambda y: 0.5 * ca.bilin(ca.DM(Q), y - ca.DM(t), y - ca.DM(t)),
                                terminal_y=lambda y: 5 * ca.sumsqr(y - ca.DM(t)))
    model = hocp.HighLevelModel(prob.task, ca.mtimes(ca.DM(m["M"]), prob.task.y), ca.DM(G))
    pol = hocp.design_reduced_lq(hocp.LowLevelController(prob, model), R_v=R_v).policy
    Az = np.block([[Ad, np.zeros((2, 1))], [np.zeros((1, 2)), np.ones((1, 1))]])
    Bz = np.vstack([Bd, np.zeros((1, 2))])
    quad = lambda W: np.block([[W, -(W @ t)[:, None]], [-(W @ t)[None], np.array([[t @ W @ t]])]])  # noqa: E731
    Pz = quad(10 * np.eye(2))
    for k in range(N - 1, -1, -1):
        L = np.linalg.solve(Rd + Bz.T @ Pz @ Bz, Bz.T @ Pz @ Az)         # v_k = -L z_k
        Pz = quad(Qd) + Az.T @ Pz @ (Az - Bz @ L)
        np.testing.assert_allclose(pol.K[k], L[:, :2], rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(pol.v_bar[k], -L[:, 2], rtol=1e-8, atol=1e-10)


def point_mass_pd(mass=2.0, steps=100):
    pl = make_plant("point_mass", {"mass": mass}, extra_params={"target": 1.0})
    S = pl.sym
    task = hocp.Task(pl, ca.vertcat(S["p"], S["v"]), outputs=["pos", "vel"])
    cost = hocp.Cost(S, task=task, R=0.01,
                     terminal_y=100 * (task.y[0] - S["target"]) ** 2 + 10 * task.y[1] ** 2)
    return hocp.Problem(pl, task, cost, dt=0.01, steps=steps, x0=[0.0, 0.0])


def test_point_mass_hierarchy_equals_optimum():
    """No redundancy, y = [p; pd] (eq. 51-52): the reduced LQ and trajopt hierarchies and the
    full NLP optimum (IPOPT, hocp.optimal) coincide to solver tolerance; the trajopt y-gains
    equal the reduced LQ gains (H = I, so K_y = K_x)."""
    prob = point_mass_pd()
    opt = OptimalControl(prob).solve()
    assert opt.status == "optimal"
    red = hocp.design_reduced_lq(hocp.LowLevelController(prob, hocp.HighLevelModel.point_mass(prob.task)))
    implicit = hocp.HighLevelModel.implicit_model(prob.task, G=ca.DM([[0.0], [1.0]]))
    trj = design_trajopt(hocp.LowLevelController(prob, implicit))
    assert trj.trajopt.status == "optimal" and trj.trajopt.iterations <= 2
    for ctrl in (red, trj):
        ro = hocp.simulate(prob, ctrl)
        np.testing.assert_allclose(ro.u[0], opt.u, atol=1e-6 * np.abs(opt.u).max())
        np.testing.assert_allclose(ro.x[0], opt.x, atol=1e-8)
        assert abs(ro.cost_total[0] - opt.cost.total) < 1e-8 * opt.cost.total
    np.testing.assert_allclose(trj.policy.K, red.policy.K, rtol=1e-6, atol=1e-8)


def central_fd(ll, v, x, h=1e-6):
    dv = np.column_stack([(ll.step(v + h * e, x).u - ll.step(v - h * e, x).u) / (2 * h) for e in np.eye(v.size)])
    dx = np.column_stack([(ll.step(v, x + h * e).u - ll.step(v, x - h * e).u) / (2 * h) for e in np.eye(x.size)])
    return dv, dx


def test_qp_sensitivity_matches_finite_differences(rng):
    """du/dv, du/dx from the KKT system on the active set vs central differences: explicit
    form (no bounds), QP with bounds that are not active, QP with active bounds ([0, 1],
    conftest bounded=True), where the active rows of du are exactly zero."""
    pl, task, cost = nonlinear_plant()
    wide = hocp.Plant(pl.sym, pl.a_expr, pl.B_expr, u_lb=-1e3, u_ub=1e3)
    wtask = hocp.Task(wide, task.h_expr)
    wcost = hocp.Cost(wide.sym, task=wtask, terminal_y=ca.sumsqr(wtask.y), R=cost.R_expr)
    cases = [("explicit", (pl, task, cost), None, False), ("qp", (wide, wtask, wcost), TIGHT_QP, False),
             ("qp", nonlinear_plant(bounded=True), TIGHT_QP, True)]
    n_active = 0
    for form, (p_, t_, c_), settings, may_be_active in cases:
        prob = hocp.Problem(p_, t_, c_, dt=0.01, steps=10, x0=np.full(10, 0.1))
        ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(t_), form=form, clarabel=settings)
        sens = LowLevelSensitivity(ll)
        for _ in range(6):
            x = rng.uniform(-1, 1, 10)
            X, c0, *_ = ll.evaluate(np.zeros(2), x)
            v = X @ rng.uniform(0.1, 0.9, 6) - c0          # realisable with u in [0, 1]
            s = sens(v, x)
            assert s.step.status == "optimal" and not s.approximate
            dv, dx = central_fd(ll, v, x)
            scale = 1 + np.abs(dx).max()
            np.testing.assert_allclose(s.du_dv, dv, atol=1e-6 * scale)
            np.testing.assert_allclose(s.du_dx, dx, atol=1e-6 * scale)
            assert np.all(s.du_dv[s.active] == 0) and np.all(s.du_dx[s.active] == 0)
            n_active += int(s.active.any())
            assert may_be_active or not s.active.any()
            if form == "qp":     # lam is Clarabel's equality dual (same sign convention)
                np.testing.assert_allclose(s.multipliers, s.step.duals[:2], atol=1e-6 * (1 + np.abs(s.step.duals).max()))
    assert n_active >= 4


def test_sensitivity_analytic_predictive_point_mass():
    """y = p on the point mass (Section 3.2): u = (v - v_state) / (H B~), H B~ = dt / 2 / mass."""
    prob = point_mass_problem()
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task))
    s = LowLevelSensitivity(ll)([0.3], np.array([0.2, -0.1]))
    np.testing.assert_allclose(s.du_dv, [[2 / prob.dt]], rtol=1e-10)
    np.testing.assert_allclose(s.du_dx, [[0.0, -2 / prob.dt]], rtol=1e-10, atol=1e-10)


def augmented_lq_reference(prob, C, A, B):
    """Independent LQ optimum of the implicit augmented plant u = X_R^+ v (eq. 37):
    x+ = (I + dt A) x + dt B Mv v, cost x_N^T C^T C x_N + dt sum 1/2 v^T Mv^T R Mv v."""
    dt, N = prob.dt, prob.steps
    R = np.array(prob.cost.R(prob.x0, prob.p))
    X = C @ B
    Mv = np.linalg.solve(R, X.T) @ np.linalg.inv(X @ np.linalg.solve(R, X.T))
    Ad, Bd, Rd = np.eye(A.shape[0]) + dt * A, dt * B @ Mv, dt * Mv.T @ R @ Mv
    P, Ls = 2 * C.T @ C, []
    for _ in range(N):
        L = np.linalg.solve(Rd + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        P = Ad.T @ P @ (Ad - Bd @ L)
        Ls.append(L)
    x, vs = prob.x0.copy(), []
    for L in Ls[::-1]:
        vs.append(-L @ x)
        x = Ad @ x + Bd @ vs[-1]
    return np.array(vs), 0.5 * prob.x0 @ P @ prob.x0


def test_trajopt_converges_to_lq_optimum():
    """Linear plant, linear low level: iLQR on v is exact, one step reaches the LQ optimum of
    the augmented plant (reference: a Riccati recursion written here). With the integrator
    model (c = v - H a) the augmented plant is a re-parametrisation: the same x, u optimum."""
    pl, task, cost = random_linear_plant(seed=4)
    prob = hocp.Problem(pl, task, cost, dt=0.02, steps=50, x0=np.linspace(-1, 1, 6))
    sym = pl.sym
    A = np.array(ca.Function("A", [sym.x], [ca.jacobian(pl.a_expr, sym.x)])(prob.x0))
    B, C = np.array(pl.B(prob.x0, prob.p)), np.array(ca.Function("C", [sym.x], [ca.jacobian(task.h_expr, sym.x)])(prob.x0))
    v_ref, J_ref = augmented_lq_reference(prob, C, A, B)
    res = solve_trajopt(hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(task)))
    assert res.status == "optimal" and res.iterations == 1
    np.testing.assert_allclose(res.v, v_ref, atol=1e-8 * np.abs(v_ref).max())
    assert abs(res.cost.total - J_ref) < 1e-10 * J_ref
    res2 = solve_trajopt(hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(task)))
    assert res2.status == "optimal" and res2.iterations == 1
    np.testing.assert_allclose(res2.x, res.x, atol=1e-8)
    assert abs(res2.cost.total - J_ref) < 1e-10 * J_ref


def test_trajopt_decreases_cost_monotonically_through_bounded_qp():
    """Nonlinear plant, muscle-like bounds u in [0, 1], QP low level, implicit method (the
    set-up of Section 5.2): every accepted iLQR step lowers the true cost, and the closed-loop
    replay of the returned policy reproduces the optimised trajectory."""
    pl, task, cost = nonlinear_plant(bounded=True)
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=50, x0=np.full(10, 0.5))
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(task))
    res = HighLevelTrajOpt(ll, max_iter=15).solve()
    J = res.cost_history
    assert res.status in ("optimal", "max-iterations") and res.iterations >= 3
    assert np.all(np.diff(J) < 0) and J[-1] < 0.2 * J[0]
    assert abs(res.cost.total - J[-1]) < 1e-12 * J[0]
    ro = hocp.simulate(prob, hocp.HierarchicalController(ll, res.policy))
    np.testing.assert_allclose(ro.x[0], res.x, atol=1e-6)


def plane_plant(a_of):
    S = hocp.symbols(["x1", "x2"], ["u1"])
    pl = hocp.Plant(S, a_of(S.x), ca.DM([[1.0], [0.5]]))
    task = hocp.Task(pl, S.x[0] ** 2 + S.x[1] ** 2)
    cost = hocp.Cost(S, task=task, terminal_y=task.y[0] ** 2)
    return hocp.Problem(pl, task, cost, dt=0.01, steps=5, x0=[0.5, 0.2])


def test_passive_compatibility_condition_35_36():
    """Eq. 36 on linear h: exact for H A = M H, violated by a random A. Eq. 35 on the
    nonlinear h = |x|^2: a rotation (a tangent to the circles, H a = 0) and the radial field
    a = x (H a = 2 y) satisfy it, a = [x1; 0] (H a = 2 x1^2) does not."""
    prob, _ = compatible_linear()
    rep = passive_compatibility(prob, samples=50)
    assert rep["condition"] == "36" and rep["holds"] and rep["max_violation"] < 1e-10
    assert set(rep) >= {"condition", "h", "samples", "max_violation", "relative_violation", "holds"}
    pl, task, cost = random_linear_plant(seed=2)
    rep = passive_compatibility(hocp.Problem(pl, task, cost, dt=0.01, steps=5, x0=np.zeros(6)), samples=50)
    assert not rep["holds"] and rep["relative_violation"] > 1e-2
    for a_of, holds in ((lambda x: ca.vertcat(-x[1], x[0]), True), (lambda x: x, True),
                        (lambda x: ca.vertcat(x[0], 0), False)):
        rep = passive_compatibility(plane_plant(a_of), samples=50)
        assert rep["condition"] == "35" and rep["h"] == "nonlinear"
        assert rep["holds"] is holds, rep
        assert (rep["relative_violation"] < 1e-12) if holds else (rep["relative_violation"] > 0.1)


def test_fit_eq58_fits_acceleration_rows_and_keeps_kinematic_rows(rng):
    """Eq. 58 on a spring-damper mass with gravity: y = [p; pd], v~ = force; pdd = F [p; pd]
    + f0 + G v~ is fitted, p' = pd is kept from the point-mass model (eq. 51). Exact:
    F = [[0, 1], [-k/m, -b/m]], f0 = [0, -g], G = [0; 1/m], R_v = R (r = 1/2 R f^2)."""
    k, b, m, g, R = 3.0, 0.4, 2.0, 9.81, 0.05
    S = hocp.symbols(["p", "v"], ["f"])
    pl = hocp.Plant(S, ca.vertcat(S["v"], (-k * S["p"] - b * S["v"]) / m - g), ca.vertcat(0, 1 / m))
    task = hocp.Task(pl, S.x, outputs=["pos", "vel"])
    prob = hocp.Problem(pl, task, hocp.Cost(S, task=task, terminal_y=ca.sumsqr(task.y), R=R),
                        dt=0.01, steps=5, x0=[0.0, 0.0])
    x, u = rng.standard_normal((200, 2)), rng.standard_normal((200, 1))
    model, rep = fit_highlevel(prob, x, u, S["f"], rows=["vel"],
                               base=hocp.HighLevelModel.point_mass(task))
    np.testing.assert_allclose(rep.F, [[0, 1], [-k / m, -b / m]], atol=1e-10)
    np.testing.assert_allclose(rep.f0, [0, -g], atol=1e-10)
    np.testing.assert_allclose(rep.G, [[0], [1 / m]], atol=1e-12)
    np.testing.assert_allclose(rep.R_v, [[R]], rtol=1e-10)
    np.testing.assert_allclose(rep.variance_explained, 1.0, atol=1e-10)
    assert list(rep.fitted) == [False, True] and rep.as_dict()["fitted_outputs"] == ["vel"]
    F, f0, G = model.linearization(np.zeros(2), prob.p)
    np.testing.assert_allclose(F, rep.F)
    np.testing.assert_allclose(G, rep.G)


def test_fit_rejects_bad_input_with_clear_errors(rng):
    prob, m = compatible_linear()
    x, u = rng.standard_normal((50, 6)), rng.standard_normal((50, 4))
    vt = prob.plant.sym.u[:2]
    with pytest.raises(hocp.DimensionError, match="base="):
        fit_highlevel(prob, x, u, vt, rows=["ya"])
    with pytest.raises(hocp.DimensionError, match="unknown output"):
        fit_highlevel(prob, x, u, vt, rows=["nope"])
    with pytest.raises(hocp.DimensionError, match="not allowed"):
        fit_highlevel(prob, x, u, ca.SX.sym("w"))
    with pytest.raises(hocp.DimensionError, match="matching"):
        fit_highlevel(prob, x, u[:10], vt)
    with pytest.raises(hocp.DimensionError, match="collect more"):
        fit_highlevel(prob, x[:3], u[:3], vt)
    with pytest.raises(hocp.DimensionError, match="fit r"):
        fit_highlevel(prob, x, u, vt, r=np.ones(3))
    with pytest.raises(ValueError, match="max_iter"):
        HighLevelTrajOpt(hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task)), max_iter=0)


class StateFeedbackOnV:
    """Reference: the same trajopt result with the full-state feedback dv = K_x dx."""

    label = "x-feedback"

    def __init__(self, ll, res):
        self.ll, self.res = ll, res

    def reset(self):
        return None

    def step(self, x, k):
        s = self.ll.step(self.res.v[k] + self.res.K_x[k] @ (x - self.res.x[k]), x)
        return s.u, s


def test_trajopt_policy_under_noise_feedback_helps():
    """The composition HierarchicalController(lowlevel, trajopt policy) under 100%
    control-multiplicative noise (as in Section 5.2): the y-feedback K = -K_x H^+ cuts the
    terminal error of the feed-forward v and performs like the full-state feedback K_x it was
    derived from (common random numbers)."""
    pl, task, cost = nonlinear_plant()
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=50, x0=np.full(10, 0.5))
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(task))
    ctrl = design_trajopt(ll)
    pol = ctrl.policy
    ff = hocp.HierarchicalController(ll, hocp.AffinePolicy(pol.v_bar, np.zeros_like(pol.K), pol.y_bar))
    runs = [hocp.simulate(prob, c, sigma=1.0, rollouts=20, rng=np.random.default_rng(7))
            for c in (ctrl, ff, StateFeedbackOnV(ll, ctrl.trajopt))]
    assert all(np.isfinite(r.cost_total).all() for r in runs)
    assert runs[0].diagnostics["statuses"] == {"optimal": 20 * 50} and not runs[0].diagnostics["fallbacks"]
    assert runs[0].cost_terminal.mean() < 0.7 * runs[1].cost_terminal.mean()
    assert runs[0].cost_total.mean() < runs[1].cost_total.mean()
    assert abs(runs[0].cost_total.mean() - runs[2].cost_total.mean()) < 0.02 * runs[2].cost_total.mean()


def test_iterate_fit_section_34():
    """Fit -> redesign -> collect -> refit (Section 3.4) from the integrator model on the
    compatible plant: every refit is exact (noisy data, applied controls) and the adapted
    model lowers the true cost."""
    prob, m = compatible_linear()
    vt = ca.mtimes(ca.DM(m["H"] @ m["B"]), prob.plant.sym.u)

    def design_and_simulate(model, report):
        ll = hocp.LowLevelController(prob, model)
        ctrl = hocp.design_reduced_lq(ll, R_v=None if report is None else report.R_v)
        return hocp.simulate(prob, ctrl, sigma=0.3, rollouts=4, rng=np.random.default_rng(1))

    hist = iterate_fit(prob, hocp.HighLevelModel.integrator(prob.task), design_and_simulate, vt, iterations=2)
    assert len(hist.models) == 3 and len(hist.rollouts) == 3 and hist.reports[0] is None
    for rep in hist.reports[1:]:
        np.testing.assert_allclose(rep.variance_explained, 1.0, atol=1e-8)
        np.testing.assert_allclose(rep.F, m["M"], atol=1e-7)
    assert hist.costs[1] < hist.costs[0] and hist.best > 0
    assert hist.stopped is None
    # a refitted design whose closed loop fails ends the loop, keeping the rounds before it
    from hocp.errors import SolverError

    def fails_on_round_2(model, report):
        if model.name == "fitted-2":
            raise SolverError("simulation diverged")
        return design_and_simulate(model, report)

    cut = iterate_fit(prob, hocp.HighLevelModel.integrator(prob.task), fails_on_round_2, vt, iterations=3)
    assert len(cut.models) == len(cut.rollouts) == len(cut.reports) == len(cut.costs) == 2
    assert cut.stopped.startswith("round 2 (fitted-2) failed: simulation diverged")
    np.testing.assert_allclose(cut.costs, hist.costs[:2], rtol=1e-12)

    def always_fails(model, report):
        raise SolverError("the initial design diverged")

    with pytest.raises(SolverError, match="initial design"):      # round 0 is raised, not cut
        iterate_fit(prob, hocp.HighLevelModel.integrator(prob.task), always_fails, vt, iterations=1)


def test_section51_fitted_manipulator_dynamics_paper_numbers():
    """Section 5.1, eq. 57-59: 2-link manipulator with gravity, y = [p; pd], 8 reaches of
    0.3 m, T = 500 steps of 1 ms, w = 1e-4 (hocp R = 2 w). Data from the trivial dynamics
    (eq. 51) + reduced LQ; eq. 58 fitted with v~ = (J J^T)^-1 J tau. Paper: 87% of the
    variance of pdd, 95% of r, total cost -23% after adaptation. The start posture is not
    given in the paper; q0 = (pi/4, 2 pi/3) is ours (hand 0.5 m from the shoulder), so the
    numbers are compared loosely: pdd 0.75-0.95, r 0.85-1.0, cost reduction 10-35%."""
    pl = make_plant("planar_manipulator", {"gravity": 9.81}, extra_params={"tx": 0.0, "ty": 0.0})
    S, sig = pl.sym, pl.signals
    task = hocp.Task(pl, ca.vertcat(sig["hand_x"], sig["hand_y"], sig["hand_vx"], sig["hand_vy"]),
                     outputs=["px", "py", "vx", "vy"])
    cost = hocp.Cost(S, task=task, terminal_y=ca.sumsqr(task.y[:2] - ca.vertcat(S["tx"], S["ty"])), R=2e-4)
    x0 = np.array([np.pi / 4, 2 * np.pi / 3, 0.0, 0.0])
    p0 = np.array(task.h(x0, S.param_vector())).ravel()[:2]
    J = ca.jacobian(ca.vertcat(sig["hand_x"], sig["hand_y"]), S.x[:2])
    v_tilde = ca.solve(ca.mtimes(J, J.T), ca.mtimes(J, S.u))

    def reaches(model, R_v=None):
        out = []
        for ang in np.arange(8) * np.pi / 4:
            tx, ty = p0 + 0.3 * np.array([np.cos(ang), np.sin(ang)])
            prob = hocp.Problem(pl, task, cost, dt=0.001, steps=500, x0=x0, params={"tx": tx, "ty": ty})
            out.append(hocp.simulate(prob, hocp.design_reduced_lq(hocp.LowLevelController(prob, model), R_v=R_v)))
        return prob, out

    trivial = hocp.HighLevelModel.point_mass(task)
    prob, before = reaches(trivial)
    model, rep = fit_highlevel(prob, np.concatenate([r.x for r in before]), np.concatenate([r.u for r in before]),
                               v_tilde, rows=["vx", "vy"], base=trivial)
    assert rep.samples == 4000 and list(rep.fitted) == [False, False, True, True]
    np.testing.assert_allclose(rep.variance_explained[:2], 1.0, atol=1e-12)    # p' = pd kept, exact
    assert 0.75 < rep.variance_explained_pooled < 0.95, rep.as_dict()
    assert 0.85 < rep.variance_explained_cost <= 1.0, rep.as_dict()
    _, after = reaches(model, R_v=rep.R_v)
    J0, J1 = (sum(r.cost_total[0] for r in rs) for rs in (before, after))
    assert 0.10 < 1 - J1 / J0 < 0.35, (J0, J1)


def test_trajopt_tolerances_are_relative_and_cost_scale_is_a_floor():
    """The tolerances are relative to |J| by default: the same problem with its cost scaled by
    1e-6 converges like the unscaled one. cost_scale sets an absolute floor: with
    cost_scale = 1 on the small-cost problem the optimiser stops early."""
    from conftest import nonlinear_plant
    import casadi as ca
    pl, task, cost = nonlinear_plant()
    R0 = np.array(cost.R(np.zeros(10), []))

    def solve(scale, **kw):
        c = hocp.Cost(pl.sym, task=task, terminal_y=scale * ca.sumsqr(task.y - 1.0), R=scale * R0)
        prob = hocp.Problem(pl, task, c, dt=0.01, steps=100, x0=np.full(10, 0.1))
        return hocp.solve_trajopt(hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(task)), **kw)

    ref = solve(1.0)
    small = solve(1e-6)
    floored = solve(1e-6, cost_scale=1.0)
    assert small.status == floored.status == ref.status == "optimal"
    assert small.iterations == ref.iterations > floored.iterations
    assert small.cost.total < floored.cost.total * (1 - 1e-5)
    np.testing.assert_allclose(small.cost.total, 1e-6 * ref.cost.total, rtol=1e-6)
    with pytest.raises(ValueError, match="cost_scale"):
        solve(1.0, cost_scale=-1.0)


def _expected_cost_linear(A, B, R, W, target, x0, dt, policy, sigma):
    """Exact E[J] of x+ = x + dt (A x + B u (1 + sigma eps)), u = B^-1 v (the implicit low level,
    eq. 37: H B u = G v with H = G = I),
    v = v_bar - K (x - y_bar) (y = x), J = (x_N - target)^T W (x_N - target) + dt sum 1/2 u^T R u,
    by propagating the mean and covariance (u is affine in x, so this is exact)."""
    Binv = np.linalg.inv(B)
    m, S = np.array(x0, float), np.zeros((len(x0), len(x0)))
    J = 0.0
    for k in range(policy.v_bar.shape[0]):
        Kp = policy.K[k]
        C = -Binv @ Kp
        a = Binv @ (policy.v_bar[k] + Kp @ policy.y_bar[k])
        ubar = a + C @ m
        J += dt * 0.5 * (ubar @ R @ ubar + np.trace(R @ C @ S @ C.T))
        Eu2 = ubar**2 + np.diag(C @ S @ C.T)
        Phi = np.eye(len(m)) + dt * (A + B @ C)
        m = Phi @ m + dt * B @ a
        S = Phi @ S @ Phi.T + dt**2 * sigma**2 * B @ np.diag(Eu2) @ B.T
    e = m - target
    return J + e @ W @ e + np.trace(W @ S)


def test_noise_aware_trajopt_gains_minimise_the_exact_expected_cost():
    """Linear plant, y = x, implicit low level u = B^-1 v (eq. 37): under control-multiplicative
    noise the expected cost of the policy v_bar - K (y - y_bar) is a function of K that a
    moment propagation computes exactly (reference written here). The iLQG gains of
    noise_sigma = 1 are its minimiser (gradient ~ 0 by central differences) and beat the
    deterministic gains; the deterministic gains are not stationary."""
    A = np.array([[-0.5, 1.0], [0.3, -1.0]])
    B = np.array([[1.0, 0.4], [-0.3, 0.8]])
    R, W, target, dt, N, sigma = np.diag([1.0, 2.0]), 10.0 * np.eye(2), np.array([1.0, -0.5]), 0.02, 40, 1.0
    S = hocp.symbols(["x0", "x1"], ["u0", "u1"])
    pl = hocp.Plant(S, ca.mtimes(ca.DM(A), S.x), ca.DM(B))
    task = hocp.Task(pl, S.x, outputs=["y0", "y1"])
    cost = hocp.Cost(S, task=task, terminal_y=ca.bilin(ca.DM(W), task.y - ca.DM(target), task.y - ca.DM(target)),
                     R=R)
    prob = hocp.Problem(pl, task, cost, dt=dt, steps=N, x0=[0.2, 0.1])
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(task))
    det = solve_trajopt(ll)
    noisy = solve_trajopt(ll, noise_sigma=sigma)
    assert det.status == noisy.status == "optimal" and noisy.noise_sigma == sigma and det.noise_sigma == 0
    np.testing.assert_array_equal(noisy.v, det.v)           # the nominal is the deterministic optimum
    E = lambda pol: _expected_cost_linear(A, B, R, W, target, prob.x0, dt, pol, sigma)  # noqa: E731

    def gradient(pol, h=1e-3):      # E is close to quadratic in each gain: a large step, little round-off
        g = np.zeros_like(pol.K)
        for idx in np.ndindex(*pol.K.shape):
            Kp, Km = pol.K.copy(), pol.K.copy()
            Kp[idx] += h
            Km[idx] -= h
            g[idx] = (E(hocp.AffinePolicy(pol.v_bar, Kp, pol.y_bar)) - E(hocp.AffinePolicy(pol.v_bar, Km, pol.y_bar))) / (2 * h)
        return g

    g_noisy, g_det = gradient(noisy.policy), gradient(det.policy)
    assert np.abs(g_noisy).max() < 1e-7 * np.abs(g_det).max()
    assert E(noisy.policy) < E(det.policy)
    assert np.abs(noisy.policy.K - det.policy.K).max() > 1e-2 * np.abs(det.policy.K).max()
    # and the closed loop in hocp.simulate agrees with the exact expectation (Monte Carlo)
    ro = hocp.simulate(prob, hocp.HierarchicalController(ll, noisy.policy), sigma=sigma, rollouts=1500,
                       rng=np.random.default_rng(0))
    assert abs(ro.cost_total.mean() - E(noisy.policy)) < 4 * ro.cost_total.std() / np.sqrt(1500)


def _same_trajectory(a, b, rtol, atol):
    for f in ("x", "u", "v"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=rtol, atol=atol)
    assert abs(a.J - b.J) <= rtol * abs(b.J) + atol


def test_compiled_rollout_equals_the_stepwise_rollout():
    """The explicit low level's compiled rollout (one CasADi mapaccum call) gives the same
    trajectory as N Python steps of LowLevelController.step, with and without feedback terms,
    and the same trajopt result; y = [p; pd] on the point mass leaves out the implied position
    row (eq. 52); a singular X is detected and redone step by step."""
    pl, task, cost = nonlinear_plant(bounded=False)
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=60, x0=np.full(10, 0.5))
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(task))
    fast, slow = HighLevelTrajOpt(ll), HighLevelTrajOpt(ll, compiled=False)
    assert fast.plant._rollout is not None and slow.plant._rollout is None
    rng = np.random.default_rng(5)
    v = 0.3 * rng.standard_normal((60, 2))
    ref = slow.rollout(v)
    k_ff, K = rng.standard_normal((60, 2)), 0.2 * rng.standard_normal((60, 2, 10))
    for args in ((v,), (v, ref.x, k_ff, K, 0.5)):
        _same_trajectory(fast.rollout(*args), slow.rollout(*args), 1e-11, 1e-12)
    assert fast.rollout_counts == {"compiled": 2, "stepwise": 0, "resumed_steps": 0}
    ra, rb = fast.solve(), slow.solve()
    assert ra.status == rb.status == "optimal" and ra.iterations == rb.iterations
    assert abs(ra.cost.total - rb.cost.total) < 1e-10 * rb.cost.total
    np.testing.assert_allclose(ra.policy.K, rb.policy.K, rtol=1e-7, atol=1e-9 * np.abs(rb.policy.K).max())
    # X = H B, y = [p; pd] on the point mass (not predictive): the position row is implied
    # (p' = pd, H_p B = 0) and left out; both rollouts give the same u
    pm = point_mass_pd(steps=20)
    llp = hocp.LowLevelController(pm, hocp.HighLevelModel.implicit_model(pm.task, G=ca.DM([[0.0], [1.0]])))
    assert not llp.report.predictive and llp.rows == (1,)
    fast, slow = HighLevelTrajOpt(llp), HighLevelTrajOpt(llp, compiled=False)
    vp = np.linspace(-1, 1, 20).reshape(20, 1)
    _same_trajectory(fast.rollout(vp), slow.rollout(vp), 1e-12, 1e-14)
    assert fast.rollout_counts == {"compiled": 1, "stepwise": 0, "resumed_steps": 0}
    # a singular H B~ at some state (2-link arm stretched, q2 = 0, y = hand position): the
    # compiled solve does not check out there, that step is solved stepwise (the documented
    # fallback) and the compiled rollout resumes after it
    arm = make_plant("planar_manipulator", {"n": 2})
    sa = arm.sym
    ta = hocp.Task(arm, ca.vertcat(arm.signals["hand_x"], arm.signals["hand_y"]), outputs=["px", "py"])
    ca_ = hocp.Cost(sa, task=ta, R=1e-3, terminal_y=ca.sumsqr(ta.y))
    pa = hocp.Problem(arm, ta, ca_, dt=0.01, steps=10, x0=[0.3, 0.0, 0.0, 0.0])
    lla = hocp.LowLevelController(pa, hocp.HighLevelModel.implicit_model(ta))
    opt = HighLevelTrajOpt(lla)
    out = opt.rollout(np.ones((10, 2)))
    counts = opt.rollout_counts
    assert counts["compiled"] + counts["stepwise"] == 1 and (counts["resumed_steps"] >= 1 or counts["stepwise"] == 1)
    assert lla.step(np.ones(2), pa.x0).form == "penalty" and np.isfinite(out.x).all()
    # the arm passes near the singularity, where X is ill-conditioned (sigma ratio ~1e-4): the
    # regularised compiled solve and the stepwise Cholesky agree to 1e-6 there, not to round-off
    _same_trajectory(out, HighLevelTrajOpt(lla, compiled=False).rollout(np.ones((10, 2))), 1e-6, 1e-9)


def _arm_reach(n, q0, angle, steps=100, dt=0.005, q_y=None):
    """A planar n-link arm (no gravity) reaching 15 cm from q0 with y = [p; pd], v the hand
    acceleration (eq. 37), the terminal cost on y: the user-written arm of issue 10."""
    pl = make_plant("planar_manipulator", {"n": n})
    S, sig = pl.sym, pl.signals
    task = hocp.Task(pl, ca.vertcat(sig["hand_x"], sig["hand_y"], sig["hand_vx"], sig["hand_vy"]),
                     outputs=["px", "py", "vx", "vy"])
    x0 = np.concatenate([q0, np.zeros(n)])
    p0 = np.array(task.h(x0, S.param_vector())).ravel()[:2]
    tgt = p0 + 0.15 * np.array([np.cos(angle), np.sin(angle)])
    y = task.y
    cost = hocp.Cost(S, task=task, terminal_y=10 * ((y[0] - tgt[0]) ** 2 + (y[1] - tgt[1]) ** 2)
                     + 0.1 * (y[2] ** 2 + y[3] ** 2), q_y=None if q_y is None else q_y(y, tgt), R=2e-4)
    pr = hocp.Problem(pl, task, cost, dt=dt, steps=steps, x0=x0)
    G = ca.vertcat(ca.SX.zeros(2, 2), ca.SX.eye(2))
    return pr, hocp.LowLevelController(pr, hocp.HighLevelModel.implicit_model(task, G))


def jac_fd(f, x, eps=1e-6):
    """Central differences of f (vector- or scalar-valued) at x, one column per coordinate."""
    return np.column_stack([np.ravel((f(x + e) - f(x - e)) / (2 * eps)) for e in np.eye(len(x)) * eps])


def hess_fd(f, x, e=1e-4):
    """Second central differences of a scalar f at x."""
    E = np.eye(len(x)) * e
    return np.array([[float(f(x + a + b) - f(x + a - b) - f(x - a + b) + f(x - a - b)) / (4 * e * e)
                      for b in E] for a in E])


def test_output_costs_get_the_gauss_newton_hessian_through_h(rng):
    """A cost on y (terminal and running) enters iLQR with gradient H^T e_y and Hessian
    H^T e_yy H (the curvature of h dropped): against central differences of the cost and of
    h, at random states of a 3-link arm; a cost on x keeps its exact Hessian."""
    q_y = lambda y, tgt: 3 * (y[0] - tgt[0]) ** 2 * (y[1] - tgt[1]) ** 2 + (y[2] ** 2 + y[3] ** 2)  # noqa: E731
    pr, ll = _arm_reach(3, [0.3, 0.9, 0.9], 0.7, steps=5, q_y=q_y)
    aug = HighLevelTrajOpt(ll, continuation=None).plant
    p, task, cost = ll.p, pr.task, pr.cost
    h = lambda x: np.array(task.h(x, p)).ravel()  # noqa: E731
    phi = lambda x: float(cost.terminal(x, p))  # noqa: E731
    q = lambda x: float(cost.q(0.0, x, p))  # noqa: E731
    eps = 1e-6
    for _ in range(3):
        x = np.concatenate([rng.uniform(-1.5, 1.5, 3), rng.uniform(-2, 2, 3)])
        Hfd = jac_fd(h, x, eps)
        yv = h(x)
        # terminal: phi = 10 |p - t|^2 + 0.1 |pd|^2, phi_yy = diag(20, 20, 0.2, 0.2)
        px, pxx = aug._terminal(x, p)
        gfd = jac_fd(phi, x, eps).ravel()
        np.testing.assert_allclose(np.ravel(px), gfd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(pxx, Hfd.T @ np.diag([20, 20, 0.2, 0.2]) @ Hfd, rtol=1e-6, atol=1e-7)
        # running: dt q, with q_yy of the quartic by central differences in y
        qy = ca.Function("qy", [task.y], [cost.q_y_expr])
        qyy = hess_fd(qy, yv)
        D = closedloop.derivative_function(ll, aug.n_a)(0.0, x, np.zeros(2), p, np.zeros(3), np.zeros(3), 1.0, 1.0)
        lxx, lx = np.array(D[7]), np.array(D[5]).ravel()
        Sx, luu = np.array(D[4]), pr.dt * 2e-4 * np.eye(3)
        u = np.array(ll.step(np.zeros(2), x).u)
        lx_u = Sx.T @ (luu @ u)
        qfd = jac_fd(q, x, eps).ravel()
        np.testing.assert_allclose(lx - lx_u, pr.dt * qfd, rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(lxx - Sx.T @ luu @ Sx, pr.dt * Hfd.T @ qyy @ Hfd, rtol=1e-4, atol=1e-8)
    # the feedback pass's exact Hessians put the curvature of h back: against second central
    # differences of the costs themselves
    xs = np.vstack([pr.x0 + 0.1 * k for k in range(6)])
    tr = aug.rollout(np.zeros((5, 2)))
    tr.x[:] = xs
    D = aug.derivatives(tr)
    Dx = aug.with_exact_cost(D, tr)
    np.testing.assert_allclose(Dx["pxx"], hess_fd(phi, xs[-1]), rtol=1e-4, atol=1e-5)
    q1 = lambda x: float(cost.q(pr.dt, x, p))  # noqa: E731
    H1 = jac_fd(h, xs[1])
    np.testing.assert_allclose(Dx["lxx"][1] - D["lxx"][1], pr.dt * (hess_fd(q1, xs[1]) - H1.T
                               @ hess_fd(qy, h(xs[1])) @ H1), rtol=1e-3, atol=1e-8)
    assert np.abs(Dx["pxx"] - D["pxx"]).max() > 1e-3      # the curvature is not negligible here
    # a cost declared on x keeps its exact Hessian
    S = pr.plant.sym
    cx = hocp.Cost(S, terminal=ca.sin(S.x[0]) * S.x[1] ** 2, R=1.0)
    prx = hocp.Problem(pr.plant, task, cx, dt=0.005, steps=5, x0=pr.x0)
    llx = hocp.LowLevelController(prx, ll.model)
    x = rng.uniform(-1, 1, 6)
    _, pxx = HighLevelTrajOpt(llx, continuation=None).plant._terminal(x, prx.p)
    exact = np.zeros((6, 6))
    exact[0, 0], exact[0, 1] = -np.sin(x[0]) * x[1] ** 2, 2 * np.cos(x[0]) * x[1]
    exact[1, 0], exact[1, 1] = exact[0, 1], 2 * np.sin(x[0])
    np.testing.assert_allclose(pxx, exact, rtol=1e-12, atol=1e-12)


def test_four_link_arm_reach_converges_near_the_optimum():
    """Issue 10, arms users write: a 4-link arm reaching with y = [p; pd] and the default
    design. With the exact Hessian of the hand cost (its kinematic curvature, indefinite away
    from the target) iLQR predicted almost no decrease and stopped at max-iterations with
    the target 15 cm off (J 0.225 -> 0.142); now it converges, reaches the target, and comes
    within 60% of the NLP optimum (+49% measured; the independent reference is IPOPT)."""
    pr, ll = _arm_reach(4, [0.3, 0.6, 0.6, 0.6], np.pi)
    res = HighLevelTrajOpt(ll, ftol=1e-4).solve()
    assert res.status == "optimal", res.message
    assert res.cost.terminal < 1e-7
    opt = OptimalControl(pr).solve(None)
    assert opt.success
    gap = res.cost.total / opt.cost.total - 1
    assert 0 <= gap < 0.6, gap


def test_lq_start_is_the_reduced_lq_on_the_outputs_kinematics():
    """The implicit model's LQ start (implied rows p' = pd, drift H a at x0) is the same
    policy as the reduced LQ on the explicit point-mass model (eq. 51, 59), built the other
    way; costs on x give no LQ start."""
    from hocp.highlevel.lq import design_reduced_lq, lq_start
    prob = point_mass_pd(steps=40)
    ll_imp = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(prob.task, G=ca.DM([[0.0], [1.0]])))
    ll_pm = hocp.LowLevelController(prob, hocp.HighLevelModel.point_mass(prob.task))
    a, b = lq_start(ll_imp), design_reduced_lq(ll_pm).policy
    np.testing.assert_allclose(a.v_bar, b.v_bar, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.K, b.K, rtol=1e-12, atol=1e-12)
    S = prob.plant.sym
    px = hocp.Problem(prob.plant, prob.task, hocp.Cost(S, terminal=(S.x[0] - 1) ** 2, R=0.01),
                      dt=0.01, steps=40, x0=[0.0, 0.0])
    assert lq_start(hocp.LowLevelController(px, ll_imp.model)) is None


def test_default_design_takes_the_better_of_two_starts():
    """Issue 10, arms users write: on a 3-link arm's 0 deg reach, v = 0 settles in a basin at
    about 19x the optimum's cost; the default design also starts from the LQ start, keeps the
    lower cost, and comes within 30% of the NLP optimum (IPOPT from zero, the independent
    reference; +22% measured)."""
    pr, ll = _arm_reach(3, [0.3, 0.9, 0.9], 0.0)
    one = HighLevelTrajOpt(ll, ftol=1e-4, starts=None).solve()
    two = HighLevelTrajOpt(ll, ftol=1e-4).solve()
    assert one.start == "zero" and not one.starts
    assert [s["start"] for s in two.starts] == ["zero", "lq"] and two.start == "lq"
    assert two.cost.total == min(s["cost"] for s in two.starts)
    assert abs(two.starts[0]["cost"] - one.cost.total) <= 1e-12 * one.cost.total
    opt = OptimalControl(pr).solve(None)
    assert opt.success
    assert one.cost.total > 5 * opt.cost.total
    assert two.cost.total < 1.3 * opt.cost.total
    with pytest.raises(ValueError, match="starts"):
        HighLevelTrajOpt(ll, starts="many")


def test_runner_chooses_hierarchy_gains_that_do_not_diverge_under_noise(tmp_path):
    """Issue 10, user arms under noise: on the bundled planar 4-link arm's 0 deg reach the
    trajectory optimisation's y gains (K_x H^+) make every rollout diverge at 20% noise
    (checked here with hocp.simulate); ``hocp run`` tunes the gains on training rollouts
    (drawn apart from the evaluation's) among those, the LQ gains and none, and the chosen
    controller's evaluation rollouts all stay finite."""
    import yaml
    from hocp.runner import TRAINING_ROLLOUTS, run_study
    from hocp.spec import load_study
    from hocp.interface import AffinePolicy
    spec = yaml.safe_load((ROOT / "problems" / "planar_arm_reach.yaml").read_text())
    spec["targets"] = spec["targets"][:1]
    spec["controllers"] = spec["controllers"][:1]
    path = tmp_path / "arm.yaml"
    path.write_text(yaml.safe_dump(spec))
    study = load_study(path)
    res = run_study(study)
    entry = res.summary["controllers"]["hierarchical"]
    assert entry["status"] == "optimal" and entry["noisy"]["diverged_rollouts"] == 0, entry["message"]
    assert "feedback gains chosen" in entry["message"] and "trajopt inf" in entry["message"]
    # the same with the defaults turned off: one start, the optimisation's own gains, which
    # diverge in the evaluation (reported, the run marked failed)
    spec["controllers"][0]["trajopt"] = {"starts": "none", "tune_gains": False}
    path.write_text(yaml.safe_dump(spec))
    off = run_study(load_study(path)).summary["controllers"]["hierarchical"]
    assert off["status"] == "diverged" and off["noisy"]["diverged_rollouts"] == spec["noise"]["rollouts"]
    assert "feedback gains chosen" not in off["message"] and "two starts" not in off["message"]
    for bad in ({"starts": "many"}, {"tune_gains": "yes"}, {"starts": True}):
        spec["controllers"][0]["trajopt"] = bad
        path.write_text(yaml.safe_dump(spec))
        with pytest.raises(hocp.SpecError, match=f"controllers\\[0\\].trajopt.{next(iter(bad))}"):
            load_study(path)
    # the trajectory optimisation's own gains, simulated independently, diverge
    pr, ll = _arm_reach(4, [0.3, 0.6, 0.6, 0.6], 0.0)
    opt = HighLevelTrajOpt(ll)
    r = opt.solve()
    ro = hocp.simulate(pr, hocp.HierarchicalController(ll, r.policy), sigma=0.2, rollouts=TRAINING_ROLLOUTS,
                       rng=np.random.default_rng(1), on_diverge="record")
    assert ro.diverged.all()
    zero = AffinePolicy(r.policy.v_bar, np.zeros_like(r.policy.K), r.policy.y_bar)
    assert not hocp.simulate(pr, hocp.HierarchicalController(ll, zero), sigma=0.2, rollouts=5,
                             rng=np.random.default_rng(1), on_diverge="record").diverged.any()
    # the choice's compiled training costs are hocp.simulate's with the same draws
    pol, rec = opt.tuned_policy(r, 0.2, np.random.default_rng(1), rollouts=5)
    means = rec["training_mean_cost"]
    assert set(means) == {"trajopt", "lq", "none"} and means["trajopt"] == np.inf
    assert rec["chosen"] == min(means, key=means.get) != "trajopt"
    cands = {"none": zero, "lq": AffinePolicy(r.policy.v_bar, opt.lq_policy.K, r.policy.y_bar)}
    for name, cand in cands.items():
        ref = hocp.simulate(pr, hocp.HierarchicalController(ll, cand), sigma=0.2, rollouts=5,
                            rng=np.random.default_rng(1))
        np.testing.assert_allclose(means[name], ref.cost_total.mean(), rtol=1e-7)
    np.testing.assert_array_equal(pol.K, cands[rec["chosen"]].K)


def test_validation_counts_the_gain_tuning_rollouts_in_the_work_limit(tmp_path):
    """hocp validate bounds a run's simulated steps (MAX_SIM_STEPS) including the 3 x 20
    training rollouts each trajectory-optimised hierarchy runs under noise: a spec just under
    the limit without them is refused with them, and accepted with tune_gains: false."""
    import yaml
    from hocp.spec import load_study
    from hocp.spec.validate import MAX_SIM_STEPS
    spec = yaml.safe_load((ROOT / "problems" / "planar_arm_reach.yaml").read_text())
    steps, R, T = 100_000, 100, 90
    assert steps * T * (1 + R) * 2 <= MAX_SIM_STEPS < steps * T * ((1 + R) * 2 + 60)
    spec["horizon"]["steps"] = steps
    spec["noise"]["rollouts"] = R
    spec["targets"] = [spec["targets"][0]] * T
    spec["controllers"][1]["noise_aware"] = False      # no reference under noise: its rollouts apart
    path = tmp_path / "big.yaml"
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(hocp.SpecError, match="training rollouts"):
        load_study(path)
    spec["controllers"][0]["trajopt"] = {"tune_gains": False}
    path.write_text(yaml.safe_dump(spec))
    assert len(load_study(path).problems) == T
    del spec["controllers"][1]["noise_aware"]          # the optimum's reference under noise counts too
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(hocp.SpecError, match="the optima's"):
        load_study(path)


def test_threaded_derivatives_equal_the_serial_map_to_the_bit():
    """The VM evaluates the augmented plant's derivatives with a thread map over the steps;
    every output equals the serial map's exactly."""
    from hocp.highlevel import augmented
    pl, task, cost = nonlinear_plant(bounded=True)
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=30, x0=np.full(10, 0.5))
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(task))
    aug = HighLevelTrajOpt(ll, continuation=None).plant
    tr = aug.rollout(0.2 * np.ones((30, 2)))
    D = aug.derivatives(tr)
    assert augmented._THREADS >= 1
    # the VM path really is the thread map where the machine has more than one core
    assert aug._deriv.fn.class_name() == ("ThreadMap" if augmented._THREADS > 1 else "Map")
    serial = augmented.FastFunction(closedloop.derivative_function(aug.lowlevel, aug.n_a).map(30))
    P = np.repeat(aug.p.reshape(-1, 1), 30, axis=1)
    out = serial(prob.times[:-1].reshape(1, -1), tr.x[:-1].T, tr.v.T, P, tr.lo.T.astype(float),
                 tr.up.T.astype(float), tr.mode.reshape(1, -1), np.ones((1, 30)))
    n_x = prob.plant.n_x
    assert np.array_equal(D["A"], out[0].reshape(n_x, 30, n_x).transpose(1, 0, 2))
    assert np.array_equal(D["lxx"], out[7].reshape(n_x, 30, n_x).transpose(1, 0, 2))
    assert np.array_equal(D["lv"], out[6].T)


def _crawling(opt: HighLevelTrajOpt, decrease: float, alpha: float | None = None):
    """Make every line search accept a step of ``alpha`` (default SHORT_STEP / 10) lowering J
    by ``decrease`` of it."""
    import dataclasses
    from hocp.highlevel.stage import SHORT_STEP

    def line_search(tr, bw, s, alpha0=1.0):
        new = dataclasses.replace(tr, J=tr.J * (1 - decrease))
        return new, 0.1 * SHORT_STEP if alpha is None else alpha, opt._derivatives(tr, s)
    opt._line_search = line_search


def test_trajopt_stage_that_crawls_stops_as_inaccurate():
    """Accepted steps all shorter than SHORT_STEP that together lower J by at most CRAWL_FTOL
    per CRAWL_STEPS stop the stage (``inaccurate``, a success, the message saying why) after
    exactly CRAWL_STEPS steps; full steps that lower it by at most SLOW_FTOL per SLOW_STEPS
    after exactly SLOW_STEPS; steps that lower it by more go on to max_iter; stall=False never
    stops."""
    from hocp.highlevel.stage import CRAWL_FTOL, CRAWL_STEPS, SLOW_FTOL, SLOW_STEPS
    pl, task, cost = nonlinear_plant(bounded=True)
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=20, x0=np.full(10, 0.5))
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(task))
    per_step = 0.5 * CRAWL_FTOL / CRAWL_STEPS             # half the allowed decrease per window
    opt = HighLevelTrajOpt(ll, max_iter=50, continuation=None, starts=None, ftol=0.0)
    _crawling(opt, per_step)
    res = opt.solve()
    assert res.status == "inaccurate" and res.success and res.iterations == CRAWL_STEPS
    assert "stalled" in res.message and f"{CRAWL_STEPS} accepted steps" in res.message
    fast = HighLevelTrajOpt(ll, max_iter=50, continuation=None, starts=None, ftol=0.0)
    _crawling(fast, 3 * CRAWL_FTOL / CRAWL_STEPS)         # more than CRAWL_FTOL per window
    res = fast.solve()
    assert res.status == "max-iterations" and res.iterations == 50
    slow = HighLevelTrajOpt(ll, max_iter=50, continuation=None, starts=None, ftol=0.0)
    _crawling(slow, 0.5 * SLOW_FTOL / SLOW_STEPS, alpha=1.0)
    res = slow.solve()
    assert res.status == "inaccurate" and res.iterations == SLOW_STEPS and f"last {SLOW_STEPS} accepted" in res.message
    never = HighLevelTrajOpt(ll, max_iter=50, continuation=None, starts=None, ftol=0.0, stall=False)
    _crawling(never, per_step)
    assert never.solve().iterations == 50


def test_trajopt_starts_keep_the_lower_cost_whatever_their_status():
    """Of the two starts (v = 0, the LQ) the lower cost wins, converged, stalled or at max_iter
    (a run that errs is out): a stalled LQ start at 1e5 must not beat the v = 0 start at 3e-5
    at max-iterations (as it did on the 4-link arm of tests/test_figures.py when successes came
    first), and a stalled run at a lower cost beats a converged one (the planar arm's 90 deg
    reach: 1.1019e-5 stalled against 1.1348e-5 converged)."""
    import dataclasses
    pl, task, cost = nonlinear_plant(bounded=True)
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=20, x0=np.full(10, 0.5))
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(task))
    opt = HighLevelTrajOpt(ll, max_iter=3, continuation=None)
    if opt.lq_policy is None:
        pytest.skip("no LQ start on this plant")
    base = HighLevelTrajOpt(ll, max_iter=3, continuation=None, starts=None).solve()

    def fake(results):
        it = iter(results)
        return lambda v_init: next(it)
    with_cost = lambda r, c, status, message: dataclasses.replace(  # noqa: E731
        r, status=status, message=message, cost=dataclasses.replace(r.cost, state=c, control=0.0, terminal=0.0))
    zero_maxit = with_cost(base, 3e-5, "max-iterations", "3 accepted steps without convergence")
    lq_stalled = with_cost(base, 1e5, "inaccurate", "stalled: the last 20 accepted steps lowered the cost by 0 of it")
    opt._solve_once = fake([zero_maxit, lq_stalled])
    assert opt.solve().start == "zero"
    zero_conv = with_cost(base, 1.1348e-5, "optimal", "expected decrease below tolerance")
    lq_stalled_low = with_cost(base, 1.1019e-5, "inaccurate", "stalled: the last 20 accepted steps lowered the cost by 0 of it")
    opt._solve_once = fake([zero_conv, lq_stalled_low])
    assert opt.solve().start == "lq"
    zero_error = with_cost(base, 1e-9, "error", "the rollout diverged")
    opt._solve_once = fake([zero_error, lq_stalled])
    assert opt.solve().start == "lq"
    opt._solve_once = fake([zero_conv, lq_stalled_low])
    assert [(r["start"], r["status"]) for r in opt.solve().starts] == [("zero", "optimal"), ("lq", "inaccurate")]
    assert lq_stalled.success
