"""hocp.noise: the clipped control-multiplicative noise against independent truth (numerical
integration of the clipped Gaussian, finite differences, the simulator's own draws)."""
import casadi as ca
import numpy as np
import pytest
from scipy import integrate, stats

import hocp
from hocp.noise import ControlNoise

BOUNDS = [(0.0, 1.0), (-1.0, 2.0), (-np.inf, 0.5), (0.0, np.inf), (-2.0, -0.5), (-np.inf, np.inf)]


def _integrated(u, sigma, a, b):
    """Mean and variance of clip(z, a, b), z ~ N(u, (sigma u)^2), by quadrature."""
    s = sigma * abs(u)
    lo, hi = u - 14 * s, u + 14 * s
    pts = [p for p in (a, b) if np.isfinite(p) and lo < p < hi]
    f = lambda g: integrate.quad(lambda z: g(np.clip(z, a, b)) * stats.norm.pdf(z, u, s), lo, hi,  # noqa: E731
                                 points=pts or None, limit=400, epsabs=1e-14, epsrel=1e-12)[0]
    m = f(lambda c: c)
    return m, f(lambda c: (c - m) ** 2)


@pytest.mark.parametrize("a,b", BOUNDS)
@pytest.mark.parametrize("sigma", [0.3, 1.0, 2.5])
def test_clipped_moments_equal_numerical_integration(a, b, sigma):
    nz = ControlNoise(sigma, [a], [b])
    for u in (0.05, 0.4, 0.6, 0.999, 1.0, 1.7, -0.3, -0.8):
        if not a <= u <= b:
            continue
        M = nz.moments(np.array([u]))
        m, v = _integrated(u, sigma, a, b)
        assert M.mean[0] == pytest.approx(m, abs=1e-10)
        assert M.var[0] == pytest.approx(v, abs=1e-10)


@pytest.mark.parametrize("a,b", BOUNDS)
def test_moment_derivatives_equal_finite_differences(a, b):
    nz = ControlNoise(1.0, [a], [b])
    h = 1e-6
    for u in (0.05, 0.3, 0.6, 0.9, 1.3, -0.4, -1.1):
        if not (a < u - 2 * h and u + 2 * h < b):
            continue
        M, Mp, Mm = (nz.moments(np.array([w])) for w in (u, u + h, u - h))
        for f, df in (("mean", "dmean"), ("var", "dvar"), ("dmean", "d2mean"), ("dvar", "d2var")):
            fd = (getattr(Mp, f)[0] - getattr(Mm, f)[0]) / (2 * h)
            assert getattr(M, df)[0] == pytest.approx(fd, rel=1e-5, abs=1e-8), (f, u)


def test_paper_numbers_of_the_muscle_at_full_noise():
    """At 100% noise on an activation in [0, 1] the mean delivered control is ~1.08 u for
    small u, 0.56 at u = 0.6 and 0.68 at u = 1 (issue: the reference ignored this)."""
    nz = ControlNoise(1.0, [0.0] * 4, [1.0] * 4)
    m = nz.moments(np.array([0.001, 0.6, 1.0, 0.0])).mean
    assert m[0] / 0.001 == pytest.approx(1.0833, abs=1e-3)
    assert m[1] == pytest.approx(0.559, abs=1e-3) and m[2] == pytest.approx(0.684, abs=1e-3)
    assert m[3] == 0.0


def test_unclipped_and_noise_free_moments():
    nz = ControlNoise(0.5, [-np.inf], [np.inf])
    M = nz.moments(np.array([2.0]))
    assert (M.mean[0], M.var[0], M.dvar[0], M.d2var[0]) == (2.0, 1.0, 1.0, 0.5)
    off = ControlNoise(0.5, [0.0], [1.0], clip=False).moments(np.array([2.0]))
    assert off.mean[0] == 2.0 and off.var[0] == 1.0
    zero = ControlNoise(0.0, [0.0], [1.0]).moments(np.array([0.4, 1.5]))
    assert zero.mean.tolist() == [0.4, 1.0] and zero.var.tolist() == [0.0, 0.0]


def test_casadi_mean_equals_numpy():
    nz = ControlNoise(1.0, [0, -1, -np.inf, 0, -np.inf], [1, 2, 0.5, np.inf, np.inf])
    u, s = ca.SX.sym("u", 5), ca.SX.sym("s")
    f = ca.Function("m", [u, s], [nz.mean_expr(u, s), ca.jacobian(nz.mean_expr(u, s), u)])
    rng = np.random.default_rng(1)
    for sigma in (0.0, 0.4, 1.0):
        ref = ControlNoise(sigma, nz.lb, nz.ub)
        for _ in range(50):
            uu = np.clip(rng.normal(0.3, 0.6, 5), nz.lb, nz.ub)
            m, J = f(uu, sigma)
            M = ref.moments(uu)
            np.testing.assert_allclose(np.array(m).ravel(), M.mean, rtol=0, atol=1e-13)
            inside = (uu > nz.lb) & (uu < nz.ub)           # the derivative of clip is one-sided at a bound
            np.testing.assert_allclose(np.diag(np.array(J))[inside], M.dmean[inside], rtol=1e-9, atol=1e-12)


def test_delivered_control_is_the_simulators(small_problem):
    """simulate's applied controls are ControlNoise.deliver of its commands and draws, the
    draws those of one standard_normal(n_u) per step in rollout order."""
    pr, ctrl = small_problem
    ro = hocp.simulate(pr, ctrl, sigma=0.7, rollouts=3, rng=np.random.default_rng(5))
    rng = np.random.default_rng(5)
    eps = np.array([[rng.standard_normal(pr.plant.n_u) for _ in range(pr.steps)] for _ in range(3)])
    nz = ControlNoise.for_plant(pr.plant, 0.7)
    np.testing.assert_array_equal(nz.draws(np.random.default_rng(5), 3, pr.steps), eps)
    np.testing.assert_array_equal(ro.u_applied, nz.deliver(ro.u, eps))
    again = hocp.simulate(pr, ctrl, sigma=0.7, rollouts=3, eps=eps)
    np.testing.assert_array_equal(again.x, ro.x)


@pytest.fixture
def small_problem():
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 0), B=ca.vertcat(0, 1), u_lb=[-0.5], u_ub=[0.5])
    task = hocp.Task(plant, h=S["p"])
    cost = hocp.Cost(S, q=(S["p"] - 1) ** 2, R=0.01)
    pr = hocp.Problem(plant, task, cost, dt=0.05, steps=20, x0=[0.0, 0.0])
    N = pr.steps
    ctrl = hocp.StateFeedback(u_bar=np.full((N, 1), 0.3), K=np.tile([[1.0, 0.5]], (N, 1, 1)),
                              x_bar=np.zeros((N, 2)), lb=plant.u_lb, ub=plant.u_ub)
    return pr, ctrl


def test_bad_noise_is_refused():
    with pytest.raises(hocp.DimensionError, match="sigma"):
        ControlNoise(-1.0, [0.0], [1.0])
    with pytest.raises(hocp.DimensionError, match="lb <= ub"):
        ControlNoise(1.0, [1.0], [0.0])
