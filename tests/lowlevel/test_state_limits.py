"""The low level keeps state bounds one step ahead (issue 20, "limits honoured"): the limit
rows against the plant's own Euler steps, the bounded QP with limit rows against its KKT
conditions (house style 9), an enumeration of every active set and Clarabel, the numpy and
CasADi SX active-set solves against each other, the sensitivities against finite
differences, the compiled closed loop against the stepwise one, and a 7-joint URDF arm that
exceeds its velocity limits without the rows and keeps them with them."""

import casadi as ca
import numpy as np
import pytest
import yaml

import hocp
from hocp.errors import SpecError
from hocp.lowlevel import kkt_residuals
from hocp.lowlevel.active_rows import qp_solve_rows, qp_solve_rows_sx, scaled_rows
from hocp.lowlevel.active_set import PENALTY_WEIGHT, _scaled_np, bound_duals
from hocp.lowlevel.limits import state_limits
from hocp.lowlevel.sensitivity import LowLevelSensitivity
from hocp.lowlevel.solvers import _ClarabelQP
from conftest import enumerate_qp, nonlinear_plant

TIGHT_QP = {"tol_gap_abs": 1e-13, "tol_gap_rel": 1e-13, "tol_feas": 1e-13, "tol_ktratio": 1e-10}
ARM7 = "problems/arm7_reach.yaml"


def _second_order(seed=2):
    """q' = qd, qd' = a(q, qd) + B(q) u: 3 joints, 4 controls in [-2, 2], y = a 2-D 'hand'."""
    rng = np.random.default_rng(seed)
    S = hocp.symbols([f"q{i}" for i in range(3)] + [f"dq{i}" for i in range(3)], [f"u{i}" for i in range(4)])
    q, qd = S.x[:3], S.x[3:]
    B0 = ca.DM(rng.standard_normal((3, 4)))
    a = ca.vertcat(qd, -0.5 * qd - ca.sin(q))
    B = ca.vertcat(ca.SX.zeros(3, 4), B0 * (1 + 0.2 * ca.cos(q[0])))
    pl = hocp.Plant(S, a, B, u_lb=[-2] * 4, u_ub=[2] * 4)
    h = ca.vertcat(ca.cos(q[0]) + ca.cos(q[0] + q[1]) + 0.5 * q[2], qd[0] + qd[1] + qd[2])
    task = hocp.Task(pl, h)
    cost = hocp.Cost(S, task=task, terminal_y=ca.sumsqr(task.y), R=np.diag([1.0, 0.5, 2.0, 1.0]))
    bounds = (np.array([-0.6, -0.5, -0.4, -1.0, -0.8, -np.inf]), np.array([0.6, 0.5, np.inf, 1.0, 0.8, 0.9]))
    return pl, task, cost, bounds


def _limited_controller(seed=2, dt=0.04, **kw):
    pl, task, cost, bounds = _second_order(seed)
    prob = hocp.Problem(pl, task, cost, dt=dt, steps=20, x0=np.zeros(6))
    return hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(task), form="qp",
                                   state_bounds=bounds, **kw)


def test_limit_rows_are_the_plants_euler_steps(rng):
    """l <= E u <= h holds exactly when the plant's next velocity and its position after two
    steps (problem.F; the second step's control does not move it) lie inside the bounds:
    E u - l is the smaller margin, in rad/s^2, of the two."""
    ll = _limited_controller()
    pr, lim = ll.problem, ll.limits
    assert lim.rows == ((0, 3), (1, 4), (2, 5)) and lim.kinds == ("one- and two-step",) * 3
    assert lim.fin_lo.tolist() == [True, True, True] and lim.fin_hi.tolist() == [True, True, True]
    lb, ub, dt = lim.x_lb, lim.x_ub, pr.dt
    for _ in range(50):
        x = rng.uniform(-0.5, 0.5, 6)
        u = rng.uniform(-2, 2, 4)
        E, l, h = ll.limit_rows(x)
        x1 = np.array(pr.F(x, u, pr.p)).ravel()
        x2 = np.array(pr.F(x1, rng.uniform(-2, 2, 4), pr.p)).ravel()
        # the margins (infinite without a bound): velocity after one step, position after two
        lo_margin = np.minimum((x1[3:] - lb[3:]) / dt, (x2[:3] - lb[:3]) / dt ** 2)
        hi_margin = np.minimum((ub[3:] - x1[3:]) / dt, (ub[:3] - x2[:3]) / dt ** 2)
        np.testing.assert_allclose(E @ u - l, lo_margin, rtol=1e-9, atol=1e-7)
        np.testing.assert_allclose(h - E @ u, hi_margin, rtol=1e-9, atol=1e-7)


