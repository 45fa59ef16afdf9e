"""Derivation (Section 3.2): T(dt A), a~, B~, H, A — against analytic results, a dense
reference (scipy expm of [[X, I], [0, 0]]) and finite differences."""
import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sl

import hocp
from hocp.derive import phi1, phi1_sx, squarings_for
from conftest import nonlinear_plant, point_mass_problem


def dense_T(X):
    n = X.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:] = X, np.eye(n)
    return sl.expm(M)[:n, n:]


def test_point_mass_T_and_HB_tilde():
    """Section 3.2: T(dt A) = [[1, dt/2], [0, 1]], B~ = [dt/2; 1], H B~ = dt/2, H B = 0."""
    for dt in (0.001, 0.01, 0.1):
        prob = point_mass_problem(dt=dt)
        d = hocp.Derivation(prob.task, dt).at([0.3, -0.7], prob.p)
        np.testing.assert_allclose(d["T"], [[1, dt / 2], [0, 1]], atol=1e-15)
        np.testing.assert_allclose(d["B_tilde"], [[dt / 2], [1]], atol=1e-15)
        np.testing.assert_allclose(d["HB_tilde"], [[dt / 2]], atol=1e-15)
        np.testing.assert_allclose(d["HB"], [[0.0]], atol=0)


def test_compatibility_report_auto_uses_predictive_for_point_mass():
    prob = point_mass_problem()
    der = hocp.Derivation(prob.task, prob.dt)
    rep = der.compatibility(prob.x0, prob.p, "auto")
    assert (rep.rank_HB, rep.rank_HB_tilde, rep.predictive, rep.compatible) == (0, 1, True, True)
    assert not der.compatibility(prob.x0, prob.p, "never").compatible
    with pytest.raises(ValueError, match="predictive"):
        der.compatibility(prob.x0, prob.p, "sometimes")


def _cases(rng):
    for norm in (1e-9, 1e-3, 0.3, 1.0, 4.0, 15.0, 50.0):
        for n in (1, 2, 5, 10):
            X = rng.standard_normal((n, n))
            yield "random", X * norm / np.linalg.norm(X, 2)
            Xs = X.copy()
            Xs[:, 0] = 0.0                                  # singular
            yield "singular", Xs * norm / max(np.linalg.norm(Xs, 2), 1e-300)
            Q = rng.standard_normal((n, n))
            St = -(Q @ Q.T + 1e-3 * np.eye(n))               # stiff, negative definite
            yield "stiff", St * norm / np.linalg.norm(St, 2)
    yield "nilpotent", np.array([[0.0, 1.0], [0.0, 0.0]])
    yield "zero", np.zeros((3, 3))


def test_T_matches_dense_reference(rng):
    worst = {}
    for kind, X in _cases(rng):
        ref = dense_T(X)
        for name, val in (("numeric", phi1(X)),
                          ("casadi", np.array(ca.Function("T", [S := ca.SX.sym("X", *X.shape)],
                                                          [phi1_sx(S, squarings_for(np.abs(X).sum(0).max()))])(X)))):
            err = np.linalg.norm(val - ref) / np.linalg.norm(ref)
            worst[(kind, name)] = max(worst.get((kind, name), 0.0), err)
    assert max(worst.values()) < 1e-10, worst


def test_T_singular_matches_limit_of_eq23():
    """Eq. 23 with large n converges to T for singular X (the paper's numerical remark)."""
    X = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]) * 0.7
    def T_n(n):
        # T(X, n) = 1/n sum_{k<n} (I + X/n)^k: top-right block of [[I + X/n, I], [0, I]]^n
        M = np.block([[np.eye(3) + X / n, np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
        return np.linalg.matrix_power(M, n)[:3, 3:] / n

    errs = [np.abs(T_n(n) - phi1(X)).max() for n in (1000, 10000, 100000)]
    assert errs[2] < 5e-6
    np.testing.assert_allclose(errs[0] / errs[1], 10.0, rtol=0.05)   # O(1/n) convergence
    np.testing.assert_allclose(errs[1] / errs[2], 10.0, rtol=0.05)


def test_H_and_A_match_finite_differences(rng):
    pl, task, _ = nonlinear_plant()
    der = hocp.Derivation(task, 0.01)
    p = pl.sym.param_vector()
    x = rng.standard_normal(pl.n_x) * 0.5
    eps = 1e-6
    H_fd = np.column_stack([(np.array(task.h(x + eps * e, p)) - np.array(task.h(x - eps * e, p))).ravel() / (2 * eps)
                            for e in np.eye(pl.n_x)])
    A_fd = np.column_stack([(np.array(pl.a(x + eps * e, p)) - np.array(pl.a(x - eps * e, p))).ravel() / (2 * eps)
                            for e in np.eye(pl.n_x)])
    d = der.at(x, p)
    np.testing.assert_allclose(d["H"], H_fd, atol=1e-8)
    np.testing.assert_allclose(d["A"], A_fd, atol=1e-8)
    np.testing.assert_allclose(d["Ha"], d["H"] @ np.array(pl.a(x, p)), atol=1e-12)
    np.testing.assert_allclose(d["T"], phi1(0.01 * d["A"]), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(d["a_tilde"], d["T"] @ np.array(pl.a(x, p)), atol=1e-12)


def test_T_is_differentiable_by_casadi(rng):
    """d/dx of H B~(x) from CasADi's AD equals finite differences."""
    pl, task, _ = nonlinear_plant()
    der = hocp.Derivation(task, 0.05)
    x, p = pl.sym.x, pl.sym.p
    J = ca.Function("J", [x, p], [ca.jacobian(ca.vec(der.HB_tilde_expr), x)])
    f = ca.Function("f", [x, p], [ca.vec(der.HB_tilde_expr)])
    x0 = rng.standard_normal(pl.n_x) * 0.5
    p0 = pl.sym.param_vector()
    eps = 1e-6
    fd = np.column_stack([(np.array(f(x0 + eps * e, p0)) - np.array(f(x0 - eps * e, p0))).ravel() / (2 * eps)
                          for e in np.eye(pl.n_x)])
    np.testing.assert_allclose(np.array(J(x0, p0)), fd, atol=1e-7)


def test_non_finite_derivation_is_a_model_error():
    """h = sqrt(x1) is finite at x1 = 0 but H = dh/dx is not: numeric() names the part."""
    from hocp.errors import ModelError
    S = hocp.symbols(["x1", "x2"], ["u"])
    pl = hocp.Plant(S, ca.vertcat(S["x2"], 0), ca.vertcat(0, 1))
    task = hocp.Task(pl, ca.sqrt(S["x1"]))
    d = hocp.Derivation(task, 0.01)
    assert np.isfinite(d.numeric([1.0, 0.0])["HB_tilde"]).all()
    with pytest.raises(ModelError, match=r"task H = dh/dx: not finite at x = \[0.0, 0.0\]"):
        d.numeric([0.0, 0.0])
