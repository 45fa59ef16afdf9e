"""Modelling API: dimension checks, discretisation against analytic solutions, costs."""
import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sl

import hocp
from conftest import point_mass_problem


def test_dimension_errors_name_object_and_shape():
    S = hocp.symbols(["p", "v"], ["f"], {"m": 1.0})
    with pytest.raises(hocp.DimensionError, match=r"plant a\(x\): expected shape \(2, 1\), got \(3, 1\)"):
        hocp.Plant(S, ca.vertcat(S["v"], 0, 1), ca.vertcat(0, 1))
    with pytest.raises(hocp.DimensionError, match=r"plant B\(x\): expected shape \(2, 1\), got \(2, 2\)"):
        hocp.Plant(S, ca.vertcat(S["v"], 0), ca.SX.eye(2))
    with pytest.raises(hocp.DimensionError, match="u_lb > u_ub for control 'f'"):
        hocp.Plant(S, ca.vertcat(S["v"], 0), ca.vertcat(0, 1), u_lb=[1], u_ub=[0])
    with pytest.raises(hocp.DimensionError, match="depends on symbols not allowed here: f"):
        hocp.Plant(S, ca.vertcat(S["v"], S["f"]), ca.vertcat(0, 1))
    pl = hocp.Plant(S, ca.vertcat(S["v"], 0), ca.vertcat(0, 1 / S["m"]))
    with pytest.raises(hocp.DimensionError, match="task h"):
        hocp.Task(pl, ca.SX(0, 1))
    task = hocp.Task(pl, S["p"])
    with pytest.raises(hocp.DimensionError, match=r"cost R: diagonal needs 1 entries, got 2"):
        hocp.Cost(S, R=[1.0, 2.0])
    cost = hocp.Cost(S, task=task, R=-1.0)
    with pytest.raises(hocp.DimensionError, match="not positive definite"):
        hocp.Problem(pl, task, cost, dt=0.1, steps=10, x0=[0, 0])
    cost = hocp.Cost(S, task=task, R=1.0)
    with pytest.raises(hocp.DimensionError, match="x0: expected 2 entries, got 3"):
        hocp.Problem(pl, task, cost, dt=0.1, steps=10, x0=[0, 0, 0])
    with pytest.raises(hocp.DimensionError, match="dt"):
        hocp.Problem(pl, task, cost, dt=0.0, steps=10, x0=[0, 0])
    with pytest.raises(hocp.DimensionError, match="steps"):
        hocp.Problem(pl, task, cost, dt=0.1, steps=0, x0=[0, 0])
    with pytest.raises(hocp.DimensionError, match="declared twice"):
        hocp.symbols(["a", "a"], ["u"])


def test_plant_functions_and_parameters():
    prob = point_mass_problem()
    pl = prob.plant
    np.testing.assert_allclose(np.array(pl.a([1.0, 2.0], prob.p)).ravel(), [2.0, 0.0])
    p2 = pl.sym.param_vector({"mass": 4.0})
    np.testing.assert_allclose(np.array(pl.B([0, 0], p2)).ravel(), [0.0, 0.25])
    with pytest.raises(KeyError, match="unknown parameter 'mas'"):
        pl.sym.param_vector({"mas": 2})


@pytest.mark.parametrize("method,order", [("euler", 1), ("rk4", 4)])
def test_discretisation_converges_at_its_order(method, order):
    """Linear plant x' = A x + B u with constant u: exact step from the matrix exponential."""
    rng = np.random.default_rng(0)
    A = rng.standard_normal((3, 3))
    Bm = rng.standard_normal((3, 2))
    S = hocp.symbols(["a", "b", "c"], ["u", "w"])
    pl = hocp.Plant(S, ca.mtimes(ca.DM(A), S.x), ca.DM(Bm))
    x0, u = rng.standard_normal(3), rng.standard_normal(2)
    errs = []
    for dt in (0.02, 0.01):
        M = sl.expm(np.block([[A, Bm @ u[:, None]], [np.zeros((1, 4))]]) * dt)
        exact = M[:3, :3] @ x0 + M[:3, 3]
        F = hocp.discretize(pl, dt, method)
        errs.append(np.abs(np.array(F(x0, u, [])).ravel() - exact).max())
    np.testing.assert_allclose(np.log2(errs[0] / errs[1]), order + 1, atol=0.15)   # local error O(dt^(p+1))


def test_euler_is_eq16():
    prob = point_mass_problem(dt=0.1)
    x, u = np.array([1.0, 2.0]), np.array([3.0])
    np.testing.assert_allclose(np.array(prob.F(x, u, prob.p)).ravel(), x + 0.1 * np.array([2.0, 3.0]))
    with pytest.raises(ValueError, match="integrator"):
        hocp.discretize(prob.plant, 0.1, "midpoint")


def test_cost_breakdown_matches_hand_computation():
    prob = point_mass_problem(steps=3, dt=0.5, R=2.0, w=10.0)
    xs = np.array([[0, 0], [0.1, 0.2], [0.3, 0.4], [0.9, 1.0]])
    us = np.array([[1.0], [2.0], [-1.0]])
    c = prob.evaluate_cost(xs, us)
    assert c.state == 0.0
    np.testing.assert_allclose(c.control, 0.5 * sum(0.5 * 2.0 * u ** 2 for u in (1, 2, -1)))
    np.testing.assert_allclose(c.terminal, 10.0 * (0.9 - 1.0) ** 2)
    np.testing.assert_allclose(c.total, c.state + c.control + c.terminal)


def test_time_varying_state_cost_eq60():
    """s(t) = 1 for t > 0.4 and 0 before, as in eq. 60."""
    S = hocp.symbols(["p", "v"], ["f"])
    pl = hocp.Plant(S, ca.vertcat(S["v"], 0), ca.vertcat(0, 1))
    task = hocp.Task(pl, S["p"], outputs=["pos"])
    cost = hocp.Cost(S, task=task, q_y=ca.if_else(S.t > 0.4, 1, 0) * task.y[0] ** 2, R=1.0)
    prob = hocp.Problem(pl, task, cost, dt=0.1, steps=6, x0=[1.0, 0.0])
    xs = np.column_stack([np.ones(7), np.zeros(7)])
    c = prob.evaluate_cost(xs, np.zeros((6, 1)))
    np.testing.assert_allclose(c.state, 0.1 * 1)     # only t = 0.5 of t = 0 .. 0.5 (0.4 is not > 0.4)