def test_limit_rows_skip_what_the_step_cannot_reach():
    """The muscle arm (activations a' = (u - a) / tau, joints three integrators from u): the
    activations' [0, 1] are kept by the control bounds and get no row, the joint angles no
    control reaches within two steps, the joint velocities get two-step rows (their row of B
    is zero, of A B not), first-order accurate: x+2 - prediction = O(dt^3)."""
    from hocp.studies import STUDIES, fig6
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    o.update({"n_targets": 1, "dt": 0.01})
    setup = fig6.reaching_setup(o)
    pr = fig6._problem(setup, "y_p_pd", setup["targets"][0])
    pl = pr.plant
    lb = np.r_[-0.5, 0.0, -5.0, -5.0, np.zeros(6)]
    ub = np.r_[3.0, 2.8, 5.0, 5.0, np.ones(6)]
    lim = state_limits(pl, pr.dt, (lb, ub), pr.x0, pr.p)
    assert lim.rows == ((2,), (3,)) and lim.kinds == ("two-step", "two-step")
    far, kept = "no control reaches it within two steps", "activation state kept in range by the control bounds"
    assert dict(lim.skipped) == {0: far, 1: far, **{j: kept for j in range(4, 10)}}
    rng = np.random.default_rng(0)
    errs = []
    for dt in (0.01, 0.005):
        lim = state_limits(pl, dt, (lb, ub), pr.x0, pr.p)
        F = hocp.model.discretize(pl, dt)
        x = pr.x0.copy()
        x[2:4], x[4:] = [0.5, -0.3], rng.uniform(0.05, 0.5, 6)
        u = rng.uniform(0, 1, 6)
        E, l, _ = lim.evaluate(x, pr.p)
        x2 = np.array(F(F(x, u, pr.p), u, pr.p)).ravel()
        predicted = lb[2:4] + dt ** 2 * (E @ u - l)           # x + 2 dt a + dt^2 A (a + B u)
        errs.append(np.abs(x2[2:4] - predicted).max())
    assert errs[1] < errs[0] / 6                              # ~ dt^3: 8x per halving


def _random_qp(rng, n=7, m=3, n_l=7, feasible=True):
    X = rng.standard_normal((m, n)) * 10 ** rng.uniform(-2, 1)
    Q = rng.standard_normal((n, n))
    W = (Q @ Q.T + np.eye(n)) * 10 ** rng.uniform(-6, -3)
    d = W @ rng.standard_normal(n) * 0.3
    u_f = rng.uniform(-1, 1, n) * (1 if feasible else 1.6)
    E = rng.standard_normal((n_l, n)) * 10 ** rng.uniform(-2, 2, (n_l, 1))
    w = np.abs(E).sum(1) * rng.uniform(0.05, 0.6, n_l)
    Eu = E @ u_f
    l, h = Eu - w * rng.uniform(0, 1, n_l), Eu + w * rng.uniform(0, 1, n_l)
    l[rng.uniform(size=n_l) < 0.15] = -np.inf
    return X, X @ u_f, W, d, E, l, h


