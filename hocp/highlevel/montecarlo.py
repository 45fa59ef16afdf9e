"""Monte Carlo of a two-level controller's cost under control-multiplicative noise on its
augmented plant (:class:`~hocp.highlevel.augmented.AugmentedPlant`): every rollout of a policy
in one compiled call (:func:`noisy_costs`, for choosing gains: cheap, not for reported
results) and its stepwise reference (:func:`noisy_cost_stepwise`, what :func:`hocp.simulate`
does with the same draws)."""
from __future__ import annotations

import casadi as ca
import numpy as np

from .. import _interrupt
from ..errors import DimensionError
from ..lowlevel.sensitivity import sensitivity_expressions
from ..simulate import first_bad
from .augmented import AugmentedPlant
from .closedloop import limit_rows as _limit_rows, qp_sx as _qp_sx, running_cost, symbols

__all__ = ["noisy_costs", "noisy_cost_stepwise", "noisy_step_function"]


def noisy_step_function(plant: AugmentedPlant) -> ca.Function:
    """One compiled step of the two-level controller under control-multiplicative noise:
    (x, [v_bar; vec K; y_bar; eps], p, t) -> (x+, ok, l): v = v_bar - K (h(x) - y_bar),
    u the low level's solve, the plant driven by clip(u (1 + sigma eps), lb, ub) (as in
    :func:`hocp.simulate`), l the running cost charged on the commanded u."""
    ll, pr = plant.lowlevel, plant.problem
    n_v, n_u, n_y = plant.n_v, plant.n_u, pr.task.n_y
    t, x, _, p, _ = symbols(pr)
    lo0, up0 = ca.SX.sym("lo0", plant.n_a), ca.SX.sym("up0", plant.n_a)     # the last step's active set
    col = ca.SX.sym("col", n_v + n_v * n_y + n_y + n_u)
    sigma = ca.SX.sym("sigma")
    vb, K = col[:n_v], ca.reshape(col[n_v:n_v + n_v * n_y], n_v, n_y)
    yb, eps = col[n_v + n_v * n_y:n_v + n_v * n_y + n_y], col[n_v + n_v * n_y + n_y:]
    v = vb - ca.mtimes(K, pr.task.h(x, p) - yb)
    X, c, W, d = ll.terms(x, v, p)[:4]
    zero = ca.SX.zeros(n_u, 1)
    if ll.form == "qp":
        # noise drives the QP to its limit often: its last attempt from the fallback's active set
        u, lo, up, _, ok = _qp_sx(X, c, W, d, ll, lo0, up0, _limit_rows(ll, x, p), fallback_start=True)
    else:
        u, _ = sensitivity_expressions(ll, x, v, p, zero, zero, ca.SX(1))
        lo, up, ok = zero, zero, ca.SX(1)
    lb = ca.DM(np.where(np.isfinite(ll.lb), ll.lb, -1e300))
    ub = ca.DM(np.where(np.isfinite(ll.ub), ll.ub, 1e300))
    ua = ca.fmin(ca.fmax(u * (1 + sigma * eps), lb), ub)
    xa = ca.vertcat(x, lo0, up0)
    return ca.Function("noisy_step", [xa, col, p, t, sigma],
                       [ca.vertcat(pr.F(x, ua, p), lo, up), ok, running_cost(pr, t, x, u, p, ca.SX(1))])


def noisy_costs(plant: AugmentedPlant, policy, sigma: float, eps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Costs J of the two-level controller (``policy`` an AffinePolicy on y) under the noise
    draws ``eps`` (R, N, n_u) (the draws :func:`hocp.simulate` makes for R rollouts, in its
    order), all rollouts in one compiled call; and whether every step of each rollout
    checked out (False: that rollout's cost is not valid; :func:`hocp.simulate` is the
    reference). Used for cheap Monte Carlo (choosing gains), not for reported results. A QP at
    its feasibility limit can end on either side: the compiled solve's last attempt (from the
    fallback's active set) finds eq. 7's minimiser where Clarabel may call it infeasible and the
    stepwise low level takes eq. 15 (Figure 6, target 0, both hierarchies' 8 gain candidates:
    3 of 109 checked rollouts 5e-5 and 4e-4 relative off the stepwise cost, the others within
    3e-9; every reported number unchanged)."""
    N, R = plant.N, eps.shape[0]
    if plant._noisy is None:
        plant._noisy = plant._wrap(noisy_step_function(plant).mapaccum("noisy", N).map(R))
        plant._noisy_R = R
    if R != plant._noisy_R:
        raise DimensionError(f"noisy_costs: built for {plant._noisy_R} rollouts, got {R}")
    base = np.hstack([policy.v_bar, policy.K.transpose(0, 2, 1).reshape(N, -1), policy.y_bar])
    cols = np.hstack([np.hstack([base, eps[r]]).T for r in range(R)])
    P = np.repeat(plant.p.reshape(-1, 1), N * R, axis=1)
    T = np.tile(plant.problem.times[:-1], R).reshape(1, -1)
    x0 = np.concatenate([plant.problem.x0, np.zeros(2 * plant.n_a)])
    xs, ok, l = plant._noisy(np.repeat(x0.reshape(-1, 1), R, axis=1), cols, P, T,
                            np.full((1, N * R), float(sigma)))
    xN = xs.reshape(-1, R, N)[:plant.n_x, :, -1]
    phi = np.array([float(plant.problem.cost.terminal(xN[:, r], plant.p)) for r in range(R)])
    J = l.reshape(R, N).sum(axis=1) + phi
    good = (ok.reshape(R, N) > 0.5).all(axis=1) & np.isfinite(J)
    return J, good


def noisy_cost_stepwise(plant: AugmentedPlant, policy, sigma: float, eps: np.ndarray) -> float:
    """J of one rollout under the draws ``eps`` (N, n_u), stepwise (the reference of
    :func:`noisy_costs`: the same as :func:`hocp.simulate` with these draws)."""
    ll, pr, h = plant.lowlevel, plant.problem, plant._h
    x, us, xs = pr.x0.copy(), np.zeros((plant.N, plant.n_u)), [pr.x0.copy()]
    for k in range(plant.N):
        _interrupt.check()
        v = policy(k, h(x, plant.p)[0].ravel())
        us[k] = ll.step(v, x).u
        ua = np.clip(us[k] * (1.0 + sigma * eps[k]), ll.lb, ll.ub)
        x = plant._F(x, ua, plant.p)[0].ravel()
        if first_bad(np.concatenate([us[k], x])) is not None:     # diverged, as in simulate
            return np.inf
        xs.append(x)
    return plant.cost(np.array(xs), us)
