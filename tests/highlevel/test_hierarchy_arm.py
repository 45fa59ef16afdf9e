"""The hierarchy on the six-muscle arm (Section 5.2): the exact low-level QP, the compiled
closed loop against its stepwise twin, build once / solve many, the recruitment potential,
the implied rows of y = [p; pd], the compiled backward pass and C code generation.

Independent references: an enumeration of every active set of the 6-control QP (exact KKT
solves), the QP's KKT conditions, the numpy backward pass, the CasADi VM."""

import casadi as ca
import numpy as np
import pytest

import hocp
from hocp import _codegen
from hocp.highlevel.ilqr import CompiledBackward, backward_pass
from hocp.highlevel.trajopt import HighLevelTrajOpt
from hocp.lowlevel import kkt_residuals
from hocp.lowlevel.active_set import qp_solve
from hocp.optimal import OptimalControl
from hocp.studies import STUDIES, fig6

from conftest import enumerate_qp

SMALL = {"n_targets": 2, "dt": 0.02, "rollouts": 8}


@pytest.fixture(scope="module")
def arm():
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    o.update(SMALL)
    setup = fig6.reaching_setup(o)
    lls = {}
    for key in fig6.HIERARCHIES:
        pr = fig6._problem(setup, key, setup["targets"][0])
        lls[key] = hocp.LowLevelController(pr, hocp.HighLevelModel.implicit_model(pr.task, fig6._G(key, o)),
                                           form="qp", predictive="always")
    return o, setup, lls


def _arm_points(ll, n=40, seed=0):
    """States near the arm's reaches and hand-space commands of the size the optimiser uses."""
    rng = np.random.default_rng(seed)
    x0 = ll.problem.x0
    for _ in range(n):
        x = x0 + np.concatenate([0.2 * rng.standard_normal(2), rng.standard_normal(2), np.zeros(6)])
        x[4:] = rng.uniform(0.005, 0.6, 6)
        yield x, rng.standard_normal(ll.n_v) * rng.choice([0.03, 0.1, 0.3, 1.0])


def test_every_arm_qp_is_exact_against_an_enumeration_of_active_sets(arm):
    """Issue 10: on the arm's poorly scaled QP (objectives 1e-7..1e-5) Clarabel's default
    tolerances stopped ~1e-3 inside the bounds. The low level now polishes Clarabel's active set
    with an exact solve: every feasible QP step equals the enumerated minimiser to 1e-8, and its
    KKT residuals are at round-off relative to the problem's scale."""
    _, _, lls = arm
    checked = 0
    for key, ll in lls.items():
        for x, v in _arm_points(ll):
            X, c, W, d, _, _ = ll.evaluate(v, x)
            s = ll.solve(X, c, W, d)
            ref = enumerate_qp(X, c, W, d, ll.lb, ll.ub)
            if ref is None:          # infeasible: the documented eq. 15 fallback
                assert s.fallback is not None and s.form == "penalty"
                continue
            assert s.fallback is None and s.form == "qp"
            np.testing.assert_allclose(s.u, ref, atol=1e-8)
            r = kkt_residuals(X, c, W, d, ll.lb, ll.ub, s.u, s.duals)
            w = np.trace(W) / 6
            assert r["stationarity"] <= 1e-9 * w and r["primal_eq"] <= 1e-9 * (1 + np.abs(c).max())
            assert r["primal_bounds"] == 0 and r["dual_sign"] <= 1e-12 * w
            assert r["complementarity"] <= 1e-12 * w
            checked += 1
    assert checked >= 40


def test_active_set_method_from_the_right_set_is_one_solve():
    """The polish: started from the minimiser's active set the active-set method stops after
    one solve, at the minimiser (random QPs of the arm's shape and scale)."""
    rng = np.random.default_rng(3)
    lb, ub = np.zeros(6), np.ones(6)
    done = 0
    while done < 20:
        X = rng.standard_normal((2, 6)) * 10 ** rng.uniform(-3, 1)
        W = np.diag(10 ** rng.uniform(-6, -4, 6))
        d = -W @ rng.uniform(0, 0.3, 6)
        c = X @ rng.uniform(-0.3, 1.2, 6)
        ref = enumerate_qp(X, c, W, d, lb, ub)
        if ref is None:
            continue
        r = qp_solve(X, c, W, d, lb, ub, ref <= 1e-12, ref >= 1 - 1e-12)
        assert r.converged and r.iterations == 1
        np.testing.assert_allclose(r.u, ref, atol=1e-9)
        done += 1