def _sx_solver(n, m, n_l, lb, ub):
    """The compiled solve as a Function of the data, the rows' finite masks an input."""
    Xs, cs, Ws, ds = ca.SX.sym("X", m, n), ca.SX.sym("c", m), ca.SX.sym("W", n, n), ca.SX.sym("d", n)
    Es, ls, hs = ca.SX.sym("E", n_l, n), ca.SX.sym("l", n_l), ca.SX.sym("h", n_l)
    fl, fh = ca.SX.sym("fin_l", n_l), ca.SX.sym("fin_h", n_l)
    lo0, up0 = ca.SX.sym("lo0", n + n_l), ca.SX.sym("up0", n + n_l)
    out = qp_solve_rows_sx(Xs, cs, Ws, ds, lb, ub, lo0, up0, (Es, ls, hs, fl, fh))
    return ca.Function("qp_rows", [Xs, cs, Ws, ds, Es, ls, hs, fl, fh, lo0, up0], list(out))


def test_qp_with_limit_rows_numpy_sx_and_clarabel_agree(rng):
    """Random QPs of the arm's shape (7 controls in [-1, 1], 3 task rows, 7 limit rows, one in
    seven without a lower bound; objective scales 1e-6..1e-3, rows 1e-2..1e2): the numpy
    active-set solve from a cold start, its SX twin and Clarabel (tight tolerances) agree to
    1e-8 on eq. 7; every solution satisfies the KKT conditions with the limit rows; on the
    infeasible ones (the task beyond the box and the rows) numpy and SX agree on eq. 15 with
    the rows hard, which is no worse than Clarabel's solution of it."""
    n, m, n_l = 7, 3, 7
    lb, ub = -np.ones(n), np.ones(n)
    sx = _sx_solver(n, m, n_l, lb, ub)
    done = {1: 0, 0: 0, "sx": 0, "rows_active": 0}
    for trial in range(160):
        X, c, W, d, E, l, h = _random_qp(rng, feasible=trial % 4 != 0)
        sc, rsc = _scaled_np(X, c, W, d), scaled_rows(E, l, h)
        Xs, cs, Ws, ds, _, _ = sc
        qp = _ClarabelQP(m, n, lb, ub, TIGHT_QP, rows=(np.isfinite(l), np.isfinite(h)))
        u_cl, _, status = qp.solve(Xs, cs, Ws, ds, rsc[:3])
        out = sx(X, c, W, d, E, np.where(np.isfinite(l), l, 0), h, np.isfinite(l), np.isfinite(h),
                 np.zeros(n + n_l), np.zeros(n + n_l))
        u_sx, mode_sx, ok_sx = np.array(out[0]).ravel(), float(out[3]), float(out[4])
        if status == "optimal":
            r = qp_solve_rows(sc, rsc, lb, ub, mode=1)
            assert r.converged
            np.testing.assert_allclose(r.u, u_cl, atol=1e-8)
            z = bound_duals(X, W, d, r.u, r.nu, r.lo, r.up, lb, ub, (E, l, h, r.rho, r.rlo, r.rup))
            k = kkt_residuals(X, c, W, d, lb, ub, r.u, z, (E, l, h))
            w = np.trace(W) / n
            assert k["stationarity"] <= 1e-12 * w and k["primal_eq"] <= 1e-9 * (1 + np.abs(c).max())
            assert k["primal_bounds"] <= 1e-9 * (1 + np.abs(E @ r.u).max()) and k["dual_sign"] == 0
            assert k["complementarity"] <= 1e-10 * w * (1 + np.abs(E).max())
            done[1] += 1
            done["rows_active"] += int(r.rlo.any() or r.rup.any())
            if ok_sx:
                assert mode_sx == 1
                np.testing.assert_allclose(u_sx, r.u, atol=1e-10)
                done["sx"] += 1
            continue
        H, hv = Ws + 2 * PENALTY_WEIGHT * Xs.T @ Xs, ds - 2 * PENALTY_WEIGHT * Xs.T @ cs
        qp0 = _ClarabelQP(0, n, lb, ub, TIGHT_QP, rows=(np.isfinite(l), np.isfinite(h)))
        u0, _, st0 = qp0.solve(np.zeros((0, n)), np.zeros(0), H, hv, rsc[:3])
        if st0 != "optimal":
            assert not ok_sx          # the limits are infeasible with the box: left to the stepwise solve
            continue
        r = qp_solve_rows(sc, rsc, lb, ub, mode=0)
        if not r.converged:
            continue
        J = lambda u: 0.5 * u @ Ws @ u + ds @ u + PENALTY_WEIGHT * np.sum((Xs @ u - cs) ** 2)  # noqa: E731
        assert J(r.u) <= J(u0) + 1e-7 * abs(J(u0))        # to the accuracy of the penalised objective
        np.testing.assert_allclose(r.u, u0, atol=1e-5)
        if ok_sx:
            assert mode_sx == 0
            np.testing.assert_allclose(u_sx, r.u, atol=1e-7)
        done[0] += 1
    assert done[1] >= 90 and done[0] >= 10 and done["sx"] >= 0.9 * done[1] and done["rows_active"] >= 0.8 * done[1]


