"""A plant written in YAML gives the same derived quantities and results as the same plant
declared through the Python API (point mass, nonlinear pendulum on a cart)."""
from pathlib import Path

import casadi as ca
import numpy as np

import hocp
from hocp.runner import run_study
from hocp.spec import load_study

GOOD = Path(__file__).parents[1] / "specs" / "good"
ROOT = Path(__file__).resolve().parents[2]


def cart_pendulum_python():
    S = hocp.symbols(["xc", "th", "dxc", "dth"], ["F"], {"M": 1.0, "m": 0.3, "l": 0.5, "g": 9.81, "target": 0.4})
    M, m, l, g = S["M"], S["m"], S["l"], S["g"]
    th, dth = S["th"], S["dth"]
    den = M + m * ca.sin(th) ** 2
    a = ca.vertcat(S["dxc"], dth, m * ca.sin(th) * (l * dth ** 2 + g * ca.cos(th)) / den,
                   (-m * l * dth ** 2 * ca.cos(th) * ca.sin(th) - (M + m) * g * ca.sin(th)) / (l * den))
    B = ca.vertcat(0, 0, 1 / den, -ca.cos(th) / (l * den))
    pl = hocp.Plant(S, a, B, u_lb=[-20], u_ub=[20])
    task = hocp.Task(pl, ca.vertcat(S["xc"] + l * ca.sin(th), S["dxc"] + l * ca.cos(th) * dth),
                     outputs=["tip", "tipv"])
    y = task.y
    cost = hocp.Cost(S, task=task, q_y=ca.if_else(S.t > 0.8, 1, 0) * (y[0] - S["target"]) ** 2,
                     terminal_y=50 * (y[0] - S["target"]) ** 2 + y[1] ** 2, R=0.01)
    return hocp.Problem(pl, task, cost, dt=0.01, steps=100, x0=[0, 0.1, 0, 0], integrator="rk4")


def _compare(py: hocp.Problem, ym: hocp.Problem, states):
    dp = hocp.Derivation(py.task, py.dt)
    dy = hocp.Derivation(ym.task, ym.dt)
    for x in states:
        a, b = dp.at(x, py.p), dy.at(x, ym.p)
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-13, atol=1e-14, err_msg=k)
        np.testing.assert_allclose(np.array(py.F(x, [0.7], py.p)), np.array(ym.F(x, [0.7], ym.p)), rtol=1e-14)


def test_cart_pendulum_yaml_equals_python():
    study = load_study(GOOD / "cart_pendulum.yaml")
    ym, py = study.problems[0], cart_pendulum_python()
    rng = np.random.default_rng(0)
    _compare(py, ym, [rng.uniform(-1, 1, 4) for _ in range(5)])
    # the same controller design and rollouts
    ll_py = hocp.LowLevelController(py, hocp.HighLevelModel.point_mass(py.task), form="qp")
    ro_py = hocp.simulate(py, hocp.design_reduced_lq(ll_py))
    res = run_study(study)
    ro_y = res.rollouts[0]["hierarchical"]
    np.testing.assert_allclose(ro_y.x, ro_py.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.summary["controllers"]["hierarchical"]["cost_total"],
                               ro_py.cost_total[0], rtol=1e-10)


def test_point_mass_custom_yaml_equals_builtin_and_python():
    custom = load_study(GOOD / "point_mass_custom.yaml")
    builtin = load_study(ROOT / "problems" / "point_mass.yaml")
    pm, pb = custom.problems[0], builtin.problems[0]
    _compare(pm, pb, [np.array([0.3, -0.2]), np.array([1.0, 2.0])])
    rc, rb = run_study(custom), run_study(builtin)
    for k in ("cost_total", "cost_control", "final_error"):
        np.testing.assert_allclose(rc.summary["controllers"]["hierarchical"][k],
                                   rb.summary["controllers"]["hier_p"][k], rtol=1e-12)
