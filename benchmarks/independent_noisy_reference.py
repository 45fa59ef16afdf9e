"""Independent noise-aware reference for Figure 6: iLQG with clipped control-multiplicative noise.

Written from the papers (Todorov & Li 2005, "A generalized iterative LQG method for
locally-optimal feedback control of constrained nonlinear stochastic systems"; Tassa, Mansard
& Todorov 2014, "Control-limited differential dynamic programming"), independent of hocp's own
references: it does not import hocp.optimal.noise / .feedback, hocp.lqr, hocp.highlevel,
hocp.lowlevel or hocp.controllers. From hocp it takes only the problem (plant step F, cost,
x0, horizon: hocp.studies.fig6.reaching_setup / _problem), the NLP optimum as one start
(hocp.optimal.OptimalControl) and, as a check only, hocp.simulate.

Noise (what hocp.simulate applies)
----------------------------------
Commanded u in [0, ub] (ub = 1), delivered u~ = clip(u (1 + sigma eps), 0, ub), eps ~ N(0, I)
per control and step; the cost is charged on the commanded u, the state moves with u~.

Exact moments of the delivered control (per component)
-------------------------------------------------------
For u > 0 write w = (1 + sigma eps)_+ (the clip at 0 is a scale family: u~ = min(ub, u w)),
t = ub / u, a = -1/sigma, b = (t - 1)/sigma, f(t) = phi(b)/sigma (density of w at t), and

    A1(t) = E[w; w < t]   = [Phi(b) - Phi(a)] + sigma [phi(a) - phi(b)]
    A2(t) = E[w^2; w < t] = [Phi(b) - Phi(a)] + 2 sigma [phi(a) - phi(b)]
                            + sigma^2 [Phi(b) - Phi(a) + a phi(a) - b phi(b)].
Then
    m(u)   = E u~   = u A1 + ub Phi(-b),     m'(u) = A1,        m''(u) = -t^3 f(t) / ub
    E2(u)  = E u~^2 = u^2 A2 + ub^2 Phi(-b), E2'(u) = 2 u A2,   E2''(u) = 2 A2 - 2 t^3 f(t)
    s2(u)  = E2 - m^2,  s2' = E2' - 2 m m',  s2'' = E2'' - 2 m'^2 - 2 m m''
(the boundary terms of the differentiation cancel because u w = ub at w = t). At u = 0
(t = inf, b = inf): m = s2 = 0, m'(0) = Phi(1/sigma) + sigma phi(1/sigma) (1.0833 at
sigma = 1: clipping at 0 raises the mean), m''(0) = 0, s2'(0) = 0, s2''(0) = 2 E[w^2]; all
limits are taken exactly (no 0/0). sigma = 0 gives m = u, s2 = 0.

Stochastic model and iLQG
-------------------------
Mean dynamics x_{k+1} = F(x_k, m(u_k)) (Euler, control-affine F: the exact conditional mean
given x_k); noise w_k with covariance Sigma_w = F_u diag(s2(u_k)) F_u^T (F_u = dF/du~ = dt B,
constant for the arm: checked). Expected cost-to-go, quadratic in (dx, du) around the nominal
(x_bar, u_bar), with V' = V_{k+1}, l = dt [q(t_k, x) + 1/2 u^T R u] (exact Hessians, casadi):

    Q_x  = l_x + F_x^T V'_x
    Q_u  = l_u + m' * (F_u^T V'_x) + 1/2 s2' * c,           c_i = (F_u^T V'_xx F_u)_ii
    Q_xx = l_xx + F_x^T V'_xx F_x        [+ V'_x . F_xx in the second-order variant]
    Q_ux = l_ux + G^T V'_xx F_x,                             G = F_u diag(m')
    Q_uu = l_uu + G^T V'_xx G + diag([ (F_u^T V'_x) m'' ]_+ + [ 1/2 s2'' c ]_+)

i.e. the noise term 1/2 tr(V'_xx Sigma_w(u)) enters with its exact gradient and its exact
second derivative where that is >= 0 (else dropped: Gauss-Newton), and so does the curvature
m'' of the mean control map (``curvature="clamped"``, the same in the optimisation and in the
prediction, so that the model stays bounded below; with the exact negative parts the
prediction went negative from some starts). du solves the box QP
min 1/2 du^T (Q_uu + mu diag(l_uu)) du + Q_u^T du, -u_bar <= du <= ub - u_bar (Tassa 2014's
projected-Newton boxQP, warm-started), mu a Levenberg-Marquardt regularisation (scaled by
the control Hessian dt R). The gains are L = -Q_uu,ff^-1 Q_ux,f on the free controls, 0 on
the clamped ones; the value update is V_x = Q_x + L^T Q_uu k + L^T Q_u + Q_ux^T k,
V_xx = Q_xx + L^T Q_uu L + L^T Q_ux + Q_ux^T L.

Predicted E[J] (line search, convergence, report): "mean-trajectory cost + accumulated noise
terms" of the policy itself. For a policy (x_bar, u_bar, L) the same recursion run with k = 0
and L fixed (policy evaluation) gives its quadratic value function, and

    E[J] ~ J(x_bar, u_bar) + sum_k 1/2 s2(u_bar_k) . c_k,     c_k from that policy's V_xx,

J(x_bar, u_bar) the cost of the mean trajectory with the commanded nominal controls. For the
linear-Gaussian model this equals the closed-loop covariance propagation
Sigma_{k+1} = (F_x + G L) Sigma_k (.)^T + F_u diag(s2) F_u^T (checked; kept as a diagnostic).

Forward pass: u_k = clip(u_bar_k + alpha k_k + L_k (x_k - x_bar_k), 0, ub) along the mean
dynamics, alpha = 1, 1/2, ..., 2^-10, each with the new gains and with the current ones (the
new gains belong to the clamped set of the full step; for short steps the current ones can
predict better), all rolled out at once; the first alpha whose better candidate lowers the
predicted E[J] is accepted. mu is lowered after a success and raised after a failure; stop
after 3 accepted steps in a row with a relative decrease < ``tol`` ("converged") or when mu
exceeds mu_max ("no_descent": the iLQG direction no longer lowers the prediction -- iLQG
neglects how the noise terms' V_xx depends on the nominal, so its fixed point is not exactly
a stationary point of its own prediction; the two differ by ~1e-3 of E[J] here). A final
backward pass at the returned nominal gives the exported gains.

Two dynamics models: ``gn`` (iLQG proper, F linearised) and ``second_order`` (DDP: V'_x .
F_xx added to Q_xx). Only the second-order model predicts E[J] correctly at small noise: the
noise drives the mean through the curvature of the plant (e.g. the convex activation-force
map), an effect as large as the variance term (self-test: at sigma = 0.01 the iLQG model
predicts half the Monte Carlo excess cost, the second-order model matches it to 0.3%). At
sigma = 1 the full second-order model is indefinite and its optimiser exploits it (predicted
E[J] < 0 from one start); the optimised variant therefore uses only its positive
semidefinite part (``second_order_psd``), and the report gives both models' predictions of
every returned policy.

Controller (what is simulated and exported): u = clip(u_bar_k + L_k (x - x_bar_k), 0, ub),
x_bar the mean-model nominal; ``gains`` = "clamped" (L rows zero on clamped controls, the
Tassa law) or "full" (L = -(Q_uu + mu diag l_uu)^-1 Q_ux on every row; the simulator's clip
makes it one-sided at a bound).

Starts and choice (training draws only)
---------------------------------------
Runs (``RUNS``): iLQG (gn) from rest (u = a0), from zero, from the NLP optimum
(hocp.optimal.OptimalControl from zero; the NLP from the rest trajectory found the same
optimum on all 8 targets in a trial run, so it is not repeated), continuations on sigma
(0.25, 0.5, 0.75, 1, each stage from the previous policy) from the NLP optimum and from rest,
and the second_order_psd variant from rest and from the NLP optimum; each with the two gain
variants. The candidate with the lowest Monte-Carlo mean on ``--train-rollouts`` (200)
TRAINING rollouts (rng = default_rng([2005, i, 99]), never the evaluation draws, common to
all candidates) is chosen, then evaluated on the 40 EVALUATION rollouts
(rng = default_rng([2005, i]), one standard_normal(6) per step, rollout-major: the same
numbers as standard_normal((40, 50, 6)), checked) with the same simulator as hocp (checked
against hocp.simulate per rollout, for every target's chosen policy).

Checks (``--selftest``)
-----------------------
moments and their first/second derivatives against numerical integration (scipy quad) and
finite differences, at u = 0, 1e-9, ..., 1, sigma in {0.25, 1, 2}, ub in {1, 0.7}; Monte
Carlo check of m and s2; the draw order; this simulator against hocp.simulate (per-rollout
costs, relative 1e-12, random gains); the NLP optimum's cost; the mean dynamics and the noise
covariance against Monte Carlo of F(x, u~); the iLQG at sigma = 0 against the NLP optimum;
lam^T F_xx against finite differences; for a fixed interior policy at sigma = 0.01 and 0.05,
the iLQG prediction against its forward covariance propagation and the second-order
prediction against antithetic Monte Carlo; the box QP against L-BFGS-B.

Command
-------
    PYTHONPATH=/work/wt-ref nice -n 10 /work/main/.venv/bin/python \
        benchmarks/independent_noisy_reference.py --out /work/refdata/fig6_noisy_reference.json
    ... --selftest            # the checks above, then exit
    ... --targets 0,6         # a subset
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import casadi as ca
import numpy as np
from scipy.special import ndtr

SQRT2PI = np.sqrt(2.0 * np.pi)
SEED = 2005
EVAL_ROLLOUTS = 40
TRAIN_SALT = 99


# ---------------------------------------------------------------------------------------------
# exact moments of the delivered control
# ---------------------------------------------------------------------------------------------

def _phi(x):
    x = np.asarray(x, float)
    with np.errstate(over="ignore"):
        return np.where(np.isfinite(x), np.exp(-0.5 * np.minimum(x * x, 1e300)) / SQRT2PI, 0.0)


def clipped_moments(u, sigma: float, ub: float = 1.0) -> dict:
    """Mean m, variance s2 of u~ = clip(u (1 + sigma eps), 0, ub) and their first and second
    derivatives in u (elementwise; u is clipped to [0, ub] first). Module docstring."""
    u = np.clip(np.asarray(u, float), 0.0, ub)
    if sigma == 0.0:
        z = np.zeros_like(u)
        return {"m": u.copy(), "dm": np.ones_like(u), "d2m": z, "s2": z.copy(), "ds2": z.copy(),
                "d2s2": z.copy()}
    pos = u > 0
    us = np.where(pos, u, 1.0)
    t = np.where(pos, ub / us, np.inf)
    a = -1.0 / sigma
    b = np.where(pos, (t - 1.0) / sigma, np.inf)
    Pa, pa = ndtr(a), float(_phi(a))
    Pb, pb = ndtr(b), _phi(b)
    bpb = np.where(pos, np.where(pos, b, 0.0) * pb, 0.0)
    dP, dp = Pb - Pa, pa - pb
    A1 = dP + sigma * dp
    A2 = dP + 2 * sigma * dp + sigma**2 * (dP + a * pa - bpb)
    tail = ndtr(-b)                                          # P(w >= t)
    t3f = np.where(pos, np.where(pos, t, 0.0) ** 3 * pb / sigma, 0.0)   # t^3 f(t) -> 0 at u -> 0
    m = u * A1 + ub * tail
    dm = A1
    d2m = -t3f / ub
    E2 = u * u * A2 + ub * ub * tail
    dE2 = 2 * u * A2
    d2E2 = 2 * A2 - 2 * t3f
    s2 = np.maximum(E2 - m * m, 0.0)
    return {"m": m, "dm": dm, "d2m": d2m, "s2": s2, "ds2": dE2 - 2 * m * dm,
            "d2s2": d2E2 - 2 * dm * dm - 2 * m * d2m}


# ---------------------------------------------------------------------------------------------
# the problem: derivatives of F and of the cost (casadi), simulator
# ---------------------------------------------------------------------------------------------

class Model:
    """Discrete problem data and compiled derivatives for one hocp Problem."""

    def __init__(self, problem):
        pr = problem
        self.problem = pr
        self.N, self.dt = pr.steps, pr.dt
        self.n, self.m = pr.plant.n_x, pr.plant.n_u
        self.lb, self.ub = np.asarray(pr.plant.u_lb, float), np.asarray(pr.plant.u_ub, float)
        if not (np.all(self.lb == 0.0) and np.all(np.isfinite(self.ub)) and np.all(self.ub == self.ub[0])):
            raise ValueError("this reference handles control bounds [0, ub] with one finite ub")
        self.ubs = float(self.ub[0])
        self.x0 = np.asarray(pr.x0, float)
        self.times = pr.dt * np.arange(pr.steps + 1)
        x, u, ud, t = ca.SX.sym("x", self.n), ca.SX.sym("u", self.m), ca.SX.sym("ud", self.m), ca.SX.sym("t")
        p = ca.DM(pr.p)
        xn = pr.F(x, ud, p)
        Fx, Fu = ca.jacobian(xn, x), ca.jacobian(xn, ud)
        self.control_affine = not ca.depends_on(Fu, ud)
        self.B_constant = not ca.depends_on(Fu, x)
        if not self.control_affine:
            raise ValueError("the mean model x' = F(x, m(u)) needs a control-affine F")
        l = pr.dt * (pr.cost.q(t, x, p) + 0.5 * ca.bilin(pr.cost.R(x, p), u, u))
        lx, lu = ca.gradient(l, x), ca.gradient(l, u)
        lxx, luu = ca.hessian(l, x)[0], ca.hessian(l, u)[0]
        lux = ca.jacobian(lu, x)
        phi = pr.cost.terminal(x, p)
        self.step = ca.Function("F", [x, ud], [xn])
        self.jac_u = ca.Function("F_u", [x, ud], [Fu])
        # second-order dynamics terms for DDP (dynamics="second_order"): lam^T F_xx, lam^T F_ux
        lam = ca.SX.sym("lam", self.n)
        gx = ca.gradient(ca.dot(lam, xn), x)
        self.F_xu_zero = not ca.depends_on(gx, ud)
        self.lam_hess = ca.Function("lamFxx", [x, ud, lam], [ca.jacobian(gx, x), ca.jacobian(gx, ud).T])
        self.lin = ca.Function("lin", [t, x, u, ud], [Fx, Fu, l, lx, lu, lxx, luu, lux]).map(self.N)
        self.term = ca.Function("phi", [x], [phi, ca.gradient(phi, x), ca.hessian(phi, x)[0]])
        self.run_cost = ca.Function("l", [t, x, u], [l])
        self._maps = {}

    # -- derivatives along a trajectory -------------------------------------------------------
    def derivatives(self, xs, us, uds) -> dict:
        N, n, m = self.N, self.n, self.m
        out = self.lin(self.times[:-1].reshape(1, -1), xs[:-1].T, us.T, uds.T)
        blk = lambda M, r, c: np.array(M).reshape(r, N, c).transpose(1, 0, 2)  # noqa: E731
        phi, phix, phixx = self.term(xs[-1])
        return {"Fx": blk(out[0], n, n), "Fu": blk(out[1], n, m), "l": np.array(out[2]).ravel(),
                "lx": np.array(out[3]).T, "lu": np.array(out[4]).T, "lxx": blk(out[5], n, n),
                "luu": blk(out[6], m, m), "lux": blk(out[7], m, n), "phi": float(phi),
                "phix": np.array(phix).ravel(), "phixx": np.array(phixx)}

    def mean_rollout(self, ubar, xbar, L, kff, alpha, sigma):
        """New nominal along the mean dynamics: u = clip(u_bar + alpha k + L (x - x_bar))."""
        xs = np.zeros((self.N + 1, self.n))
        us = np.zeros((self.N, self.m))
        xs[0] = self.x0
        for k in range(self.N):
            uk = ubar[k] + alpha * kff[k] + L[k] @ (xs[k] - xbar[k])
            us[k] = np.clip(uk, self.lb, self.ub)
            ud = clipped_moments(us[k], sigma, self.ubs)["m"]
            xs[k + 1] = np.array(self.step(xs[k], ud)).ravel()
        return xs, us

    def mean_rollouts(self, ubar, xbar, Ls, kffs, sigma):
        """A batch of new nominals (line-search candidates c): u = clip(u_bar + kffs[c] +
        Ls[c] (x - x_bar)) along the mean dynamics. Ls (C, N, m, n), kffs (C, N, m)."""
        C = Ls.shape[0]
        Fm = self._map(("F", C), lambda: self.step.map(C))
        X = np.zeros((C, self.N + 1, self.n))
        U = np.zeros((C, self.N, self.m))
        X[:, 0] = self.x0
        for k in range(self.N):
            u = ubar[k] + kffs[:, k] + np.einsum("cij,cj->ci", Ls[:, k], X[:, k] - xbar[k])
            U[:, k] = np.clip(u, self.lb, self.ub)
            ud = clipped_moments(U[:, k], sigma, self.ubs)["m"]
            X[:, k + 1] = np.array(Fm(X[:, k].T, ud.T)).T
        return X, U

    def open_loop(self, us, sigma=0.0):
        """Mean-model (sigma > 0) or deterministic (sigma = 0) trajectory of open-loop us."""
        xs = np.zeros((self.N + 1, self.n))
        xs[0] = self.x0
        for k in range(self.N):
            ud = clipped_moments(us[k], sigma, self.ubs)["m"] if sigma > 0 else us[k]
            xs[k + 1] = np.array(self.step(xs[k], ud)).ravel()
        return xs

    def cost(self, xs, us) -> float:
        N = self.N
        f = self._map("cost1", lambda: self.run_cost.map(N))
        return float(np.array(f(self.times[:-1].reshape(1, -1), xs[:-1].T, us.T)).sum()
                     + float(self.term(xs[-1])[0]))

    def _map(self, key, make):
        if key not in self._maps:
            self._maps[key] = make()
        return self._maps[key]

    # -- Monte Carlo ---------------------------------------------------------------------------
    def simulate(self, policy: dict, eps: np.ndarray, sigma: float, clip: bool = True) -> dict:
        """Rollouts of u = clip(u_bar + L (x - x_bar), lb, ub), delivered
        clip(u (1 + sigma eps), lb, ub) (the operations of hocp.simulate, in its order),
        vectorised over the rollouts. eps: (R, N, m)."""
        R = eps.shape[0]
        N, n, m = self.N, self.n, self.m
        Fm = self._map(("F", R), lambda: self.step.map(R))
        X = np.zeros((R, N + 1, n))
        U = np.zeros((R, N, m))
        X[:, 0] = self.x0
        ubar, xbar, L = policy["u"], policy["x"], policy["L"]
        for k in range(N):
            dx = X[:, k] - xbar[k]
            u = ubar[k] + dx @ L[k].T
            ua = u * (1.0 + sigma * eps[:, k])
            if clip:         # clip=False only for the self-test of the linear-Gaussian prediction
                u = np.clip(u, self.lb, self.ub)
                ua = np.clip(u * (1.0 + sigma * eps[:, k]), self.lb, self.ub)
            U[:, k] = u
            X[:, k + 1] = np.array(Fm(X[:, k].T, ua.T)).T
        cm = self._map(("cost", R), lambda: self.run_cost.map(R * N))
        T = np.tile(self.times[:-1], R).reshape(1, -1)
        run = np.array(cm(T, X[:, :-1].reshape(-1, n).T, U.reshape(-1, m).T)).reshape(R, N).sum(axis=1)
        tm = self._map(("term", R), lambda: self.term.map(R))
        term = np.array(tm(X[:, -1].T)[0]).ravel()
        return {"cost": run + term, "x": X, "u": U}


# ---------------------------------------------------------------------------------------------
# box QP (Tassa, Mansard & Todorov 2014, Algorithm 3: projected Newton)
# ---------------------------------------------------------------------------------------------

def box_qp(H, g, lower, upper, x0=None, max_iter=100, min_grad=1e-10, min_rel_improve=1e-12,
           step_dec=0.6, min_step=1e-22, armijo=0.1):
    """min 1/2 x^T H x + g^T x, lower <= x <= upper. Returns (x, free mask, Cholesky factor
    of H_ff or None, ok)."""
    n = g.size
    x = np.clip(np.zeros(n) if x0 is None else x0, lower, upper)
    val = x @ g + 0.5 * x @ H @ x
    free = np.ones(n, bool)
    Hf = None
    old_clamped = None
    ok = True
    for _ in range(max_iter):
        grad = g + H @ x
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = ~clamped
        if not free.any():
            Hf = None
            break
        if old_clamped is None or np.any(clamped != old_clamped):
            try:
                Hf = np.linalg.cholesky(H[np.ix_(free, free)])
            except np.linalg.LinAlgError:
                return x, free, None, False
        old_clamped = clamped
        if np.linalg.norm(grad[free]) < min_grad:
            break
        gc = g + H[:, clamped] @ x[clamped]
        search = np.zeros(n)
        search[free] = -_chol_solve(Hf, gc[free]) - x[free]
        sdotg = search @ grad
        if sdotg >= 0:
            break
        step = 1.0
        while True:
            xc = np.clip(x + step * search, lower, upper)
            vc = xc @ g + 0.5 * xc @ H @ xc
            if (vc - val) / (step * sdotg) >= armijo:
                break
            step *= step_dec
            if step < min_step:
                ok = False
                break
        if not ok:
            break
        rel = abs(val - vc) / max(abs(val), 1e-300)
        x, val = xc, vc
        if rel < min_rel_improve:
            break
    else:
        pass
    # final free set and factor at the returned point
    grad = g + H @ x
    clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
    free = ~clamped
    if free.any():
        try:
            Hf = np.linalg.cholesky(H[np.ix_(free, free)])
        except np.linalg.LinAlgError:
            return x, free, None, False
    else:
        Hf = None
    return x, free, Hf, True


def _chol_solve(Lc, b):
    y = np.linalg.solve(Lc, b)
    return np.linalg.solve(Lc.T, y)


# ---------------------------------------------------------------------------------------------
# iLQG for clipped control-multiplicative noise
# ---------------------------------------------------------------------------------------------

def _derivs(model: Model, xs, us, sigma, d=None) -> dict:
    mom = clipped_moments(us, sigma, model.ubs)
    if d is None:
        d = model.derivatives(xs, us, mom["m"])
    d["mom"] = mom
    d["x"], d["ud"] = xs, mom["m"]
    d["J_nom"] = float(d["l"].sum() + d["phi"])
    return d


def covariance_prediction(model: Model, d: dict, L) -> float:
    """Diagnostic: J(x_bar, u_bar) + closed-loop covariance terms of the linearised model
    with the noise covariance at the nominal controls (no control-dependence of the noise
    beyond the nominal, no mean shift): Sigma_{k+1} = (F_x + G L) Sigma (.)^T + F_u diag(s2) F_u^T."""
    mom = d["mom"]
    S = np.zeros((model.n, model.n))
    Jv = 0.0
    for k in range(model.N):
        Lk = L[k]
        H = d["lxx"][k] + Lk.T @ d["lux"][k] + d["lux"][k].T @ Lk + Lk.T @ d["luu"][k] @ Lk
        Jv += 0.5 * np.sum(H * S)
        A = d["Fx"][k] + (d["Fu"][k] * mom["dm"][k]) @ Lk
        S = A @ S @ A.T + (d["Fu"][k] * mom["s2"][k]) @ d["Fu"][k].T
    Jv += 0.5 * np.sum(d["phixx"] * S)
    return d["J_nom"] + Jv


def backward(model: Model, d: dict, us, mu, kprev, L_fixed=None, curvature="clamped", dynamics="gn"):
    """One backward pass over the second-order expected cost-to-go (module docstring).

    Optimisation (L_fixed None): box QP per step, returns k, L (clamped rows zero), L_full;
    None when a QP is not positive definite at this mu. The curvature terms of the mean map
    (F_u^T V'_x) m'' and of the noise 1/2 s2'' c enter Q_uu exactly when the step's
    Q_uu (+ mu) stays positive definite with them, else only their nonnegative parts
    ("clamped"; curvature="clamped" always, "gn" never).
    Policy evaluation (L_fixed given, k = 0): the value of that policy with the exact terms;
    ``noise_terms`` (1/2 s2 . c per step) then sum with J(x_bar, u_bar) to its E[J]."""
    N, n, m = model.N, model.n, model.m
    mom = d["mom"]
    Vx, Vxx = d["phix"].copy(), d["phixx"].copy()
    K = np.zeros((N, m))
    L = np.zeros((N, m, n))
    Lfull = np.zeros((N, m, n))
    free_all = np.ones((N, m), bool)
    dV = np.zeros(2)
    noise_terms = np.zeros(N)
    n_clamped_curv = 0
    for k in range(N - 1, -1, -1):
        Fx, Fu = d["Fx"][k], d["Fu"][k]
        dm, d2m, ds2, d2s2 = mom["dm"][k], mom["d2m"][k], mom["ds2"][k], mom["d2s2"][k]
        G = Fu * dm
        gm = Fu.T @ Vx
        c = np.einsum("ji,jk,ki->i", Fu, Vxx, Fu)
        noise_terms[k] = 0.5 * mom["s2"][k] @ c
        Qx = d["lx"][k] + Fx.T @ Vx
        Qu = d["lu"][k] + dm * gm + 0.5 * ds2 * c
        Qxx = d["lxx"][k] + Fx.T @ Vxx @ Fx
        Qux = d["lux"][k] + G.T @ Vxx @ Fx
        if dynamics in ("second_order", "second_order_psd"):   # DDP: V'_x . F_xx (and F_ux)
            Hxx, Hux = model.lam_hess(d["x"][k], d["ud"][k], Vx)
            Hxx = np.array(Hxx)
            if dynamics == "second_order_psd":     # only its positive semidefinite part
                w, Q = np.linalg.eigh(0.5 * (Hxx + Hxx.T))
                Hxx = (Q * np.maximum(w, 0.0)) @ Q.T
            Qxx = Qxx + Hxx
            if not model.F_xu_zero:
                Qux = Qux + dm[:, None] * np.array(Hux)
        Quu0 = d["luu"][k] + G.T @ Vxx @ G
        curv = gm * d2m + 0.5 * d2s2 * c
        Quu = Quu0 + np.diag(curv)
        Quu = 0.5 * (Quu + Quu.T)
        if L_fixed is not None:
            Lk = L_fixed[k]
            kk = np.zeros(m)
            if curvature != "exact":
                Quu = Quu0 + np.diag(np.maximum(curv, 0.0) if curvature != "gn" else 0.0 * curv)
                Quu = 0.5 * (Quu + Quu.T)
        else:
            reg = mu * np.diag(np.diag(d["luu"][k]))
            if curvature == "gn":
                Quu = 0.5 * (Quu0 + Quu0.T)
            elif curvature == "clamped" or np.any(curv < 0):
                pd = curvature != "clamped"
                if pd:
                    try:
                        np.linalg.cholesky(Quu + reg)
                    except np.linalg.LinAlgError:
                        pd = False
                if not pd:
                    Quu = Quu0 + np.diag(np.maximum(curv, 0.0))
                    Quu = 0.5 * (Quu + Quu.T)
                    n_clamped_curv += 1
            Qreg = Quu + reg
            kk, free, Hf, ok = box_qp(Qreg, Qu, model.lb - us[k], model.ub - us[k], kprev[k])
            if not ok:
                return None
            Lk = np.zeros((m, n))
            if free.any():
                Lk[free] = -_chol_solve(Hf, Qux[free])
            try:
                Lfull[k] = -np.linalg.solve(Qreg, Qux)
            except np.linalg.LinAlgError:
                return None
            K[k], L[k], free_all[k] = kk, Lk, free
            dV += [kk @ Qu, 0.5 * kk @ Quu @ kk]
        Vx = Qx + Lk.T @ Quu @ kk + Lk.T @ Qu + Qux.T @ kk
        Vxx = Qxx + Lk.T @ Quu @ Lk + Lk.T @ Qux + Qux.T @ Lk
        Vxx = 0.5 * (Vxx + Vxx.T)
    return {"k": K, "L": L, "L_full": Lfull, "free": free_all, "dV": dV,
            "noise_terms": noise_terms, "clamped_curvature_steps": n_clamped_curv}


def predicted_cost(model: Model, xs, us, L, sigma, d=None, curvature="clamped",
                   dynamics="gn") -> tuple[float, dict]:
    """Predicted E[J] of the policy (x_bar = xs, u_bar = us, L) (module docstring): the
    mean-trajectory cost plus the accumulated noise terms of the policy's own second-order
    value function. Returns (E[J], derivatives at xs, us)."""
    d = _derivs(model, xs, us, sigma, d)
    if sigma == 0.0:
        d["J_var"] = 0.0
        return d["J_nom"], d
    ev = backward(model, d, us, 0.0, None, L_fixed=L, curvature=curvature, dynamics=dynamics)
    d["J_var"] = float(ev["noise_terms"].sum())
    return d["J_nom"] + d["J_var"], d


def ilqg(model: Model, u_init, sigma: float, *, max_iter=300, tol=1e-7, patience=3, mu0=1e-3,
         mu_min=1e-8, mu_max=1e6, L_init=None, x_init=None, curvature="clamped", dynamics="gn",
         verbose=False) -> dict:
    """iLQG (dynamics="gn": F linearised, Todorov & Li 2005) or its second-order variant
    (dynamics="second_order": V'_x . F_xx in Q_xx, as in DDP) from the open-loop controls
    u_init (or the policy (x_init, u_init, L_init)), with the line search on the predicted
    E[J] of the same model."""
    N, n, m = model.N, model.n, model.m
    t0 = time.perf_counter()
    kw = {"curvature": curvature, "dynamics": dynamics}
    us = np.clip(np.asarray(u_init, float), model.lb, model.ub)
    L = np.zeros((N, m, n)) if L_init is None else np.array(L_init)
    if x_init is None:
        xs = model.open_loop(us, sigma)
    else:   # re-centre the given policy on the mean dynamics at this sigma
        xs, us = model.mean_rollout(us, x_init, L, np.zeros((N, m)), 0.0, sigma)
    J, d = predicted_cost(model, xs, us, L, sigma, **kw)
    mu, dmu = mu0, 1.0
    kprev = np.zeros((N, m))
    alphas = 0.5 ** np.arange(11)
    hist = [J]
    it, small = 0, 0
    status = "max_iter"
    for it in range(1, max_iter + 1):
        bp = None
        while bp is None:
            bp = backward(model, d, us, mu, kprev, **kw)
            if bp is None:
                dmu = max(dmu * 1.6, 1.6)
                mu = max(mu * dmu, mu_min)
                if mu > mu_max:
                    break
        if bp is None:
            status = "mu_max"
            break
        # candidates: every alpha with the new gains and with the current ones (the new gains
        # belong to the clamped set of the full step u_bar + k; for a short step the current
        # gains can predict better); all rolled out at once, evaluated in order of alpha
        Ls = np.concatenate([np.repeat(bp["L"][None], alphas.size, 0), np.repeat(L[None], alphas.size, 0)])
        ks = np.concatenate([alphas[:, None, None] * bp["k"][None]] * 2)
        Xc, Uc = model.mean_rollouts(us, xs, Ls, ks, sigma)
        accepted = False
        for ia, a in enumerate(alphas):
            best = None
            for c in (ia, ia + alphas.size):
                if not np.isfinite(Xc[c]).all():
                    continue
                Jn, dn = predicted_cost(model, Xc[c], Uc[c], Ls[c], sigma, **kw)
                if best is None or Jn < best[0]:
                    best = (Jn, dn, Xc[c], Uc[c], Ls[c])
            if best is not None and best[0] < J - 1e-14 * abs(J):
                Jn, dn, xn, un, Lnew = best
                accepted = True
                break
        if accepted:
            rel = (J - Jn) / abs(J)
            xs, us, J, d, L = xn, un, Jn, dn, Lnew
            kprev = bp["k"] * (1 - a)
            hist.append(J)
            dmu = min(dmu / 1.6, 1 / 1.6)
            mu = mu * dmu if mu * dmu > mu_min else 0.0
            if verbose:
                print(f"  it {it:3d} J {J:.6e} alpha {a:.3g} mu {mu:.2e}")
            small = small + 1 if rel < tol else 0
            if small >= patience:
                status = "converged"
                break
        else:
            dmu = max(dmu * 1.6, 1.6)
            mu = max(mu * dmu, mu_min)
            kprev = np.zeros((N, m))
            if mu > mu_max:
                status = "no_descent"     # the model's step no longer lowers the prediction
                break
    # final gains at the converged nominal (smallest regularisation that works)
    mu_f = mu_min
    bp = None
    while bp is None and mu_f <= 1e10:
        bp = backward(model, d, us, mu_f, np.zeros((N, m)), **kw)
        if bp is None:
            mu_f *= 10
    Lc = bp["L"] if bp is not None else L
    Lf = bp["L_full"] if bp is not None else L
    Jc, dc = predicted_cost(model, xs, us, Lc, sigma, **kw)
    if Jc > J:                 # the iteration's gains predict better: keep them
        Lc, Jc = L, J
        dc = predicted_cost(model, xs, us, Lc, sigma, d, **kw)[1]
    Jf, _ = predicted_cost(model, xs, us, Lf, sigma, **kw)
    # both models' predictions of the returned policies (for the report)
    pred = {dynamics: {"clamped": Jc, "full": Jf}}
    for other in ("gn", "second_order"):
        if other != dynamics:
            pred[other] = {g: predicted_cost(model, xs, us, Lg, sigma, curvature=curvature, dynamics=other)[0]
                           for g, Lg in (("clamped", Lc), ("full", Lf))}
    return {"x": xs, "u": us, "L": Lc, "L_full": Lf, "J_pred": Jc, "J_pred_full": Jf,
            "predictions": pred, "dynamics": dynamics,
            "J_pred_cov": covariance_prediction(model, dc, Lc), "J_nom_mean": dc["J_nom"],
            "status": status, "iterations": it, "mu": mu_f, "history": hist,
            "seconds": time.perf_counter() - t0, "free": None if bp is None else bp["free"]}


# ---------------------------------------------------------------------------------------------
# the study: starts, choice on training rollouts, evaluation
# ---------------------------------------------------------------------------------------------

def fig6_setup():
    import hocp
    from hocp.studies.fig6 import reaching_setup
    o = dict(hocp.studies.STUDIES["fig6_arm_reaching"].defaults)
    return o, reaching_setup(o)


def fig6_problem(setup, i):
    from hocp.studies.fig6 import _problem
    return _problem(setup, "y_p", setup["targets"][i])


def nlp_optimum(problem, o, init=None):
    from hocp.optimal import OptimalControl
    res = OptimalControl(problem, ipopt={"obj_scaling_factor": 0.1 / o["r"]}).solve(init)
    return res


def eval_eps(i, R=EVAL_ROLLOUTS, N=50, m=6):
    return np.random.default_rng([SEED, i]).standard_normal((R, N, m))


def train_eps(i, R, N=50, m=6):
    return np.random.default_rng([SEED, i, TRAIN_SALT]).standard_normal((R, N, m))


class PolicyController:
    """The exported policy in hocp.simulate's controller protocol (checks only)."""

    def __init__(self, policy, lb, ub, label="independent_ilqg"):
        self.p, self.lb, self.ub, self.label = policy, lb, ub, label

    def reset(self):
        pass

    def step(self, x, k):
        u = self.p["u"][k] + self.p["L"][k] @ (np.asarray(x, float) - self.p["x"][k])
        return np.clip(u, self.lb, self.ub), None


def hocp_check(problem, model, policy, i, sigma) -> float:
    """Max relative difference of per-rollout costs: this simulator vs hocp.simulate on the
    evaluation draws."""
    import hocp
    ro = hocp.simulate(problem, PolicyController(policy, model.lb, model.ub), sigma=sigma,
                       rollouts=EVAL_ROLLOUTS, rng=np.random.default_rng([SEED, i]))
    mine = model.simulate(policy, eval_eps(i, EVAL_ROLLOUTS, model.N, model.m), sigma)["cost"]
    return float(np.max(np.abs(mine - ro.cost_total) / np.abs(ro.cost_total)))


#: (name, start, dynamics model, continuation on sigma): the candidate iLQG runs per target
RUNS = (("rest", "rest", "gn", False), ("zero", "zero", "gn", False), ("nlp", "nlp", "gn", False),
        ("nlp_cont", "nlp", "gn", True), ("rest_cont", "rest", "gn", True),
        ("rest_so", "rest", "second_order_psd", False), ("nlp_so", "nlp", "second_order_psd", False))
CONTINUATION = (0.25, 0.5, 0.75, 1.0)


def solve_target(i, o, setup, *, sigma=1.0, train_rollouts=200, verbose=False) -> dict:
    t_start = time.perf_counter()
    pr = fig6_problem(setup, i)
    model = Model(pr)
    N, m = model.N, model.m
    a0 = np.asarray(setup["a0"], float)
    t0 = time.perf_counter()
    nlp = nlp_optimum(pr, o)
    timing = {"nlp": time.perf_counter() - t0}
    info = {"status": nlp.status, "cost": float(nlp.cost.total)}
    starts = {"rest": np.tile(a0, (N, 1)), "zero": np.zeros((N, m)), "nlp": nlp.u}

    runs = {}
    for name, start, dyn, cont in RUNS:
        t0 = time.perf_counter()
        r = None
        for s in (CONTINUATION if cont else (sigma,)):
            s = s * sigma if cont else s
            r = ilqg(model, starts[start] if r is None else r["u"], s, dynamics=dyn,
                     **({} if r is None else {"x_init": r["x"], "L_init": r["L"]}))
        r["seconds"] = time.perf_counter() - t0
        runs[name] = r
        if verbose:
            print(f"target {i} {name}: J_pred {r['J_pred']:.4e} ({r['status']}, {r['iterations']} it, "
                  f"{r['seconds']:.1f} s)", flush=True)

    # choice on training rollouts (common random numbers for all candidates)
    t0 = time.perf_counter()
    eps_tr = train_eps(i, train_rollouts, N, m)
    train = {}
    for name, r in runs.items():
        for var, Lv in (("clamped", r["L"]), ("full", r["L_full"])):
            c = model.simulate({"u": r["u"], "x": r["x"], "L": Lv}, eps_tr, sigma)["cost"]
            train[f"{name}/{var}"] = float(np.mean(c)) if np.isfinite(c).all() else float("inf")
    timing["training_rollouts"] = time.perf_counter() - t0
    chosen = min(train, key=train.get)
    name, var = chosen.split("/")
    r = runs[name]
    policy = {"u": r["u"], "x": r["x"], "L": r["L"] if var == "clamped" else r["L_full"]}
    ev = model.simulate(policy, eval_eps(i, EVAL_ROLLOUTS, N, m), sigma)["cost"]
    pred_so = r["predictions"]["second_order"][var]
    det_closed = model.simulate(policy, np.zeros((1, N, m)), 0.0)["cost"][0]
    det_open = model.cost(model.open_loop(r["u"]), r["u"])
    check = hocp_check(pr, model, policy, i, sigma)
    return {
        "target": i, "target_xy": list(map(float, setup["targets"][i])),
        "eval_mean": float(np.mean(ev)), "eval_se": float(np.std(ev, ddof=1) / np.sqrt(ev.size)),
        "eval_costs": ev.tolist(),
        "predicted": float(r["predictions"][r["dynamics"]][var]),
        "predicted_model": r["dynamics"],
        "predicted_second_order": float(pred_so),
        "predicted_gn": float(r["predictions"]["gn"][var]),
        "chosen": chosen, "chosen_start": name, "chosen_gains": var,
        "training_means": train, "training_rollouts": train_rollouts,
        "runs": {k: {"start": st, "dynamics": dy, "continuation": list(CONTINUATION) if co else None,
                     "predictions": v["predictions"], "covariance_diagnostic": float(v["J_pred_cov"]),
                     "mean_trajectory_cost": v["J_nom_mean"], "status": v["status"],
                     "iterations": v["iterations"], "seconds": v["seconds"]}
                 for (k, st, dy, co), v in zip(RUNS, runs.values())},
        "deterministic_cost_open_loop": float(det_open),
        "deterministic_cost_closed_loop": float(det_closed),
        "mean_trajectory_cost": float(r["J_nom_mean"]),
        "nlp": info, "hocp_simulate_max_rel_diff": check,
        "nominal_u": r["u"].tolist(), "nominal_x": r["x"].tolist(), "gains": policy["L"].tolist(),
        "policy": "u_k = clip(nominal_u[k] + gains[k] @ (x_k - nominal_x[k]), 0, 1)",
        "timing": timing, "seconds": time.perf_counter() - t_start,
    }


def write_json(path, obj):
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_", suffix=".json")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=1)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------------------------------
# self-test
# ---------------------------------------------------------------------------------------------

def selftest(verbose=True) -> dict:
    from scipy.integrate import quad
    res = {}

    def report(name, value, limit):
        ok = bool(value <= limit)
        res[name] = {"value": float(value), "limit": limit, "ok": ok}
        if verbose:
            print(f"  {'ok  ' if ok else 'FAIL'} {name}: {value:.3e} (limit {limit:.0e})", flush=True)

    # 1. moments against numerical integration and finite differences
    err_m = err_d = err_fd1 = err_fd2 = 0.0
    us = [0.0, 1e-9, 1e-4, 0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 0.999999, 1.0]
    for sigma in (0.25, 1.0, 2.0):
        for ub in (1.0, 0.7):
            for u in us:
                u = u * ub
                mo = clipped_moments(np.array([u]), sigma, ub)
                clipf = lambda e: min(ub, max(0.0, u * (1 + sigma * e)))  # noqa: E731
                pdf = lambda e: np.exp(-0.5 * e * e) / SQRT2PI          # noqa: E731
                brk = [-1 / sigma] + ([(ub / u - 1) / sigma] if u > 0 else [])
                brk = [b for b in brk if -12 < b < 12]
                mq = quad(lambda e: clipf(e) * pdf(e), -12, 12, points=brk, epsabs=1e-14, epsrel=1e-12, limit=200)[0]
                e2 = quad(lambda e: clipf(e) ** 2 * pdf(e), -12, 12, points=brk, epsabs=1e-14, epsrel=1e-12, limit=200)[0]
                dmq = quad(lambda e: (1 + sigma * e) * pdf(e) * (1 + sigma * e > 0 and u * (1 + sigma * e) < ub), -12, 12,
                           points=brk, epsabs=1e-14, epsrel=1e-12, limit=200)[0]
                dE2q = quad(lambda e: 2 * clipf(e) * (1 + sigma * e) * pdf(e) * (1 + sigma * e > 0 and u * (1 + sigma * e) < ub),
                            -12, 12, points=brk, epsabs=1e-14, epsrel=1e-12, limit=200)[0]
                s2q = e2 - mq * mq
                err_m = max(err_m, abs(mo["m"][0] - mq), abs(mo["s2"][0] - s2q))
                err_d = max(err_d, abs(mo["dm"][0] - dmq), abs(mo["ds2"][0] - (dE2q - 2 * mq * dmq)))
                # finite differences (one-sided at the ends of [0, ub])
                h = 1e-6 * ub
                lo, hi = max(u - h, 0.0), min(u + h, ub)
                ml, mh = clipped_moments(np.array([lo]), sigma, ub), clipped_moments(np.array([hi]), sigma, ub)
                for key, dkey, d2key in (("m", "dm", "d2m"), ("s2", "ds2", "d2s2")):
                    fd1 = (mh[key][0] - ml[key][0]) / (hi - lo)
                    fd2 = (mh[dkey][0] - ml[dkey][0]) / (hi - lo)
                    if 0 < lo and hi < ub:     # central: second order accurate
                        err_fd1 = max(err_fd1, abs(fd1 - mo[dkey][0]))
                    else:                        # one-sided: first order, compare with the midpoint value
                        mid = clipped_moments(np.array([(lo + hi) / 2]), sigma, ub)
                        err_fd1 = max(err_fd1, abs(fd1 - mid[dkey][0]))
                    scale = max(1.0, abs(mo[d2key][0]))
                    if 0 < lo and hi < ub:
                        err_fd2 = max(err_fd2, abs(fd2 - mo[d2key][0]) / scale)
                    else:
                        mid = clipped_moments(np.array([(lo + hi) / 2]), sigma, ub)
                        err_fd2 = max(err_fd2, abs(fd2 - mid[d2key][0]) / scale)
    report("moments m, s2 vs quad (abs)", err_m, 1e-10)
    report("moments m', s2' vs quad of the derivative integrand (abs)", err_d, 1e-10)
    report("moments m', s2' vs finite differences (abs)", err_fd1, 1e-6)
    report("moments m'', s2'' vs finite differences of m', s2' (rel)", err_fd2, 1e-4)
    mo0 = clipped_moments(np.array([0.0]), 1.0)
    from scipy.stats import norm
    report("m'(0) = Phi(1) + phi(1)", abs(mo0["dm"][0] - (norm.cdf(1) + norm.pdf(1))), 1e-15)
    report("u = 0 finite (all six)", float(not all(np.isfinite(v).all() for v in mo0.values())), 0)
    rng = np.random.default_rng(1)
    e = rng.standard_normal(4_000_000)
    err_mc = 0.0
    for u in (0.05, 0.5, 0.9):
        z = np.clip(u * (1 + e), 0, 1)
        mo = clipped_moments(np.array([u]), 1.0)
        se_m, se_v = z.std() / 2000, ((z - z.mean()) ** 2).std() / 2000
        err_mc = max(err_mc, abs(z.mean() - mo["m"][0]) / se_m, abs(z.var() - mo["s2"][0]) / se_v)
    report("moments vs Monte Carlo (4e6 draws, in standard errors)", err_mc, 5.0)

    # 2. draw order
    rng = np.random.default_rng([SEED, 3])
    seq = np.array([[rng.standard_normal(6) for _ in range(50)] for _ in range(40)])
    report("draw order: per-step standard_normal(6) == standard_normal((40, 50, 6))",
           float(np.abs(seq - eval_eps(3)).max()), 0.0)

    # 3. simulator against hocp.simulate, mean dynamics, iLQG at sigma = 0 vs NLP, predictions
    o, setup = fig6_setup()
    i = 6
    pr = fig6_problem(setup, i)
    model = Model(pr)
    report("F control-affine with constant dF/du (noise term exact without x-derivative)",
           float(not (model.control_affine and model.B_constant)), 0)
    nlp = nlp_optimum(pr, o)
    N, m, n = model.N, model.m, model.n
    rng = np.random.default_rng(7)
    pol = {"u": nlp.u, "x": nlp.x, "L": 0.5 * rng.standard_normal((N, m, n))}
    report("simulator vs hocp.simulate, per-rollout costs, random gains (rel)", hocp_check(pr, model, pol, i, 1.0), 1e-12)
    pol0 = {"u": nlp.u, "x": nlp.x, "L": np.zeros((N, m, n))}
    det = model.simulate(pol0, np.zeros((1, N, m)), 0.0)["cost"][0]
    report("deterministic open-loop NLP optimum: simulator vs NLP cost (rel)", abs(det - nlp.cost.total) / nlp.cost.total, 1e-9)
    xk, uk = nlp.x[20], np.clip(nlp.u[20] + 0.3, 0, 1)
    E = rng.standard_normal((400_000, m))
    Fm = model.step.map(E.shape[0])
    ua = np.clip(uk * (1 + E), 0, 1)
    xn = np.array(Fm(np.tile(xk, (E.shape[0], 1)).T, ua.T)).T
    xmean = np.array(model.step(xk, clipped_moments(uk, 1.0)["m"])).ravel()
    xcov = np.cov(xn.T)
    Fu = np.array(model.jac_u(xk, uk))
    cov_model = Fu @ np.diag(clipped_moments(uk, 1.0)["s2"]) @ Fu.T
    se = np.sqrt(np.diag(xcov) / E.shape[0]) + 1e-300
    act = np.abs(Fu).sum(axis=1) > 0
    report("mean dynamics F(x, m(u)) vs MC mean of F(x, u~) (in s.e., noisy rows)",
           float(np.max(np.abs(xn.mean(0) - xmean)[act] / se[act])), 5.0)
    report("noise covariance F_u diag(s2) F_u^T vs MC (rel)",
           float(np.abs(xcov - cov_model).max() / np.abs(cov_model).max()), 1e-2)
    r0 = ilqg(model, nlp.u, 0.0)
    report("iLQG sigma = 0 from the NLP optimum: J vs NLP (rel, negative = lower)",
           (r0["J_pred"] - nlp.cost.total) / nlp.cost.total, 1e-6)
    rr = ilqg(model, np.tile(setup["a0"], (N, 1)), 0.0)
    res["ilqg_sigma0_from_rest_vs_nlp"] = {"value": (rr["J_pred"] - nlp.cost.total) / nlp.cost.total}
    if verbose:
        print(f"  info iLQG sigma = 0 from rest vs NLP optimum (rel): {res['ilqg_sigma0_from_rest_vs_nlp']['value']:+.3e}")
    # lam^T F_xx (second-order model) against central differences of lam^T F_x
    # (at a state away from the plant's branch points: F has if_else in the force-velocity
    # curve at v = 0 and in the activation factor at a = 0, where F_xx jumps)
    lam = rng.standard_normal(n)
    xk = np.concatenate([model.x0[:2] + [0.1, -0.2], [0.7, -0.4], np.full(m, 0.3)])
    Hxx = np.array(model.lam_hess(xk, uk, lam)[0])
    fx = ca.Function("Fx", [model.step.sx_in(0), model.step.sx_in(1)],
                     [ca.jacobian(model.step(model.step.sx_in(0), model.step.sx_in(1)), model.step.sx_in(0))])
    def cdiff(h):
        return np.column_stack([(lam @ np.array(fx(xk + h * e, uk)) - lam @ np.array(fx(xk - h * e, uk))) / (2 * h)
                                for e in np.eye(n)])
    fd = (4 * cdiff(1e-4) - cdiff(2e-4)) / 3           # Richardson: O(h^4)
    report("lam^T F_xx vs central differences of lam^T F_x (rel)", np.abs(Hxx - fd).max() / np.abs(Hxx).max(), 1e-6)
    # the prediction of a fixed policy whose nominal controls stay inside (0, 1)
    # (u_bar = clip(NLP, 0.05, 0.95), its full gains), so that neither clip acts at small
    # sigma: Monte Carlo with antithetic pairs (the O(sigma) part of the cost cancels, the
    # O(sigma^2) mean remains) against the second-order model (exact to O(sigma^2)), and the
    # iLQG (Gauss-Newton dynamics) model's value-function noise terms against its own forward
    # covariance propagation (the same model, two ways)
    ub_in = np.clip(nlp.u, 0.05, 0.95)
    E = np.random.default_rng(11).standard_normal((2000, N, m))
    E = np.concatenate([E, -E])
    for s_small, lim_cov, lim_mc in ((0.01, 1e-2, 5e-2), (0.05, 1e-1, 1e-1)):
        xin = model.open_loop(ub_in, s_small)
        d_in = _derivs(model, xin, ub_in, s_small)
        bp = backward(model, d_in, ub_in, 1e-6, np.zeros((N, m)))
        Jg, dd = predicted_cost(model, xin, ub_in, bp["L_full"], s_small)
        Js, _ = predicted_cost(model, xin, ub_in, bp["L_full"], s_small, dynamics="second_order")
        Jc = covariance_prediction(model, dd, bp["L_full"])
        pol_s = {"u": ub_in, "x": xin, "L": bp["L_full"]}
        sim = model.simulate(pol_s, E, s_small)
        c = sim["cost"]
        pair = 0.5 * (c[:2000] + c[2000:])
        J0 = dd["J_nom"]
        ex_mc, se_mc = pair.mean() - J0, pair.std() / np.sqrt(pair.size)
        res[f"prediction_sigma_{s_small}"] = {"mc_mean": float(c.mean()), "mc_se_antithetic": float(se_mc),
                                             "predicted_gn": Jg, "predicted_second_order": Js,
                                             "covariance_gn": Jc, "mean_trajectory_cost": J0}
        report(f"sigma = {s_small}: noise part of E[J], iLQG value function vs its forward covariance (rel)",
               abs(Jg - Jc) / abs(Jc - J0), lim_cov)
        report(f"sigma = {s_small}: noise part of E[J], second-order model vs Monte Carlo (4000 antithetic, rel)",
               abs(Js - J0 - ex_mc) / abs(ex_mc), lim_mc)
        if verbose:
            print(f"    (E[J] - J(x_bar, u_bar): second-order {Js - J0:.4e}, iLQG {Jg - J0:.4e}, "
                  f"iLQG covariance {Jc - J0:.4e}, MC {ex_mc:.4e} +- {se_mc:.1e}; "
                  f"commands at a bound {int(((sim['u'] <= 0) | (sim['u'] >= 1)).sum())})")
    # box QP against a brute-force check (scipy)
    from scipy.optimize import minimize
    err_qp = 0.0
    rng = np.random.default_rng(5)
    for _ in range(50):
        A = rng.standard_normal((6, 6))
        H = A @ A.T + 0.1 * np.eye(6)
        g = rng.standard_normal(6) * 3
        lo, hi = -rng.random(6), rng.random(6)
        x, *_ = box_qp(H, g, lo, hi)
        ref = minimize(lambda v: 0.5 * v @ H @ v + g @ v, np.zeros(6), jac=lambda v: H @ v + g,
                       bounds=list(zip(lo, hi)), method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-12})
        err_qp = max(err_qp, (0.5 * x @ H @ x + g @ x) - ref.fun)
    report("box QP objective vs L-BFGS-B (<= 0 is better)", err_qp, 1e-9)
    res["all_ok"] = all(v.get("ok", True) for v in res.values() if isinstance(v, dict))
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--targets", default=None, help="comma-separated target indices (default: all)")
    ap.add_argument("--out", default=None, help="JSON output file (written whole, temp file + rename)")
    ap.add_argument("--selftest", action="store_true", help="run the checks and exit")
    ap.add_argument("--train-rollouts", type=int, default=200)
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    if args.selftest:
        t0 = time.perf_counter()
        res = selftest()
        print(f"selftest {'PASSED' if res['all_ok'] else 'FAILED'} in {time.perf_counter() - t0:.1f} s")
        if args.out:
            write_json(args.out, {"selftest": res})
        return 0 if res["all_ok"] else 1
    t0 = time.perf_counter()
    o, setup = fig6_setup()
    targets = (list(range(len(setup["targets"]))) if args.targets is None
               else [int(s) for s in args.targets.split(",")])
    per = []
    for i in targets:
        r = solve_target(i, o, setup, sigma=float(o["noise_sigma"]), train_rollouts=args.train_rollouts,
                         verbose=args.verbose)
        per.append(r)
        print(f"target {i}: eval {r['eval_mean']:.4e} +- {r['eval_se']:.1e}  predicted {r['predicted']:.4e}  "
              f"chosen {r['chosen']}  ({r['seconds']:.0f} s, hocp.simulate check {r['hocp_simulate_max_rel_diff']:.1e})",
              flush=True)
    out = {"method": "iLQG, clipped control-multiplicative noise (benchmarks/independent_noisy_reference.py)",
           "sigma": float(o["noise_sigma"]), "seed": SEED, "eval_rollouts": EVAL_ROLLOUTS,
           "train_seed": f"default_rng([{SEED}, i, {TRAIN_SALT}])",
           "eval_seed": f"default_rng([{SEED}, i]), standard_normal(6) per step, rollout-major",
           "targets": {str(r["target"]): r for r in per},
           "eval_mean_per_target": [r["eval_mean"] for r in per],
           "seconds": time.perf_counter() - t0}
    if args.out:
        write_json(args.out, out)
    print(f"total {out['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