def test_qp_with_limit_rows_equals_an_enumeration_of_active_sets(rng):
    """Small QPs (4 controls, 1 task row, 3 limit rows: 3^7 active sets): the controller's
    solve (Clarabel, then the exact active-set solve) is the enumerated minimiser to 1e-9."""
    checked = 0
    for _ in range(25):
        X, c, W, d, E, l, h = _random_qp(rng, n=4, m=1, n_l=3)
        lb, ub = -np.ones(4), np.ones(4)
        ref = enumerate_qp(X, c, W, d, lb, ub, E, l, h)
        r = qp_solve_rows(_scaled_np(X, c, W, d), scaled_rows(E, l, h), lb, ub, mode=1)
        if ref is None:
            assert not r.converged
            continue
        assert r.converged
        np.testing.assert_allclose(r.u, ref, atol=1e-9)
        checked += 1
    assert checked >= 15


def _inside(lim, rng):
    """A state of the second-order plant inside its bounds (infinite sides as +-1), with one
    velocity within 3% of its limit, or one position moving towards its range's end."""
    lo, hi = np.where(np.isfinite(lim.x_lb), lim.x_lb, -1.0), np.where(np.isfinite(lim.x_ub), lim.x_ub, 1.0)
    x = (lo + hi) / 2 + (hi - lo) / 2 * rng.uniform(-0.6, 0.6, lo.size)
    j = rng.integers(3)
    side = rng.integers(2)
    if rng.uniform() < 0.5:
        x[3 + j] = (hi if side else lo)[3 + j] * (1 - 0.03 * rng.uniform()) if np.isfinite(
            (lim.x_ub if side else lim.x_lb)[3 + j]) else x[3 + j]
    else:
        end = (hi if side else lo)[j]
        x[3 + j] = (0.3 + 0.5 * rng.uniform()) * (1 if side else -1)
        x[j] = end - 2 * lim.dt * x[3 + j] * rng.uniform(0.5, 1.5)
    return np.clip(x, lo, hi)


def _command(ll, x, rng, beyond=False):
    """A command v that a control inside the bounds realises (integrator model: c = v - H a),
    or (``beyond``) one 3x beyond the bounds' reach."""
    X, c0, *_ = ll.evaluate(np.zeros(2), x)
    return X @ rng.uniform(-2, 2, 4) * (3 if beyond else 1) - c0


