"""The stationary linear tools of hocp.lqr (Section 5.3's telescopic arm uses them) on a scalar
loop x+ = a x + b u (1 + sigma eps), u = l x, whose second moment obeys a closed form:
E[x_{k+1}^2] = ((a + b l)^2 + sigma^2 b^2 l^2) E[x_k^2]."""
from __future__ import annotations

import numpy as np
import pytest

from hocp.errors import SolverError
from hocp.lqr import (closed_loop_moments, closed_loop_rollouts, converged_lqr_gain, min_cost_scalar_gain,
                      ms_spectral_radius)

A, B, SIG, DT, R = 1.02, 0.3, 0.8, 0.01, 0.5
# the state x and a driven state (held at 0: it plays no part, as the target state of Figure 7)
Ad, Bd, H = np.diag([A, 1.0]), np.array([[B], [0.0]]), np.array([1.0, 0.0])


def test_moments_follow_the_scalar_closed_form():
    l = -2.0
    L = np.array([[l, 0.0]])
    N, x0 = 30, np.array([1.5, 0.0])
    mo = closed_loop_moments(Ad, Bd, L, H, x0, 1, np.zeros((1, N + 1)), SIG, R, DT)
    rho = (A + B * l) ** 2 + SIG ** 2 * B ** 2 * l ** 2
    second = x0[0] ** 2 * rho ** np.arange(N + 1)
    got = mo["cov"][0, :, 0, 0] + mo["mean"][0, :, 0] ** 2
    assert np.allclose(got, second, rtol=1e-12)
    assert mo["cost"][0] == pytest.approx(DT * np.sum(second[:N] * (1 + R * l ** 2)), rel=1e-12)
    assert ms_spectral_radius(np.array([[A + B * l]]), np.array([[B]]), np.array([[l]]), SIG) == pytest.approx(rho)


def test_rollouts_agree_with_the_moments():
    L = np.array([[-2.0, 0.0]])
    N, x0 = 20, np.array([1.0, 0.0])
    eps = np.random.default_rng(3).standard_normal((N, 20000, 1))
    ro = closed_loop_rollouts(Ad, Bd, L, H, x0, 1, np.zeros(N + 1), eps, SIG, R, DT)
    mo = closed_loop_moments(Ad, Bd, L, H, x0, 1, np.zeros((1, N + 1)), SIG, R, DT)
    se = ro["cost"].std() / np.sqrt(len(ro["cost"]))
    assert abs(ro["cost"].mean() - mo["cost"][0]) < 4 * se
    noiseless = closed_loop_rollouts(Ad, Bd, L, H, x0, 1, np.zeros(N + 1), eps[:, :1] * 0, SIG, R, DT)
    assert np.allclose(noiseless["x"][0, :, 0], mo["mean"][0, :, 0], rtol=1e-13)


def test_converged_gain_is_the_scalar_dare():
    from scipy.linalg import solve_discrete_are
    q, r = 2.0, 0.1
    L, P, steps, change = converged_lqr_gain(np.array([[A]]), np.array([[B]]), np.array([[q]]), np.array([[r]]))
    Pd = solve_discrete_are(np.array([[A]]), np.array([[B]]), np.array([[q]]), np.array([[r]]))
    assert L[0, 0] == pytest.approx(-(B * Pd[0, 0] * A) / (r + B * Pd[0, 0] * B), rel=1e-10)
    assert change <= 1e-12


def test_min_cost_gain_is_the_minimum_on_a_grid():
    """An open loop stable near g = 0 (as Figure 7's) and mean-square unstable at large gains."""
    a, r, N, x0 = 0.995, 0.01, 100, np.array([1.0, 0.0])
    Ad1 = np.diag([a, 1.0])
    cost = lambda L: closed_loop_moments(Ad1, Bd, np.c_[L, [0.0]], H, x0, 1, np.zeros((1, N + 1)), SIG, r, DT)["cost"][0]  # noqa: E731
    stable = lambda L: ms_spectral_radius(np.array([[a + B * L[0, 0]]]), np.array([[B]]), L, SIG) < 1.0  # noqa: E731
    g, J, g_crit = min_cost_scalar_gain(np.array([1.0]), np.array([1.0]), cost, stable)
    grid = np.linspace(g_crit * 0.999, -1e-6, 4001)
    Jg = np.array([cost(np.array([[x]])) for x in grid])
    assert J <= Jg.min() * (1 + 1e-8) and g_crit < g < 0
    assert abs(g - grid[Jg.argmin()]) < 2 * (grid[1] - grid[0])
    assert (a + B * g_crit) ** 2 + SIG ** 2 * B ** 2 * g_crit ** 2 == pytest.approx(1.0, abs=1e-9)   # the limit
    with pytest.raises(SolverError):
        min_cost_scalar_gain(np.array([1.0]), np.array([1.0]), cost, lambda L: True)