def test_compiled_closed_loop_equals_the_clarabel_rollout(arm):
    """The compiled rollout (active-set QP inside one CasADi Function) and the stepwise one
    (Clarabel + polish at every step) give the same trajectory, with feedback terms."""
    _, _, lls = arm
    rng = np.random.default_rng(1)
    for key, ll in lls.items():
        fast, slow = HighLevelTrajOpt(ll), HighLevelTrajOpt(ll, compiled=False)
        N, n_v = ll.problem.steps, ll.n_v
        v = 0.5 * rng.standard_normal((N, n_v))
        ref = slow.rollout(v)
        K = 0.05 * rng.standard_normal((N, n_v, 10))
        for args in ((v,), (v, ref.x, rng.standard_normal((N, n_v)), K, 0.5)):
            a, b = fast.rollout(*args), slow.rollout(*args)
            for f in ("x", "u", "v"):
                np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-8, atol=1e-10)
            assert (a.lo == b.lo).all() and (a.up == b.up).all()
        assert fast.rollout_counts["compiled"] == 2 and fast.rollout_counts["stepwise"] == 0


def test_study_verifies_the_compiled_trajectories_against_clarabel():
    """Every step of each hierarchy's designed trajectory is replayed with the stepwise low
    level (Clarabel) in the study; the largest deviation is reported and is at round-off."""
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    o.update(n_targets=1, dt=0.025, rollouts=2, tuning_rollouts=2, warm_start_check=False, figures=False)
    s = fig6.run(o).study
    for key in fig6.HIERARCHIES:
        assert s["lowlevel"][key]["compiled_vs_clarabel_max_du"] < 1e-8


def test_implied_rows_and_recruitment_potential(arm):
    """y = [p; pd]: the position rows are implied (p' = pd) and left out; y = p keeps both.
    The recruitment potential's term is d_j = -a_min^2 W_jj / a_j through B~ (eq. 12):
    checked against the formula with B~ from the derivation."""
    _, _, lls = arm
    assert lls["y_p_pd"].rows == (2, 3) and lls["y_p"].rows == (0, 1)
    ll = lls["y_p"]
    assert ll.recruitment == 0.01 and [j for j, _, _ in ll.activations] == list(range(4, 10))
    x = ll.problem.x0.copy()
    x[4:] = [0.02, 0.05, 0.1, 0.2, 0.3, 0.4]
    _, _, W, d, _, _ = ll.evaluate(np.zeros(2), x)
    Bt = ll.derivation.at(x, ll.p)["B_tilde"]
    grad = np.zeros(10)
    grad[4:] = -0.01 ** 2 * 0.05 * np.diag(W) / x[4:]
    np.testing.assert_allclose(d, Bt.T @ grad, rtol=1e-12)
    off = hocp.LowLevelController(ll.problem, ll.model, form="qp", predictive="always", recruitment=None)
    assert off.recruitment is None and np.abs(off.evaluate(np.zeros(2), x)[3]).max() == 0


def test_build_once_solve_many_gives_the_fresh_results(arm):
    """bind(): the NLP, the low level and the augmented plant built for target 0 and bound to
    target 1 give what objects built for target 1 give."""
    o, setup, lls = arm
    pr1 = fig6._problem(setup, "y_p", setup["targets"][1])
    ocp0 = OptimalControl(fig6._problem(setup, "y_p", setup["targets"][0]), ipopt={"obj_scaling_factor": 0.1 / o["r"]})
    a, b = ocp0.bind(pr1).solve(None), OptimalControl(pr1, ipopt={"obj_scaling_factor": 0.1 / o["r"]}).solve(None)
    np.testing.assert_allclose(a.u, b.u, atol=1e-10)
    ll0 = lls["y_p"]
    opt0 = HighLevelTrajOpt(ll0)
    ll1, fresh = ll0.bind(pr1), hocp.LowLevelController(pr1, hocp.HighLevelModel.implicit_model(pr1.task), form="qp",
                                                         predictive="always")
    v = 0.3 * np.ones((pr1.steps, 2))
    ra = HighLevelTrajOpt(ll1, augmented=opt0.plant).rollout(v)
    rb = HighLevelTrajOpt(fresh).rollout(v)
    np.testing.assert_allclose(ra.x, rb.x, atol=1e-12)
    assert ra.J == pytest.approx(rb.J, rel=1e-12)
    with pytest.raises(hocp.DimensionError, match="share the plant"):
        ll0.bind(fig6._problem(setup, "y_p_pd", setup["targets"][1]))


def _random_derivatives(rng, N=7, n_x=5, n_u=3, n_v=2):
    D = {"A": rng.standard_normal((N, n_x, n_x)) * 0.3 + np.eye(n_x), "B": rng.standard_normal((N, n_x, n_v)),
         "Fu": rng.standard_normal((N, n_x, n_u)), "Sv": rng.standard_normal((N, n_u, n_v)),
         "Sx": rng.standard_normal((N, n_u, n_x)), "lx": rng.standard_normal((N, n_x)),
         "lv": rng.standard_normal((N, n_v)), "px": rng.standard_normal(n_x)}
    M = rng.standard_normal((N, n_x, n_x))
    D["lxx"] = M @ M.transpose(0, 2, 1)
    M = rng.standard_normal((N, n_v, n_v))
    D["lvv"] = M @ M.transpose(0, 2, 1) + np.eye(n_v)
    D["lvx"] = 0.1 * rng.standard_normal((N, n_v, n_x))
    M = rng.standard_normal((n_x, n_x))
    D["pxx"] = M @ M.T
    return D