def test_every_limited_qp_step_satisfies_kkt_and_the_limits(rng):
    """The controller's steps near the bounds of a second-order plant: every step is exact
    (KKT with the limit rows) or a documented fallback; the next velocity and the position
    after two steps stay inside their bounds whenever the step kept the limits (mode >= 0)."""
    ll = _limited_controller()
    pr, lim = ll.problem, ll.limits
    counts = {"qp": 0, "rows": 0, "hard": 0, "penalised": 0}
    for k in range(300):
        x = _inside(lim, rng)
        v = _command(ll, x, rng, k % 3 == 0)
        s = ll.step(v, x)
        E, l, h = ll.limit_rows(x)
        X, c, W, d, _, _ = ll.evaluate(v, x)
        if s.fallback is None:
            assert s.mode == 1 and s.form == "qp"
            r = kkt_residuals(X, c, W, d, ll.lb, ll.ub, s.u, s.duals, (E, l, h))
            scale = 1 + np.abs(s.duals).max()
            assert r["stationarity"] < 1e-9 * scale and r["primal_eq"] < 1e-9 and r["dual_sign"] == 0
            assert r["primal_bounds"] < 1e-8 and r["complementarity"] < 1e-9 * scale
            counts["qp"] += 1
            counts["rows"] += int(s.rows_lower.any() or s.rows_upper.any())
        elif s.mode == 0:
            assert s.fallback == "qp infeasible; eq. 15, state limits hard" and s.form == "penalty"
            counts["hard"] += 1
        else:
            assert s.mode == -1 and s.fallback.startswith("qp infeasible; eq. 15, state limits penalised")
            counts["penalised"] += 1
        assert np.all(s.u >= ll.lb) and np.all(s.u <= ll.ub)
        if s.mode >= 0:
            Eu = E @ s.u
            assert np.all(Eu >= l - 1e-6 * (1 + np.abs(l))) and np.all(Eu <= h + 1e-6 * (1 + np.abs(h)))
            x1 = np.array(pr.F(x, s.u, pr.p)).ravel()
            x2 = np.array(pr.F(x1, np.zeros(4), pr.p)).ravel()
            tol = 1e-9
            assert np.all(x1[3:] >= lim.x_lb[3:] - tol) and np.all(x1[3:] <= lim.x_ub[3:] + tol)
            assert np.all(x2[:3] >= lim.x_lb[:3] - tol) and np.all(x2[:3] <= lim.x_ub[:3] + tol)
    assert counts["qp"] >= 120 and counts["rows"] >= 25 and counts["hard"] >= 30, counts


def test_limits_infeasible_alone_are_penalised():
    """A velocity 0.5 rad/s beyond its limit that the torques (|u| <= 2) cannot bring back in
    one step: the limits are infeasible with the control bounds alone, the step is eq. 15 with
    the rows penalised (mode -1), and it brakes that joint as hard as the bounds allow."""
    ll = _limited_controller()
    x = np.array([0.0, 0.0, 0.0, 1.5, 0.0, 0.0])
    s = ll.step(np.zeros(2), x)
    E, l, h = ll.limit_rows(x)
    assert h[0] < -2 * np.abs(E[0]).sum()        # qd_0 + dt qdd_0 <= 1 needs more than |u| <= 2 gives
    assert s.mode == -1 and s.form == "penalty" and s.fallback == "qp infeasible; eq. 15, state limits penalised"
    assert s.rows_upper[0] and not s.rows_upper[1:].any()
    # the penalised row's violation is the least the box allows: min E_0 u over |u| <= 2
    best = -2 * np.abs(E[0]).sum()
    assert E[0] @ s.u - best < 1e-3 * abs(best)


