"""Section 5.1 comparison methods (hocp.baselines): exactness, closed forms, the noise study."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from hocp.baselines import (IMPEDANCE_READINGS, KINEMATIC, METHODS, achieved_acceleration,
                            energy_and_error, figure4_study, impedance,
                            impedance_weight_function, make_batch, sample_batch, torque)
from hocp.errors import DimensionError
from hocp.plants.manipulator import manipulator_expressions, manipulator_functions

SIZE = 400


def _relative(a, b):
    return np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)


@pytest.fixture(scope="module", params=[2, 3, 7])
def batch(request):
    return sample_batch(request.param, SIZE, np.random.default_rng(50 + request.param))


@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_achieves_pdd_star(batch, method):
    # Section 5.1: "both kinematic and dynamic methods achieved the desired end-effector
    # acceleration in the absence of noise" (kinematic ones with the Jdot qd compensation)
    pdd = achieved_acceleration(batch, torque(method, batch))
    assert _relative(pdd, batch.pdd_star).max() < 1e-8


@pytest.mark.parametrize("method", KINEMATIC)
def test_literal_velocity_step_misses_jdot_qd(batch, method):
    # pd*(D) = pd + D pdd*, qdd* = (qd*(D) - qd)/D gives J qdd* = pdd* exactly, so the
    # achieved acceleration J qdd + Jdot qd is pdd* + Jdot qd, for every D
    for delta in (0.01, 0.1):
        pdd = achieved_acceleration(batch, torque(method, batch, jdot="paper", delta=delta))
        target = batch.pdd_star + batch.Jdot_qd
        assert _relative(pdd, target).max() < 1e-8


def test_nonredundant_methods_coincide():
    # Figure 4(b): "in the nonredundant case (DOF = 2) all methods are identical"
    b = sample_batch(2, SIZE, np.random.default_rng(1))
    taus = [torque(m, b) for m in METHODS]
    scale = np.linalg.norm(taus[-1], axis=1, keepdims=True)
    for t in taus[:-1]:
        assert (np.abs(t - taus[-1]) / scale).max() < 1e-8


def test_hierarchical_is_the_minimum_norm_torque(batch):
    # eq. 53 minimises ||tau||^2 subject to J M^-1 (tau - n) = pdd* - Jdot qd
    e_h = np.sum(torque("hierarchical", batch) ** 2, axis=1)
    for m in METHODS:
        e = np.sum(torque(m, batch) ** 2, axis=1)
        assert np.all(e_h <= e * (1 + 1e-9))


def _pinv_W(J, W):
    """J_W^+ = W^-1 J^T (J W^-1 J^T)^-1 (eq. 10)."""
    WiJt = np.linalg.solve(W, J.T)
    return WiJt @ np.linalg.inv(J @ WiJt)


def test_dynamic_methods_match_eq54_per_sample(batch):
    tau_os, tau_h = torque("operational_space", batch), torque("hierarchical", batch)
    for i in range(0, SIZE, 37):
        M, n, J = batch.M[i], batch.bias[i], batch.J[i]
        c = batch.pdd_star[i] - batch.Jdot_qd[i]
        X = J @ np.linalg.inv(M)
        Xp = np.linalg.pinv(X)
        np.testing.assert_allclose(tau_os[i], M @ _pinv_W(J, M) @ c + n, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(tau_h[i], M @ _pinv_W(J, M @ M) @ c + Xp @ X @ n,
                                   rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("method,weight", [("moore_penrose", "I"),
                                           ("dynamically_consistent", "M")])
def test_kinematic_methods_are_the_weighted_pseudo_inverse(batch, method, weight):
    delta = 0.01
    tau = torque(method, batch, delta=delta)
    for i in range(0, SIZE, 41):
        M, n, J, qd = batch.M[i], batch.bias[i], batch.J[i], batch.qd[i]
        W = np.eye(batch.n) if weight == "I" else M
        target = J @ qd + delta * (batch.pdd_star[i] - batch.Jdot_qd[i])
        qd_star = _pinv_W(J, W) @ target
        np.testing.assert_allclose(tau[i], M @ (qd_star - qd) / delta + n, rtol=1e-6,
                                   atol=1e-8 * np.abs(tau[i]).max())


def test_impedance_weight_by_finite_differences():
    n = 4
    fns = manipulator_functions(n)
    q0 = np.array([0.2, -0.1, 0.4, 0.3])
    W = impedance_weight_function(fns, q0, "total")
    qs, qds = ca.SX.sym("q", n), ca.SX.sym("qd", n)
    J = ca.Function("J", [qs], [manipulator_expressions(n, qs, qds, fns.params)["J"]])

    def g(q):                                   # J^T f, f = (J^T)^+ (q0 - q)
        Jn = np.array(J(q))
        return Jn.T @ np.linalg.lstsq(Jn.T, q0 - q, rcond=None)[0]

    q, h = np.array([0.5, 1.0, -0.7, 0.9]), 1e-6
    dg = np.column_stack([(g(q + h * e) - g(q - h * e)) / (2 * h) for e in np.eye(n)])
    np.testing.assert_allclose(np.array(W(q)), np.eye(n) - dg, atol=1e-7)


def test_impedance_readings_give_the_same_torque():
    # W and W + J^T X have the same J_W^+, so differentiating f or holding it fixed agrees
    b = sample_batch(5, SIZE, np.random.default_rng(9))
    t_total, t_fixed = (impedance(b, impedance_reading=r) for r in IMPEDANCE_READINGS)
    Wt = np.array(impedance_weight_function(b.functions, None, "total")(b.q[0]))
    Wf = np.array(impedance_weight_function(b.functions, None, "fixed_force")(b.q[0]))
    assert np.abs(Wt - Wf).max() > 1e-3 and np.allclose(Wf, Wf.T)
    scale = np.linalg.norm(t_total, axis=1, keepdims=True)
    assert np.median(np.abs(t_total - t_fixed).max(axis=1) / scale[:, 0]) < 1e-10
    assert _relative(t_fixed, t_total).max() < 1e-6


def test_impedance_rest_pose_is_the_moore_penrose_solution():
    # at q = q0 the force f is 0 and W = I (plus a row-space term that does not matter)
    fns = manipulator_functions(4)
    rng = np.random.default_rng(3)
    q0 = np.array([0.3, 0.5, -0.4, 0.8])
    b = make_batch(fns, np.tile(q0, (20, 1)), rng.uniform(-1, 1, (20, 4)),
                   rng.uniform(-10, 10, (20, 2)))
    np.testing.assert_allclose(impedance(b, q0=q0), torque("moore_penrose", b),
                               rtol=1e-9, atol=1e-9)


def test_energy_and_error():
    b = sample_batch(4, SIZE, np.random.default_rng(4))
    clean = energy_and_error("hierarchical", b, 0.0, np.random.default_rng(0))
    np.testing.assert_allclose(clean.energy, np.sum(torque("hierarchical", b) ** 2, axis=1))
    assert clean.error.max() < 1e-8 * np.abs(b.pdd_star).max()
    r1 = energy_and_error("impedance", b, 0.1, np.random.default_rng(8))
    r2 = energy_and_error("impedance", b, 0.1, np.random.default_rng(8))
    np.testing.assert_array_equal(r1.error, r2.error)
    eps = np.random.default_rng(2).standard_normal((SIZE, 4))
    r = energy_and_error("operational_space", b, 0.1, eps=eps)
    tau = torque("operational_space", b)
    expected = np.linalg.norm(achieved_acceleration(b, tau * (1 + 0.1 * eps)) - b.pdd_star,
                              axis=1)
    np.testing.assert_allclose(r.error, expected, rtol=1e-9, atol=1e-12)
    lit = energy_and_error("moore_penrose", b, 0.0, eps=eps, jdot="paper")
    np.testing.assert_allclose(lit.residual, np.linalg.norm(b.Jdot_qd, axis=1), rtol=1e-7)


def test_figure4_study_small():
    r = figure4_study(np.random.default_rng(2005), ns=(2, 3, 6), size=3000)
    for m in METHODS:         # n = 2: identical torques, common noise -> identical numbers
        assert r.energy[m][0] == pytest.approx(r.energy["hierarchical"][0], rel=1e-6)
        assert r.error[m][0] == pytest.approx(r.error["hierarchical"][0], rel=1e-6)
    for i in (1, 2):          # Figure 4(b): hierarchical control has the lowest energy
        assert min(r.energy, key=lambda m: r.energy[m][i]) == "hierarchical"
        assert r.energy["operational_space"][i] < r.energy["moore_penrose"][i]
    assert r.seconds > 0 and "hierarchical" in r.table()


def test_validation():
    b = sample_batch(3, 10, np.random.default_rng(0))
    with pytest.raises(KeyError, match="unknown method"):
        torque("pseudo", b)
    with pytest.raises(TypeError, match="takes no options"):
        torque("hierarchical", b, delta=0.1)
    with pytest.raises(ValueError, match="jdot"):
        torque("moore_penrose", b, jdot="ignore")
    with pytest.raises(ValueError, match="delta"):
        torque("moore_penrose", b, delta=0.0)
    with pytest.raises(ValueError, match="impedance_reading"):
        torque("impedance", b, impedance_reading="half")
    with pytest.raises(DimensionError, match="q0"):
        torque("impedance", b, q0=np.zeros(2))
    with pytest.raises(DimensionError, match="make_batch"):
        make_batch(b.functions, b.q, b.qd, b.pdd_star[:, :1])
    with pytest.raises(DimensionError, match="tau"):
        achieved_acceleration(b, np.zeros((10, 2)))
    with pytest.raises(TypeError, match="rng"):
        sample_batch(3, 10)
    with pytest.raises(TypeError, match="rng"):
        energy_and_error("hierarchical", b)
    with pytest.raises(DimensionError, match="eps"):
        energy_and_error("hierarchical", b, eps=np.zeros((10, 2)))
