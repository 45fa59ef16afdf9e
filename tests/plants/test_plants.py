"""Plant library: planar manipulators (Section 5.1), human arm (5.2), telescopic arm (5.3).

References: pinocchio (independent rigid-body dynamics), finite differences, hand-derived
equations, and the sanity values of docs/plants.md.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sla

from hocp.errors import DimensionError
from hocp.plants import PLANTS, make_plant
from hocp.plants.arm import ARM_DEFAULTS, MUSCLES, arm_functions, human_arm
from hocp.plants.manipulator import manipulator_functions, planar_manipulator
from hocp.plants.telescopic import TELESCOPIC_STATES, telescopic_arm, telescopic_task_row

pin = pytest.importorskip("pinocchio")

RADIUS = 0.05


# ----------------------------------------------------------------- planar manipulators

def pinocchio_chain(n: int, gravity: float = 0.0):
    """n revolute-Z joints, links of length 1/n along x, uniform cylinders of radius 0.05."""
    L, m = 1.0 / n, 1.0 / n
    Ic = m * (3 * RADIUS**2 + L**2) / 12
    model = pin.Model()
    parent = 0
    for i in range(n):
        place = pin.SE3(np.eye(3), np.array([0.0 if i == 0 else L, 0.0, 0.0]))
        jid = model.addJoint(parent, pin.JointModelRZ(), place, f"joint{i + 1}")
        # FromCylinder puts the axis on z; the link lies along x: diag(m r^2/2, Ic, Ic)
        inertia = pin.Inertia(m, np.array([L / 2, 0.0, 0.0]),
                              np.diag([m * RADIUS**2 / 2, Ic, Ic]))
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        parent = jid
    model.gravity.linear = np.array([0.0, -gravity, 0.0])
    return model


@pytest.mark.parametrize("n", [2, 3, 5, 10])
@pytest.mark.parametrize("gravity", [0.0, 9.81])
def test_manipulator_dynamics_match_pinocchio(n, gravity):
    model = pinocchio_chain(n, gravity)
    data = model.createData()
    fns = manipulator_functions(n, gravity=gravity)
    rng = np.random.default_rng(100 + n)
    for _ in range(10):
        q, qd = rng.uniform(-np.pi, np.pi, n), rng.uniform(-1, 1, n)
        M_pin = pin.crba(model, data, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        n_pin = pin.rnea(model, data, q, qd, np.zeros(n))
        np.testing.assert_allclose(np.array(fns.M(q)), M_pin, rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.array(fns.bias(q, qd)).ravel(), n_pin, rtol=0, atol=1e-10)


def test_manipulator_viscosity_adds_to_bias():
    fns0, fns = manipulator_functions(4), manipulator_functions(4, viscosity=0.3)
    q, qd = np.array([0.1, -0.4, 1.2, 0.3]), np.array([0.5, -1.0, 0.2, 0.7])
    diff = np.array(fns.bias(q, qd) - fns0.bias(q, qd)).ravel()
    np.testing.assert_allclose(diff, 0.3 * qd, atol=1e-14)


@pytest.mark.parametrize("n", range(2, 11))
def test_manipulator_M11_straight_pose(n):
    # docs/plants.md, planar_manipulator: M_11(q = 0) = 0.333958 kg m^2 for every n (= 1/3 + r^2/4)
    M = np.array(manipulator_functions(n).M(np.zeros(n)))
    assert M[0, 0] == pytest.approx(1 / 3 + RADIUS**2 / 4, abs=1e-12)
    assert round(M[0, 0], 6) == 0.333958


@pytest.mark.parametrize("n", [2, 3, 5, 10])
def test_manipulator_jacobians_by_finite_differences(n):
    fns = manipulator_functions(n)
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(5):
        q, qd = rng.uniform(-np.pi, np.pi, n), rng.uniform(-1, 1, n)
        J = np.array(fns.J(q))
        J_fd = np.column_stack([(np.array(fns.fk(q + h * e)) - np.array(fns.fk(q - h * e))).ravel()
                                / (2 * h) for e in np.eye(n)])
        np.testing.assert_allclose(J, J_fd, atol=1e-8)
        # Jdot qd = d/dt (J(q(t)) qd) along q(t) = q + t qd
        Jd_fd = (np.array(fns.J(q + h * qd)) - np.array(fns.J(q - h * qd))) @ qd / (2 * h)
        np.testing.assert_allclose(np.array(fns.Jdot_qd(q, qd)).ravel(), Jd_fd, atol=1e-8)


@pytest.mark.parametrize("n", [2, 5, 10])
def test_manipulator_plant_is_eq50(n):
    plant = planar_manipulator(n, gravity=9.81, viscosity=0.1)
    fns = manipulator_functions(n, gravity=9.81, viscosity=0.1)
    p = plant.sym.param_vector()
    assert plant.sym.states[:2] == ("q1", "q2") and plant.sym.states[n] == "dq1"
    assert plant.sym.controls == tuple(f"tau{i}" for i in range(1, n + 1))
    rng = np.random.default_rng(3)
    q, qd = rng.uniform(-np.pi, np.pi, n), rng.uniform(-1, 1, n)
    x = np.r_[q, qd]
    M, bias = np.array(fns.M(q)), np.array(fns.bias(q, qd)).ravel()
    a, B = np.array(plant.a(x, p)).ravel(), np.array(plant.B(x, p))
    np.testing.assert_allclose(a[:n], qd, atol=0)
    np.testing.assert_allclose(a[n:], -np.linalg.solve(M, bias), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(B[:n], 0, atol=0)
    np.testing.assert_allclose(B[n:], np.linalg.inv(M), rtol=1e-9, atol=1e-9)
    sig = {k: float(ca.Function("s", [plant.sym.x, plant.sym.p], [e])(x, p))
           for k, e in plant.signals.items()}
    fk, v = np.array(fns.fk(q)).ravel(), np.array(fns.J(q)) @ qd
    np.testing.assert_allclose([sig["hand_x"], sig["hand_y"]], fk, atol=1e-14)
    np.testing.assert_allclose([sig["hand_vx"], sig["hand_vy"]], v, atol=1e-14)


def test_manipulator_batch_matches_pointwise():
    fns = manipulator_functions(6)
    rng = np.random.default_rng(11)
    q, qd = rng.uniform(-3, 3, (2500, 6)), rng.uniform(-1, 1, (2500, 6))   # > one chunk
    d = fns.batch(q, qd)
    for i in (0, 1023, 1024, 2499):
        np.testing.assert_array_equal(d["M"][i], np.array(fns.M(q[i])))
        np.testing.assert_array_equal(d["J"][i], np.array(fns.J(q[i])))
        np.testing.assert_array_equal(d["bias"][i], np.array(fns.bias(q[i], qd[i])).ravel())
        np.testing.assert_array_equal(d["Jdot_qd"][i], np.array(fns.Jdot_qd(q[i], qd[i])).ravel())
        np.testing.assert_array_equal(d["fk"][i], np.array(fns.fk(q[i])).ravel())


def test_manipulator_validation():
    for bad in (1, 11, 2.5, True):
        with pytest.raises(DimensionError, match="n must be an integer"):
            planar_manipulator(bad)
    with pytest.raises(KeyError, match="unknown parameter"):
        planar_manipulator(3, radius=0.1)
    with pytest.raises(DimensionError, match="expected q and qd"):
        manipulator_functions(3).batch(np.zeros((4, 3)), np.zeros((4, 2)))
    assert make_plant("planar_manipulator", {"n": 4}).n_x == 8
    assert {"planar_manipulator", "human_arm", "telescopic_arm"} <= set(PLANTS)


def test_manipulator_parameters_are_symbolic():
    plant = planar_manipulator(3)
    assert plant.sym.params == ("total_length", "total_mass", "density", "gravity", "viscosity")
    x = np.r_[0.3, -0.2, 0.5, 0.1, 0.2, -0.3]
    p0, p1 = plant.sym.param_vector(), plant.sym.param_vector({"gravity": 9.81})
    fns = manipulator_functions(3, gravity=9.81)
    a1 = np.array(plant.a(x, p1)).ravel()
    M, b = np.array(fns.M(x[:3])), np.array(fns.bias(x[:3], x[3:])).ravel()
    np.testing.assert_allclose(a1[3:], -np.linalg.solve(M, b), atol=1e-12)
    assert not np.allclose(a1, np.array(plant.a(x, p0)).ravel())


# ----------------------------------------------------------------------- human arm

def test_virtual_muscle_sanity_values():
    f = arm_functions()
    assert float(f.F_L(1.0)) == pytest.approx(1.0, abs=1e-15)
    for l in (0.6, 0.8, 1.0, 1.2):
        assert float(f.F_V(l, 0.0)) == pytest.approx(1.0, abs=1e-15)
    assert float(f.F_V(1.0, -5.72)) == pytest.approx(0.0, abs=1e-15)
    assert round(float(f.A(1.0, 1.0)), 3) == 0.505
    assert float(f.A(0.0, 0.9)) == 0.0
    assert float(f.F_P(0.6)) < 0 < float(f.F_L(0.6))          # F_P resists compression


def test_tension_formula_and_readings():
    inside, outside = arm_functions(), arm_functions(passive_inside=False)
    a, l, v = np.full(6, 0.7), np.linspace(0.65, 1.2, 6), np.linspace(-2, 1, 6)
    pcsa = np.array([ARM_DEFAULTS[f"pcsa_{m}"] for m in MUSCLES])
    A = np.array([float(inside.A(ai, li)) for ai, li in zip(a, l)])
    FLV = np.array([float(inside.F_L(li) * inside.F_V(li, vi)) for li, vi in zip(l, v)])
    FP = np.array([float(inside.F_P(li)) for li in l])
    np.testing.assert_allclose(np.array(inside.tension(a, l, v)).ravel(),
                               A * (FLV + FP) * 31.8 * pcsa, rtol=1e-14)
    np.testing.assert_allclose(np.array(outside.tension(a, l, v)).ravel(),
                               (A * FLV + FP) * 31.8 * pcsa, rtol=1e-14)


def test_muscle_lengths_at_reference_postures():
    f = arm_functions()
    lo = np.array([ARM_DEFAULTS[f"lmin_{m}"] for m in MUSCLES])
    hi = np.array([ARM_DEFAULTS[f"lmax_{m}"] for m in MUSCLES])
    flexor = np.array([m.endswith("F") for m in MUSCLES])
    l0, lpi = np.array(f.lengths([0, 0])).ravel(), np.array(f.lengths([np.pi, np.pi])).ravel()
    np.testing.assert_allclose(l0, np.where(flexor, hi, lo), atol=1e-14)
    np.testing.assert_allclose(lpi, np.where(flexor, lo, hi), atol=1e-14)


def test_muscle_velocity_is_length_rate_and_torque_is_virtual_work():
    f = arm_functions()
    q, qd, h = np.array([0.7, 1.4]), np.array([0.8, -1.3]), 1e-6
    v_fd = (np.array(f.lengths(q + h * qd)) - np.array(f.lengths(q - h * qd))).ravel() / (2 * h)
    np.testing.assert_allclose(np.array(f.velocities(q, qd)).ravel(), v_fd, atol=1e-8)
    # flexors positive: a flexor shortens (v < 0) when its joint flexes (qd > 0)
    v = np.array(f.velocities(q, [1.0, 0.0])).ravel()
    assert v[MUSCLES.index("SF")] < 0 < v[MUSCLES.index("SX")]


def test_arm_inertia_matches_pinocchio():
    P = ARM_DEFAULTS
    f = arm_functions()
    m1, s1 = 1.4, 0.11          # do not enter: I1 is about the shoulder axis
    model = pin.Model()
    j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "shoulder")
    model.appendBodyToJoint(j1, pin.Inertia(m1, np.array([s1, 0, 0]),
                                            np.diag([1e-3, 1e-3, P["I1"] - m1 * s1**2])),
                            pin.SE3.Identity())
    j2 = model.addJoint(j1, pin.JointModelRZ(), pin.SE3(np.eye(3), np.array([P["l1"], 0, 0])),
                        "elbow")
    m2, s2 = P["m2"], P["s2"]
    model.appendBodyToJoint(j2, pin.Inertia(m2, np.array([s2, 0, 0]),
                                            np.diag([1e-3, 1e-3, P["I2"] - m2 * s2**2])),
                            pin.SE3.Identity())
    model.gravity.linear = np.zeros(3)
    data = model.createData()
    Bv = np.array([[P["visc_11"], P["visc_12"]], [P["visc_12"], P["visc_22"]]])
    rng = np.random.default_rng(5)
    for _ in range(5):
        q, qd = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-2, 2, 2)
        M = pin.crba(model, data, q)
        np.testing.assert_allclose(np.array(f.M(q)), np.triu(M) + np.triu(M, 1).T, atol=1e-12)
        np.testing.assert_allclose(np.array(f.bias(q, qd)).ravel(),
                                   pin.rnea(model, data, q, qd, np.zeros(2)) + Bv @ qd,
                                   atol=1e-12)


def test_arm_M_formula_and_m2_alternative():
    q = np.array([0.3, 1.1])
    for m2 in (1.0, 1.1):
        P = {**ARM_DEFAULTS, "m2": m2}
        a1 = P["I1"] + P["I2"] + m2 * P["l1"] ** 2
        a2, a3 = m2 * P["l1"] * P["s2"], P["I2"]
        c = math.cos(q[1])
        expected = [[a1 + 2 * a2 * c, a3 + a2 * c], [a3 + a2 * c, a3]]
        np.testing.assert_allclose(np.array(arm_functions(m2=m2).M(q)), expected, rtol=1e-15)


def test_zero_activation_torque_is_passive_only():
    q, qd = np.array([np.pi / 4, np.pi / 2]), np.zeros(2)
    # common reading: F_P inside A(a, l) and A(0, l) = 0, so no force at all
    assert np.array(arm_functions().torque(q, qd, np.zeros(6))).ravel().tolist() == [0.0, 0.0]
    f = arm_functions(passive_inside=False)
    l = np.array(f.lengths(q)).ravel()
    pcsa = np.array([ARM_DEFAULTS[f"pcsa_{m}"] for m in MUSCLES])
    T = np.array([float(f.F_P(li)) for li in l]) * 31.8 * pcsa
    tau = np.array(f.torque(q, qd, np.zeros(6))).ravel()
    np.testing.assert_allclose(tau, np.array(f.moment_arms(q)) @ T, rtol=1e-14)
    # the short shoulder extensor (l = 0.8) resists compression: it pushes into flexion
    assert l[MUSCLES.index("SX")] == pytest.approx(0.8) and tau[0] > 0


def test_human_arm_plant():
    plant = human_arm()
    f = arm_functions()
    assert plant.n_x == 10 and plant.n_u == 6
    assert plant.sym.states[4:] == tuple(f"a_{m}" for m in MUSCLES)
    assert plant.sym.controls == tuple(f"u_{m}" for m in MUSCLES)
    np.testing.assert_array_equal(plant.u_lb, 0.0)
    np.testing.assert_array_equal(plant.u_ub, 1.0)
    p = plant.sym.param_vector()
    rng = np.random.default_rng(2)
    for _ in range(3):
        q, qd, act = rng.uniform(0.2, 2.0, 2), rng.uniform(-1, 1, 2), rng.uniform(0, 1, 6)
        x = np.r_[q, qd, act]
        a = np.array(plant.a(x, p)).ravel()
        tau = np.array(f.torque(q, qd, act)).ravel() - np.array(f.bias(q, qd)).ravel()
        np.testing.assert_allclose(a[2:4], np.linalg.solve(np.array(f.M(q)), tau), rtol=1e-12)
        np.testing.assert_allclose(a[4:], -act / 0.05, rtol=1e-15)
        B = np.array(plant.B(x, p))
        np.testing.assert_array_equal(B, np.vstack([np.zeros((4, 6)), np.eye(6) / 0.05]))
    # control-affine with constant B: B does not depend on x
    assert not ca.depends_on(plant.B_expr, plant.sym.x)
    hx = ca.Function("hx", [plant.sym.x, plant.sym.p], [plant.signals["hand_x"]])
    assert float(hx(np.r_[0.0, 0.0, np.zeros(8)], p)) == pytest.approx(0.63)


def test_human_arm_jacobian_is_finite_and_correct():
    plant = human_arm()
    x, p = plant.sym.x, plant.sym.p
    A_fn = ca.Function("A", [x, p], [ca.jacobian(plant.a_expr, x)])
    pv = plant.sym.param_vector()
    start = np.r_[np.pi / 4, np.pi / 2, np.zeros(8)]       # rest, zero activation
    A0 = np.array(A_fn(start, pv))
    assert np.isfinite(A0).all()
    np.testing.assert_array_equal(A0[2:4, 4:], 0.0)        # dA/da = 0 at a = 0
    rng = np.random.default_rng(6)
    xs = np.r_[rng.uniform(0.3, 2, 2), rng.uniform(-1, 1, 2), rng.uniform(0.05, 1, 6)]
    h = 1e-6
    fd = np.column_stack([(np.array(plant.a(xs + h * e, pv))
                           - np.array(plant.a(xs - h * e, pv))).ravel() / (2 * h)
                          for e in np.eye(10)])
    A = np.array(A_fn(xs, pv))
    np.testing.assert_allclose(A, fd, atol=1e-6 * np.abs(A).max())
    # one activation time constant: every column of T(dt A) B reaches (q, qd) through the
    # same 2 x 6 map, so the [p; pd] task sees a rank-2 predictive input matrix
    dt = 0.01
    E = sla.expm(np.block([[dt * A, np.eye(10)], [np.zeros((10, 20))]]))
    TB = E[:10, 10:] @ np.array(plant.B(xs, pv))
    assert np.linalg.matrix_rank(TB[:4], tol=1e-12 * np.abs(TB[:4]).max()) == 2


def test_human_arm_validation():
    with pytest.raises(TypeError, match="passive_inside"):
        human_arm(passive_inside="yes")
    with pytest.raises(KeyError, match="unknown parameter"):
        human_arm(m3=1.0)
    assert human_arm(passive_inside=False).name == "human_arm_passive_outside"


# ------------------------------------------------------------------- telescopic arm

def _telescopic_AB(plant):
    x, p = plant.sym.x, plant.sym.p
    A_fn = ca.Function("A", [x, p], [ca.jacobian(plant.a_expr, x)])
    pv = plant.sym.param_vector()
    return A_fn, np.array(A_fn(np.zeros(9), pv)), np.array(plant.B(np.zeros(9), pv))


def test_telescopic_matrices_match_hand_derivation():
    plant = telescopic_arm()
    assert plant.sym.states == TELESCOPIC_STATES
    _, A, B = _telescopic_AB(plant)
    b = k = 10.0
    r, tau = 0.3, 0.04
    # F_i = a_i - b qd_i - k (q_i - r one), q3 = q1 + q2; qdd1 = F1 - F2 and
    # qdd2 = (F2 + F3) - (F1 - F2) = -3k q2 - 3b qd2 - a1 + 2 a2 + a3 + 2 k r one
    A_ref = np.zeros((9, 9))
    A_ref[0, 2] = A_ref[1, 3] = 1
    A_ref[2] = [-k, k, -b, b, 1, -1, 0, 0, 0]
    A_ref[3] = [0, -3 * k, 0, -3 * b, -1, 2, 1, 2 * k * r, 0]
    A_ref[4:7, 4:7] = -np.eye(3) / tau
    np.testing.assert_allclose(A, A_ref, atol=1e-14)
    B_ref = np.zeros((9, 3))
    B_ref[4:7] = np.eye(3) / tau
    np.testing.assert_allclose(B, B_ref, atol=1e-14)
    np.testing.assert_array_equal(telescopic_task_row(), [1, 1, 0, 0, 0, 0, 0, 0, -1])


def test_telescopic_is_linear():
    plant = telescopic_arm()
    A_fn, A, _ = _telescopic_AB(plant)
    pv = plant.sym.param_vector()
    rng = np.random.default_rng(4)
    for _ in range(5):
        x = rng.normal(size=9)
        np.testing.assert_array_equal(np.array(A_fn(x, pv)), A)
        np.testing.assert_allclose(np.array(plant.a(x, pv)).ravel(), A @ x, atol=1e-12)


def _riccati_iteration(Ad, Bd, Q, R, tol=1e-12):
    """Undiscounted infinite-horizon gain by iterating the Riccati recursion."""
    P, K_old = Q.copy(), None
    for it in range(100_000):
        K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        P = Q + Ad.T @ P @ (Ad - Bd @ K)
        if it > 50 and np.abs(K - K_old).max() < tol * np.abs(K).max():
            return K
        K_old = K
    raise RuntimeError("Riccati iteration did not converge")


def test_telescopic_optimal_gain_is_rank_one_plus():
    # Paper Section 5.3: singular values of the optimal 3x9 gain (447.6, 1.9, 0). The time
    # step is not given; here Euler at dt = 0.01 (eq. 16), Q = H^T H, R = 1e-5 I.
    _, A, B = _telescopic_AB(telescopic_arm())
    dt = 0.01
    Ad, Bd = np.eye(9) + dt * A, dt * B
    H = telescopic_task_row()[None]
    Q, R = H.T @ H, 1e-5 * np.eye(3)
    # "one" and p* are uncontrollable with eigenvalue 1, so the plain DARE has no
    # stabilising solution; discount by gamma -> 1 (the gain converges like 1 - gamma)
    g = 1 - 1e-8
    P = sla.solve_discrete_are(np.sqrt(g) * Ad, np.sqrt(g) * Bd, Q, R)
    K = np.linalg.solve(R + g * Bd.T @ P @ Bd, g * Bd.T @ P @ Ad)
    K_it = _riccati_iteration(Ad, Bd, Q, R)
    np.testing.assert_allclose(K, K_it, atol=1e-3 * np.abs(K).max())
    U, s, _ = np.linalg.svd(K_it)
    assert s[0] == pytest.approx(489.32, abs=0.05)
    assert s[1] == pytest.approx(3.791, abs=0.005)
    assert s[2] < 1e-10 * s[0]
    # the null control direction u1 + u2 - u3 moves nothing but a1 + a2 - a3
    np.testing.assert_allclose(np.abs(U[:, 2]), np.ones(3) / np.sqrt(3), atol=1e-8)
    # scaling the whole cost by dt leaves the gain unchanged
    np.testing.assert_allclose(_riccati_iteration(Ad, Bd, dt * Q, dt * R), K_it,
                               atol=1e-6 * s[0])


def test_figure_6a_data_is_the_reference_sheet_formula():
    """The Figure 6(a) curves (tension at a = 1, moment arms) against docs/plants.md, human_arm
    written out here in numpy with its literal constants."""
    import matplotlib.figure

    from hocp.plants.arm import muscle_model_data, muscle_model_figure
    l, v = np.linspace(0.55, 1.25, 15), np.linspace(-1.9, 1.7, 13)
    d = muscle_model_data(l, v)
    L, V = np.meshgrid(l, v, indexing="ij")
    Nf = 2.11 + 4.16 * (1 / L - 1)
    A = 1 - np.exp(-(1.0 / (0.56 * Nf)) ** Nf)
    FL = np.exp(-np.abs((L**1.93 - 1) / 1.03) ** 1.87)
    FV = np.where(V <= 0, (-5.72 - V) / (-5.72 + (1.38 + 2.09 * L) * V),
                  (0.62 - (-3.12 + 4.21 * L - 2.67 * L**2) * V) / (0.62 + V))
    FP = -0.02 * np.exp(13.8 - 18.7 * L)
    np.testing.assert_allclose(d["tension"], A * (FL * FV + FP), rtol=1e-13, atol=1e-15)
    table = {"SF": ((0.040, -0.008, 1.9), None), "SX": ((-0.042, 0, 1), None), "EF": (None, (0.030, -0.011, 1.9)),
             "EX": (None, (-0.019, 0, 1)), "BF": ((0.030, -0.011, 1.9), (0.032, -0.010, 1.9)),
             "BX": ((-0.039, 0, 1), (-0.022, 0, 1))}
    th = d["angles"]
    for i, m in enumerate(MUSCLES):
        for j in range(2):
            abc = table[m][j]
            ref = np.zeros_like(th) if abc is None else abc[0] + abc[1] * np.cos(abc[2] * th)
            np.testing.assert_allclose(d["moment_arms"][j, i], ref, atol=1e-15)
    fig = muscle_model_figure(d)
    assert isinstance(fig, matplotlib.figure.Figure) and len(fig.axes) == 4    # 3 panels + colour bar