def test_sensitivity_with_active_limit_rows_matches_finite_differences(rng):
    """du/dv and du/dx with the active limit rows (and bounds) held fixed vs central
    differences of the step, on eq. 7 and on the eq. 15 fallback with hard rows."""
    ll = _limited_controller(clarabel=TIGHT_QP)
    sens = LowLevelSensitivity(ll)
    seen = {1: 0, 0: 0}
    for k in range(300):
        x = _inside(ll.limits, rng)
        v = _command(ll, x, rng, k % 2 == 0)
        s = ll.step(v, x)
        if s.mode < 0 or not (s.rows_lower.any() or s.rows_upper.any()) or seen[s.mode] >= 6:
            continue
        S = sens(v, x, s)
        hh = 1e-6 if s.mode == 1 else 1e-4      # eq. 15's solution is exact to ~1e-8 (its penalty 1e6)
        steps = [(ll.step(v + hh * e, x), ll.step(v - hh * e, x)) for e in np.eye(2)]
        steps_x = [(ll.step(v, x + hh * e), ll.step(v, x - hh * e)) for e in np.eye(6)]
        same = all((p.rows_lower == s.rows_lower).all() and (p.rows_upper == s.rows_upper).all()
                   and (p.active_lower == s.active_lower).all() and (p.active_upper == s.active_upper).all()
                   and p.mode == s.mode for pair in steps + steps_x for p in pair)
        if not same:
            continue
        dv = np.column_stack([(a.u - b.u) / (2 * hh) for a, b in steps])
        dx = np.column_stack([(a.u - b.u) / (2 * hh) for a, b in steps_x])
        scale = (1 + np.abs(dx).max() + np.abs(dv).max()) * (1e-6 if s.mode == 1 else 1e-4)
        np.testing.assert_allclose(S.du_dv, dv, atol=scale)
        np.testing.assert_allclose(S.du_dx, dx, atol=scale)
        np.testing.assert_array_equal(S.active_rows, s.rows_lower | s.rows_upper)
        assert np.all(S.du_dv[S.active] == 0) and np.all(S.du_dx[S.active] == 0)
        seen[s.mode] += 1
    assert seen[1] >= 6 and seen[0] >= 3, seen


def test_no_finite_state_bound_is_the_unlimited_low_level_to_the_bit(rng):
    """Bounds that are all infinite (or state_bounds None) give no rows: every step is the
    low level without state limits, to the bit."""
    pl, task, cost = nonlinear_plant(bounded=True)
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=10, x0=np.full(10, 0.1))
    model = hocp.HighLevelModel.integrator(task)
    base = hocp.LowLevelController(prob, model, form="qp")
    inf = np.full(10, np.inf)
    for sb in (None, "none", (-inf, inf)):
        ll = hocp.LowLevelController(prob, model, form="qp", state_bounds=sb)
        assert ll.limits is None and ll.n_limits == 0
        for _ in range(5):
            x, v = rng.uniform(-1, 1, 10), rng.standard_normal(2)
            a, b = base.step(v, x), ll.step(v, x)
            assert np.array_equal(a.u, b.u) and a.rows_lower is None and b.rows_lower is None


def test_state_bounds_option_is_checked_and_saved():
    pl, task, cost, bounds = _second_order()
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=20, x0=np.zeros(6))
    model = hocp.HighLevelModel.integrator(task)
    with pytest.raises(ValueError, match="state_bounds"):
        hocp.LowLevelController(prob, model, form="qp", state_bounds="sometimes")
    with pytest.raises(ValueError, match="form='qp'"):
        hocp.LowLevelController(prob, model, form="explicit", state_bounds=bounds)
    with pytest.raises(hocp.DimensionError):
        hocp.LowLevelController(prob, model, form="qp", state_bounds=(np.zeros(3), np.ones(3)))
    assert hocp.LowLevelController(prob, model, form="qp").limits is None      # a Plant has no x_lb
    ll = hocp.LowLevelController(prob, model, form="qp", state_bounds=bounds)
    again = hocp.LowLevelController(prob, model, **yaml.safe_load(yaml.safe_dump(ll.settings)))
    np.testing.assert_array_equal(again.limits.x_lb, bounds[0])
    np.testing.assert_array_equal(again.limits.x_ub, bounds[1])
    with pytest.raises(ValueError, match="limit_rows"):
        ll.solve(*ll.evaluate(np.zeros(2), np.zeros(6))[:4])


# --- the 7-joint URDF arm of problems/arm7_reach.yaml ------------------------------------------

@pytest.fixture(scope="module")
def arm7():
    pytest.importorskip("adam")
    from hocp.spec import load_study
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    study = load_study(root / ARM7, ["targets=[{tx: 0.577, ty: 0.2, tz: 0.404}]"])
    return study