def test_compiled_backward_pass_equals_numpy():
    from hocp._fast import FastFunction
    rng = np.random.default_rng(0)
    D = _random_derivatives(rng)
    cb = CompiledBackward(5, 3, 2, 7, FastFunction)
    ub = rng.uniform(0, 1, (7, 3))
    hg = (rng.uniform(0, 1, (7, 3)), rng.normal(0, 1, (7, 3)))     # the clipped-noise form (h, g)
    for mu, sig, u, nz in ((0.0, 0.0, None, None), (0.1, 0.7, None, None), (0.0, 0.7, ub, None), (0.0, 0.0, None, hg)):
        a, b = backward_pass(D, mu, sig, u, noise=nz), cb(D, mu, sig, u, noise=nz)
        for x, y in zip(a[:2], b[:2]):
            np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(a[2], b[2], rtol=1e-10)
        np.testing.assert_allclose(a[3], b[3], rtol=1e-10, atol=1e-12)
    bad = dict(D)
    bad["lvv"] = -np.ones_like(D["lvv"]) * 10
    assert backward_pass(bad, 0.0) is None and cb(bad, 0.0) is None


def test_codegen_matches_the_vm_and_falls_back(tmp_path, monkeypatch):
    x = ca.SX.sym("x", 3)
    fn = ca.Function("cg_test", [x], [ca.sin(x) * ca.exp(x[0]) + ca.sumsqr(x)])
    monkeypatch.setenv("HOCP_CACHE_DIR", str(tmp_path))
    if _codegen.compiler() is not None:
        c = _codegen.compiled_function(fn)
        assert c is not fn and list(tmp_path.glob("cg_test_*.so"))
        np.testing.assert_allclose(np.array(c([0.1, 0.2, 0.3])), np.array(fn([0.1, 0.2, 0.3])), rtol=1e-15)
    monkeypatch.setattr(_codegen, "compiler", lambda: None)
    with pytest.warns(UserWarning, match="no C compiler"):
        assert _codegen.compiled_function(fn) is fn


def test_compiled_monte_carlo_equals_simulate(arm):
    """The compiled noisy closed loop (used to choose gains) gives hocp.simulate's costs on the
    same draws, rollout by rollout: compiled where every step checks out, stepwise otherwise."""
    from hocp.highlevel.montecarlo import noisy_cost_stepwise, noisy_costs
    _, _, lls = arm
    ll = lls["y_p_pd"]
    opt = HighLevelTrajOpt(ll)
    res = opt.solve()
    R, N = 12, ll.problem.steps
    eps = np.random.default_rng(5).standard_normal((R, N, 6))
    J, good = noisy_costs(opt.plant, res.policy, 1.0, eps)
    ro = hocp.simulate(ll.problem, opt.controller(res), sigma=1.0, rollouts=R, rng=np.random.default_rng(5))
    assert good.sum() >= R // 3
    np.testing.assert_allclose(J[good], ro.cost_total[good], rtol=1e-9)
    for r in np.nonzero(~good)[0][:2]:
        assert noisy_cost_stepwise(opt.plant, res.policy, 1.0, eps[r]) == pytest.approx(ro.cost_total[r], rel=1e-12)