def test_spec_state_bounds(arm7):
    from hocp.spec import load_study
    from pathlib import Path
    pr = arm7.problems[0]
    ll = hocp.LowLevelController(pr, arm7.models[0], **arm7.lowlevel)
    assert ll.limits is not None and ll.limits.n == 7 and ll.limits.kinds == ("one- and two-step",) * 7
    root = Path(__file__).resolve().parents[2]
    off = load_study(root / ARM7, ["task.lowlevel.state_bounds=none"])
    assert hocp.LowLevelController(off.problems[0], off.models[0], **off.lowlevel).limits is None
    with pytest.raises(SpecError) as err:
        load_study(root / ARM7, ["task.lowlevel.state_bounds=sometimes"])
    assert err.value.path == "task.lowlevel.state_bounds"


def test_urdf_arm_keeps_its_velocity_limits_with_the_rows(arm7):
    """The reduced-LQ hierarchy on the 7-joint arm reaching 0.2 m in 0.5 s: without the limit
    rows joints reach ~1.5x their URDF velocity limits (the low level
    knows only the torque bounds); with them every joint velocity and angle stays inside.
    (Over the spec's four targets, hier_lq reached 1.95x and 0.39 rad outside a range.)"""
    pr = arm7.problems[0]
    plant = pr.plant
    vmax = plant.x_ub[7:]
    out = {}
    for sb in (None, "auto"):
        ll = hocp.LowLevelController(pr, arm7.models[0], **{**arm7.lowlevel, "state_bounds": sb})
        ctrl = hocp.design_reduced_lq(ll)
        ro = hocp.simulate(pr, ctrl)
        x = ro.x[0]
        out[sb] = (np.abs(x[:, 7:]).max(axis=0) / vmax,
                   np.maximum(np.maximum(plant.x_lb[:7] - x[:, :7], x[:, :7] - plant.x_ub[:7]), 0).max(),
                   ro.diagnostics["fallbacks"])
    ratio, outside, _ = out[None]
    assert ratio.max() > 1.3                             # measured 1.53x (joint 2)
    ratio, outside, fallbacks = out["auto"]
    assert ratio.max() <= 1 + 1e-9 and outside <= 1e-9, (ratio, outside, fallbacks)


def test_compiled_rollout_with_limit_rows_equals_the_stepwise_one(arm7):
    """The compiled closed loop (the active-set QP with the limit rows inside one CasADi
    Function) and the stepwise one (Clarabel and the exact solve) give the same trajectory,
    with many limit rows active and eq. 15 steps with hard limits, warm or cold."""
    from hocp.highlevel.trajopt import HighLevelTrajOpt
    pr = arm7.problems[0]
    ll = hocp.LowLevelController(pr, arm7.models[0], **arm7.lowlevel)
    fast, slow = HighLevelTrajOpt(ll), HighLevelTrajOpt(ll, compiled=False)
    rng = np.random.default_rng(1)
    modes = set()
    n_rows = 0
    for scale in (3.0, 10.0):
        v = scale * rng.standard_normal((pr.steps, 3))
        b = slow.rollout(v)
        for warm in (None, (b.lo, b.up)):
            a = fast.rollout(v, warm=warm)
            np.testing.assert_allclose(a.x, b.x, rtol=1e-8, atol=1e-8)
            np.testing.assert_allclose(a.u, b.u, rtol=1e-8, atol=1e-6)
            assert (a.lo == b.lo).all() and (a.up == b.up).all() and (a.mode == b.mode).all()
        modes |= set(b.mode.tolist())
        n_rows += int((b.lo[:, 7:] | b.up[:, 7:]).any(axis=1).sum())
        assert (np.abs(b.x[:, 7:]) <= pr.plant.x_ub[7:] * (1 + 1e-9)).all()
    assert modes == {0.0, 1.0} and n_rows >= 20
    assert fast.rollout_counts["stepwise"] == 0
    D = fast.plant.derivatives(b)                         # the derivatives take the rows' sets
    assert np.isfinite(D["A"]).all() and np.isfinite(D["B"]).all()