#: a step of Figure 6's y = [p; pd] hierarchy under 100% noise (target 0) whose bounded QP is
#: feasible near its limit: the compiled active-set iteration cycles from the warm and the cold
#: start; Clarabel and the polish (the stepwise reference) solve it
_EDGE_QP = dict(
    X=[[-0.14065120531654335, 1.2934069553203578e-05, -0.004711424873809012, 0.02697416552971006, -1.7802321479506171, 0.34892018609903364], [0.2800147748724775, -2.5749730092780625e-05, -0.005804384068284665, 0.033231648779181895, -1.4292181664534929, 0.10245588128062144]],
    c=[-0.9614449419495097, -0.7689476727755654],
    W_diag=[0.00044, 0.00024000000000000003, 0.00036, 0.00028000000000000003, 0.0001, 0.0002],
    d=[-7.613025752231456e-06, -2.7554037037059146e-06, -4.505485565601084e-06, -2.930868747632731e-06, -1.807729696284909e-08, -1.4862171515462027e-07],
    lo=[0.0, 0.0, 0.0, 1.0, 0.0, 0.0], up=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def _compiled_qp(fallback_start: bool) -> ca.Function:
    from hocp.lowlevel.active_set import qp_solve_sx
    X, c, W, d = ca.SX.sym("X", 2, 6), ca.SX.sym("c", 2), ca.SX.sym("W", 6, 6), ca.SX.sym("d", 6)
    lo, up = ca.SX.sym("lo", 6), ca.SX.sym("up", 6)
    out = qp_solve_sx(X, c, W, d, np.zeros(6), np.ones(6), lo, up, fallback_start=fallback_start)
    return ca.Function("qp", [X, c, W, d, lo, up], list(out))


def test_the_fallback_start_settles_a_qp_on_which_the_iteration_cycles(arm):
    """qp_solve_sx(fallback_start=True), used by the noisy Monte Carlo of the gain tuning: on
    the recorded edge QP the solve without it checks out nowhere (ok 0: the rollout would go to
    the stepwise reference); with it the solve is eq. 7's minimiser, equal to an enumeration of
    every active set and to the stepwise low level (Clarabel and the polish). On random QPs of
    the arm's shape, feasible and infeasible, every output equals the solve without it to the
    bit wherever that one checked out."""
    q = _EDGE_QP
    args = (np.array(q["X"]), np.array(q["c"]), np.diag(q["W_diag"]), np.array(q["d"]), np.array(q["lo"]),
            np.array(q["up"]))
    old, new = _compiled_qp(False), _compiled_qp(True)
    assert float(old(*args)[4]) == 0.0
    u, lo, up, mode, ok = (np.array(v, float).ravel() for v in new(*args))
    assert ok[0] == 1.0 and mode[0] == 1.0
    ref = enumerate_qp(*args[:4], np.zeros(6), np.ones(6))
    np.testing.assert_allclose(u, ref, atol=1e-9)
    s = arm[2]["y_p_pd"].solve(*args[:4])           # the stepwise low level of the arm (bounds [0, 1])
    assert s.form == "qp" and s.fallback is None
    np.testing.assert_allclose(u, s.u, atol=1e-9)
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(300):
        X = rng.standard_normal((2, 6)) * 10 ** rng.uniform(-2, 0.5)
        W = np.diag(10 ** rng.uniform(-4.5, -3.5, 6))
        dd = -W @ rng.uniform(0, 0.05, 6)
        c = X @ rng.uniform(-0.2, 1.1, 6)
        lo0 = (rng.uniform(size=6) < 0.2).astype(float)
        a, b = old(X, c, W, dd, lo0, 0 * lo0), new(X, c, W, dd, lo0, 0 * lo0)
        if float(a[4]):
            checked += 1
            for x, y in zip(a, b):
                assert np.array_equal(np.array(x), np.array(y))
    assert checked > 200


#: a step of the same hierarchy on target 7 whose QP is clearly infeasible: the eq. 15 fallback's
#: iteration does not settle from no active bound, but does from the warm start
_INFEASIBLE_QP = dict(
    X=[[-0.6398957893870759, 0.11665736305252446, -0.508696510555149, 0.1200017912947047, -0.1202766515264253, 0.5606888110794583], [0.655061223979947, -0.11942212512549334, -0.7598585719900137, 0.17925106203289454, -0.12016056241351386, 0.22027709428987707]],
    c=[0.9275192119169275, -0.8997504498425613],
    W_diag=[0.00044, 0.00024000000000000003, 0.00036, 0.00028000000000000003, 0.0001, 0.0002],
    d=[-2.8841706213119655e-06, -4.65114078007583e-08, -8.297439658809817e-08, -2.3789154700423396e-06, -9.046091995505118e-08, -1.1115864412988812e-07],
    lo=[1.0, 0.0, 0.0, 1.0, 1.0, 0.0], up=[0.0, 1.0, 0.0, 0.0, 0.0, 1.0])


def test_the_fallback_from_the_warm_start_settles_a_clearly_infeasible_qp(arm):
    """qp_solve_sx(fallback_start=True)'s last attempt: on the recorded infeasible QP the solve
    without it checks out nowhere; with it the answer is the eq. 15 fallback (mode 0), equal to
    the stepwise low level's (Clarabel on eq. 15 and the polish), which calls the QP infeasible."""
    q = _INFEASIBLE_QP
    args = (np.array(q["X"]), np.array(q["c"]), np.diag(q["W_diag"]), np.array(q["d"]), np.array(q["lo"]),
            np.array(q["up"]))
    assert float(_compiled_qp(False)(*args)[4]) == 0.0
    u, lo, up, mode, ok = (np.array(v, float).ravel() for v in _compiled_qp(True)(*args))
    assert ok[0] == 1.0 and mode[0] == 0.0
    s = arm[2]["y_p_pd"].solve(*args[:4])
    assert s.form == "penalty" and s.status == "infeasible" and s.mode == 0
    np.testing.assert_allclose(u, s.u, atol=1e-8)
