"""Figure 7 / Section 5.3: internal dynamics and sensorimotor synergies of the telescopic arm.

The plant is :func:`hocp.plants.telescopic.telescopic_arm` (docs/plants.md, telescopic_arm), linear:
x' = A x + B u, discretised with Euler at ``dt`` (Ad = I + dt A, Bd = dt B, eq. 16).

1. **Optimal gain L°** (3x9): infinite-horizon discrete LQR for the per-step cost
   x^T Q x + u^T R u, Q = H^T H, H = [1, 1, 0, 0, 0, 0, 0, 0, -1], R = ``R`` I. The states
   ``one`` and ``p_star`` are uncontrollable with eigenvalue 1, so a DARE solver does not
   apply; the Riccati recursion (:func:`hocp.lqr.tvlqr`) is iterated in chunks until the
   first gain stops changing (relative change <= ``riccati_tol``). Its SVD gives the
   singular values and K°, H° (:func:`hocp.analysis.gain_synergies`, eq. 63).
2. **Hierarchical gain** L = K g H (eq. 62): y = H x (eq. 61), high level y' = v, cost y^2.
   H B = 0 (third-order plant), so the low level uses the predictive B~ = T(dt A) B
   (Section 3.2, :class:`hocp.derive.Derivation`) and K = (H B~)^dagger_R, the R-weighted
   pseudo-inverse of eq. 11 (:func:`hocp.lowlevel.weighted_pinv_solve`, c = 1). As in the
   paper, u = K v omits the drift term -H a~ (the implicit form, eq. 37). The gain g of
   v = g y comes from ``gain_method``:

   - ``scalar_lq`` (default): scalar discrete LQ on y+ = y + dt v with stage cost
     dt (y^2 + r_v v^2), r_v = K^T R K (the low-level control cost of eq. 34 per unit v).
   - ``min_cost``: g minimising the hierarchical closed loop's exact expected cost
     E sum dt (y^2 + u^T R u), averaged over ``cost_targets`` target realisations (the
     implicit method's spirit: judged on the real plant, not on y' = v), by bounded Brent
     search on (g_critical, 0), g_critical the mean-square stability limit.

   Both values (and both expected costs) are always reported.
3. **Simulation** (Figure 7 c, d): u = L° x and u = L x on the Euler plant with
   control-multiplicative noise u (1 + ``noise_sigma`` eps), ``rollouts`` rollouts over
   ``horizon`` seconds from the passive rest state (q1 = q2 = 0.2, hand at 0.4 m). The target
   p* is set externally each step: one Brownian path (diffusion ``target_sigma`` m/sqrt(s))
   smoothed by a Gaussian kernel of s.d. ``target_smoothing`` s (0: raw Brownian motion),
   shifted to start at ``target_start``. The same target and the same noise draws (common
   random numbers) serve both controllers. Exact means and covariances are propagated
   alongside (x+ = M x + Bd diag(sigma eps) L x is linear with multiplicative noise, so the
   second moments obey a closed recursion).

summary.json ``study`` keys:

- ``dt``, ``R``, ``horizon``, ``steps``, ``noise_sigma``, ``rollouts``, ``seed``
- ``singular_values`` (3, of L°), ``singular_values_paper`` ([447.6, 1.9, 0]),
  ``singular_values_by_dt`` {dt: [3]} for the ``dt_sweep`` time steps (and ``dt``)
- ``riccati`` {steps, gain_change}: iterations to convergence and the last relative change
- ``L_opt`` (3x9), ``H_opt`` and ``K_opt`` (unit leading right / left singular vectors,
  signed so that H_opt . H > 0 and L° ~ s1 K_opt H_opt^T), ``null_control`` (unit left
  null vector of L°: analytically (1, 1, -1)/sqrt(3), actuations that exert no net force)
- ``H`` (the task row), ``HB_tilde`` (1x3), ``K`` (3, eq. 11), ``constraint_residual``
  |H B~ K - 1|, ``r_v``, ``g`` (used), ``g_scalar_lq``, ``g_min_cost``, ``gain_method``,
  ``L`` (3x9), ``L_singular_value``
- ``cos_H`` = |cos(H, H_opt)|, ``cos_K`` = |cos(K, K_opt)|, ``sign_consistent`` (the
  rank-one factors of L and L° point the same way: sign(g) K . K_opt > 0)
- ``spectral_radius`` {optimal, hierarchical}: of the closed loop on the 7 controllable
  states (q, dq, a); the states one and p* keep eigenvalue 1. ``ms_spectral_radius``: of
  the second-moment map under the noise (mean-square stability). ``g_critical``: the
  mean-square stability limit of g.
- ``expected_cost`` {optimal, hierarchical, hierarchical_scalar_lq, hierarchical_min_cost}:
  exact E sum dt (y^2 + u^T R u) averaged over ``cost_targets`` realisations of the target
  (a separate random stream); ``expected_cost_shown_target`` (exact) and ``simulated_cost``
  (Monte Carlo mean) on the target of the figure. Not an optimality test: L° is optimal for
  a Brownian target without multiplicative noise (certainty-equivalent LQG), not for a
  smoothed target under 100% control-multiplicative noise.
- ``hand_rms_error`` {optimal, hierarchical}: RMS over rollouts and time of H - p*
- ``hand_std``, ``elbow_std`` {optimal, hierarchical}: RMS over time of the across-rollout
  standard deviation (ddof 1) of the hand (q1 + q2) and of the elbow (q1); their exact
  values from the moment recursion under ``hand_std_exact``, ``elbow_std_exact``
- ``target`` {start, sigma, smoothing, excursion (max - min of p*), rms_step}
- ``seconds``
"""
from __future__ import annotations

import time

import numpy as np

from ..noise import MAX_SIGMA
from . import MAX_WEIGHT
from ..errors import SpecError
from ..lqr import converged_lqr_gain
from . import StudyOutput, StudyType, executor_or_serial, register_study

__all__ = ["telescopic_linear", "converged_lqr_gain", "lowlevel_gain", "scalar_lq_gain",
           "make_target", "expected_moments", "simulate_rollouts", "min_cost_gain", "run"]

SINGULAR_VALUES_PAPER = [447.6, 1.9, 0.0]     # Section 5.3
STATE = {"q1": 0, "q2": 1, "one": 7, "p_star": 8}
CONTROLLABLE = slice(0, 7)


def telescopic_linear(dt: float) -> dict:
    """A, B, their Euler discretisation, the task row H, B~ = T(dt A) B and the rest state."""
    from ..derive import Derivation
    from ..model import Task
    from ..plants.telescopic import telescopic_arm
    pl = telescopic_arm()
    S = pl.sym
    task = Task(pl, S["q1"] + S["q2"] - S["p_star"], outputs=["y"], name="tracking_error")
    p = S.param_vector()
    x_ref = np.zeros(pl.n_x)
    x_ref[STATE["one"]] = 1.0
    d = Derivation(task, dt, x_ref=x_ref).at(x_ref, p)
    A, B = d["A"], np.array(pl.B(x_ref, p), float)
    # passive rest (u = 0, a(x) = 0) with one = 1, p* = 0: solve the controllable block
    x_rest = x_ref.copy()
    x_rest[CONTROLLABLE] = np.linalg.solve(A[CONTROLLABLE, CONTROLLABLE], -A[CONTROLLABLE, STATE["one"]])
    return {"A": A, "B": B, "Ad": np.eye(pl.n_x) + dt * A, "Bd": dt * B, "H": d["H"].ravel(),
            "HB": d["HB"], "HB_tilde": d["HB_tilde"], "B_tilde": d["B_tilde"], "x_rest": x_rest,
            "plant": pl, "task": task, "dt": float(dt)}


def lowlevel_gain(lin: dict, R: float) -> np.ndarray:
    """K = (H B~)^dagger_R: u = K v solves H B~ u = v with least u^T R u (eq. 11)."""
    from ..lowlevel import weighted_pinv_solve
    K = weighted_pinv_solve(lin["HB_tilde"], np.ones(1), R * np.eye(3))
    if K is None:
        raise SpecError("study", "H B~ is rank deficient: the low level cannot realise v")
    return K


def scalar_lq_gain(dt: float, r_v: float) -> float:
    """v = g y for y+ = y + dt v, stage cost dt (y^2 + r_v v^2) (scalar DARE)."""
    from scipy.linalg import solve_discrete_are
    a, b, q, r = np.eye(1), np.array([[dt]]), np.array([[dt]]), np.array([[dt * r_v]])
    P = solve_discrete_are(a, b, q, r)
    return float(-(b.T @ P @ a)[0, 0] / (r + b.T @ P @ b)[0, 0])


def make_target(rng: np.random.Generator, steps: int, dt: float, start: float, sigma: float,
                smoothing: float) -> np.ndarray:
    """p*(t_k), k = 0..steps: a Brownian path (diffusion sigma), Gaussian-smoothed, from start."""
    from scipy.ndimage import gaussian_filter1d
    w = np.concatenate([[0.0], np.cumsum(sigma * np.sqrt(dt) * rng.standard_normal(steps))])
    if smoothing > 0:
        w = gaussian_filter1d(w, smoothing / dt, mode="nearest")
    return start + w - w[0]


def expected_moments(lin: dict, L, x0, targets, sigma: float, R: float) -> dict:
    """Exact mean and covariance of u = L x under u (1 + sigma eps) with p* set to each target
    (:func:`hocp.lqr.closed_loop_moments`). ``targets`` is (N+1,) or a batch (T, N+1). Returns
    the means (T, N+1, 9), the variances of hand and elbow (T, N+1) and the expected costs
    sum_k dt (y_k^2 + u_k^T u_k R) (T,), batch axis dropped for a single target."""
    from ..lqr import closed_loop_moments
    mo = closed_loop_moments(lin["Ad"], lin["Bd"], L, lin["H"], x0, STATE["p_star"], targets, sigma, R, lin["dt"])
    S = mo["cov"]
    out = {"mean": mo["mean"], "var_hand": S[:, :, 0, 0] + 2 * S[:, :, 0, 1] + S[:, :, 1, 1],
           "var_elbow": S[:, :, 0, 0], "cost": mo["cost"]}
    return {k: v[0] for k, v in out.items()} if np.ndim(targets) == 1 else out


def simulate_rollouts(lin: dict, L, x0, target, eps: np.ndarray, sigma: float, R: float) -> dict:
    """Monte Carlo rollouts of u = L x with u_applied = u (1 + sigma eps[k, r]), p* set each step
    (:func:`hocp.lqr.closed_loop_rollouts`; ``eps`` (steps, rollouts, 3)): x (rollouts,
    steps+1, 9), u (commanded) and the per-rollout cost sum_k dt (y_k^2 + u_k^T u_k R)."""
    from ..lqr import closed_loop_rollouts
    return closed_loop_rollouts(lin["Ad"], lin["Bd"], L, lin["H"], x0, STATE["p_star"], target, eps, sigma, R,
                                lin["dt"])


def _spectral_radius(lin: dict, L) -> float:
    M = (lin["Ad"] + lin["Bd"] @ L)[CONTROLLABLE, CONTROLLABLE]
    return float(np.abs(np.linalg.eigvals(M)).max())


def ms_spectral_radius(lin: dict, L, sigma: float) -> float:
    """Mean-square stability under the noise on the controllable states
    (:func:`hocp.lqr.ms_spectral_radius`)."""
    from ..lqr import ms_spectral_radius as radius
    c = CONTROLLABLE
    return radius((lin["Ad"] + lin["Bd"] @ L)[c, c], lin["Bd"][c], L[:, c], sigma)


def min_cost_gain(lin: dict, K, x0, targets, sigma: float, R: float) -> tuple[float, float, float]:
    """g < 0 minimising the mean exact expected cost of L = K g H over a batch of targets, on
    the mean-square stable side (:func:`hocp.lqr.min_cost_scalar_gain`). Returns (g, its mean
    expected cost, g_crit)."""
    from ..errors import SolverError
    from ..lqr import min_cost_scalar_gain
    try:
        return min_cost_scalar_gain(K, lin["H"], lambda L: expected_moments(lin, L, x0, targets, sigma, R)["cost"].mean(),
                                    lambda L: ms_spectral_radius(lin, L, sigma) < 1.0)
    except SolverError:
        raise SpecError("study", "the hierarchical loop is stable for every g: no bracket") from None


def _validate(o: dict) -> None:
    if not 0 < o["dt"] <= 0.04:
        raise SpecError("study.dt", f"must lie in (0, 0.04] s (Euler stability of the 40 ms "
                        f"activations), found {o['dt']}")
    for i, d in enumerate(o["dt_sweep"]):
        if not 0 < d <= 0.04:
            raise SpecError(f"study.dt_sweep[{i}]", f"must lie in (0, 0.04] s, found {d}")
    if not 0 < o["R"] <= MAX_WEIGHT:
        raise SpecError("study.R", f"must lie in (0, {MAX_WEIGHT:g}], found {o['R']}")
    steps = o["horizon"] / o["dt"]
    if not 1 <= steps <= 1_000_000:
        raise SpecError("study.horizon", f"horizon / dt must give 1..1e6 steps, found {steps:g}")
    if not 1 <= o["rollouts"] <= 10_000:
        raise SpecError("study.rollouts", f"must be between 1 and 10000, found {o['rollouts']}")
    for key, top in (("noise_sigma", MAX_SIGMA), ("target_sigma", 10.0), ("target_smoothing", o["horizon"])):
        if not 0 <= o[key] <= top:
            raise SpecError(f"study.{key}", f"must lie in [0, {top:g}], found {o[key]}")
    if o["gain_method"] not in ("scalar_lq", "min_cost"):
        raise SpecError("study.gain_method", f"expected scalar_lq or min_cost, found {o['gain_method']!r}")
    if not 0 < o["riccati_tol"] < 1e-3:
        raise SpecError("study.riccati_tol", f"must lie in (0, 1e-3), found {o['riccati_tol']}")
    if not 1 <= o["cost_targets"] <= 1000:
        raise SpecError("study.cost_targets", f"must be between 1 and 1000, found {o['cost_targets']}")
    if o["plot_rollouts"] < 0:
        raise SpecError("study.plot_rollouts", "must be >= 0")


def _optimal(dt: float, R: float, tol: float, lin: dict | None = None) -> dict:
    lin = telescopic_linear(dt) if lin is None else lin
    H = lin["H"]
    L, P, steps, change = converged_lqr_gain(lin["Ad"], lin["Bd"], np.outer(H, H), R * np.eye(3), tol=tol)
    return {"L": L, "P": P, "steps": steps, "change": change, "lin": lin}


def _signed_synergies(L_opt: np.ndarray, H: np.ndarray) -> dict:
    """Leading singular triple of L° with H_opt . H > 0 (L° ~ s1 K_opt H_opt^T) and the null vector."""
    from ..analysis import gain_synergies
    syn = gain_synergies(L_opt)
    sgn = 1.0 if syn["H"] @ H >= 0 else -1.0
    U = np.linalg.svd(L_opt)[0]
    null = U[:, 2] * (1.0 if U[0, 2] >= 0 else -1.0)
    return {"s": syn["singular_values"], "H": sgn * syn["H"], "K": sgn * syn["K"], "null": null}


def _stats(X: np.ndarray, target: np.ndarray) -> dict:
    hand, elbow = X[:, :, 0] + X[:, :, 1], X[:, :, 0]
    ddof = 1 if X.shape[0] > 1 else 0
    return {"hand_rms_error": float(np.sqrt(np.mean((hand - target) ** 2))),
            "hand_std": float(np.sqrt(np.mean(hand.var(axis=0, ddof=ddof)))),
            "elbow_std": float(np.sqrt(np.mean(elbow.var(axis=0, ddof=ddof))))}


def _hierarchy(o: dict, lin: dict, x0, ensemble) -> dict:
    K = lowlevel_gain(lin, o["R"])
    r_v = float(K @ (o["R"] * K))
    g_lq = scalar_lq_gain(o["dt"], r_v)
    g_mc, _, g_crit = min_cost_gain(lin, K, x0, ensemble, o["noise_sigma"], o["R"])
    g = g_lq if o["gain_method"] == "scalar_lq" else g_mc
    KH = np.outer(K, lin["H"])
    return {"K": K, "KH": KH, "r_v": r_v, "g_scalar_lq": g_lq, "g_min_cost": g_mc, "g_critical": g_crit,
            "g": g, "L": g * KH}


def _targets(o: dict, steps: int, rng: np.random.Generator, n: int) -> np.ndarray:
    return np.array([make_target(rng, steps, o["dt"], o["target_start"], o["target_sigma"],
                                 o["target_smoothing"]) for _ in range(n)])


def _sv_unit(o: dict, d: float, progress=None) -> list:
    """Singular values of the optimal gain at time step d (one unit of the dt sweep)."""
    return np.linalg.svd(_optimal(d, float(o["R"]), o["riccati_tol"])["L"], compute_uv=False).tolist()


def run(o: dict, progress=None, executor=None) -> StudyOutput:
    t0 = time.perf_counter()
    dt, R, sigma = float(o["dt"]), float(o["R"]), float(o["noise_sigma"])
    steps = int(round(o["horizon"] / dt))
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(o["seed"]).spawn(3)]
    opt = _optimal(dt, R, o["riccati_tol"])
    lin = opt["lin"]
    target = _targets(o, steps, rngs[0], 1)[0]          # the target shown in Figure 7(c, d)
    ensemble = _targets(o, steps, rngs[2], o["cost_targets"])   # for expected costs and min_cost
    x0 = lin["x_rest"].copy()
    x0[STATE["p_star"]] = o["target_start"]
    hier = _hierarchy(o, lin, x0, ensemble)
    laws = {"optimal": opt["L"], "hierarchical": hier["L"]}
    eps = rngs[1].standard_normal((steps, o["rollouts"], 3))
    res = {"opt": opt, "lin": lin, "hier": hier, "syn": _signed_synergies(opt["L"], lin["H"]),
           "target": target, "steps": steps,
           "sims": {k: simulate_rollouts(lin, L, x0, target, eps, sigma, R) for k, L in laws.items()},
           "exact": {k: expected_moments(lin, L, x0, target, sigma, R) for k, L in laws.items()},
           "ensemble_cost": {k: float(expected_moments(lin, L, x0, ensemble, sigma, R)["cost"].mean())
                             for k, L in {**laws, "hierarchical_scalar_lq": hier["g_scalar_lq"] * hier["KH"],
                                          "hierarchical_min_cost": hier["g_min_cost"] * hier["KH"]}.items()},
           "ms_radius": {k: ms_spectral_radius(lin, L, sigma) for k, L in laws.items()}}
    dts = sorted({float(d) for d in o["dt_sweep"]} | {dt})
    sv = executor_or_serial(executor).map(_sv_unit, [d for d in dts if d != dt], context=o,
                                          names=[f"dt = {d:g}" for d in dts if d != dt])
    sv_by = dict(zip([d for d in dts if d != dt], sv))
    res["sv_by_dt"] = {f"{d:g}": (res["syn"]["s"].tolist() if d == dt else sv_by[d]) for d in dts}
    study = _study_dict(o, res)
    study["seconds"] = time.perf_counter() - t0
    arrays = {"t": dt * np.arange(steps + 1), "target": target, "L_opt": opt["L"], "L": hier["L"],
              "K": hier["K"], "H_opt": res["syn"]["H"], "K_opt": res["syn"]["K"]}
    for k, sim in res["sims"].items():
        arrays[f"{k}/x"], arrays[f"{k}/u"] = sim["x"], sim["u"]
        arrays[f"{k}/mean_exact"] = res["exact"][k]["mean"]
    if progress is not None:
        progress(1)
    from .fig7_figures import figure
    return StudyOutput(study=study, arrays=arrays, figures={"fig7": figure(study, arrays, o["plot_rollouts"])})


def _study_dict(o: dict, res: dict) -> dict:
    from ..analysis import cosine
    lin, opt, hier, syn, target = res["lin"], res["opt"], res["hier"], res["syn"], res["target"]
    H, K, L = lin["H"], hier["K"], hier["L"]
    stats = {k: _stats(sim["x"], target) for k, sim in res["sims"].items()}
    per = lambda key: {k: v[key] for k, v in stats.items()}  # noqa: E731
    exact_std = lambda key: {k: float(np.sqrt(np.mean(v[key]))) for k, v in res["exact"].items()}  # noqa: E731
    return {
        "dt": o["dt"], "R": o["R"], "horizon": o["horizon"], "steps": res["steps"],
        "noise_sigma": o["noise_sigma"], "rollouts": o["rollouts"], "seed": o["seed"],
        "singular_values": syn["s"].tolist(), "singular_values_paper": SINGULAR_VALUES_PAPER,
        "singular_values_by_dt": res["sv_by_dt"],
        "riccati": {"steps": opt["steps"], "gain_change": opt["change"]},
        "L_opt": opt["L"].tolist(), "H_opt": syn["H"].tolist(), "K_opt": syn["K"].tolist(),
        "null_control": syn["null"].tolist(),
        "H": H.tolist(), "HB_tilde": lin["HB_tilde"].ravel().tolist(), "K": K.tolist(),
        "constraint_residual": float(abs(lin["HB_tilde"].ravel() @ K - 1.0)),
        "r_v": hier["r_v"], "g": hier["g"], "g_scalar_lq": hier["g_scalar_lq"],
        "g_min_cost": hier["g_min_cost"], "g_critical": hier["g_critical"], "gain_method": o["gain_method"],
        "L": L.tolist(), "L_singular_value": float(np.linalg.norm(L, 2)),
        "cos_H": cosine(H, syn["H"]), "cos_K": cosine(K, syn["K"]),
        "sign_consistent": bool(np.sign(hier["g"]) * (K @ syn["K"]) > 0),
        "spectral_radius": {"optimal": _spectral_radius(lin, opt["L"]), "hierarchical": _spectral_radius(lin, L)},
        "ms_spectral_radius": res["ms_radius"],
        "expected_cost": res["ensemble_cost"], "cost_targets": o["cost_targets"],
        "expected_cost_shown_target": {k: v["cost"] for k, v in res["exact"].items()},
        "simulated_cost": {k: float(sim["cost"].mean()) for k, sim in res["sims"].items()},
        "hand_rms_error": per("hand_rms_error"), "hand_std": per("hand_std"), "elbow_std": per("elbow_std"),
        "hand_std_exact": exact_std("var_hand"), "elbow_std_exact": exact_std("var_elbow"),
        "target": {"start": o["target_start"], "sigma": o["target_sigma"], "smoothing": o["target_smoothing"],
                   "excursion": float(target.max() - target.min()),
                   "rms_step": float(np.sqrt(np.mean(np.diff(target) ** 2)))},
    }


register_study(StudyType(
    name="fig7_synergies",
    description="Section 5.3 / Figure 7: synergies of optimal vs hierarchical control of the telescopic arm",
    defaults={"dt": 0.01, "R": 1e-5, "horizon": 5.0, "noise_sigma": 1.0, "rollouts": 20, "seed": 2005,
              "target_start": 0.4, "target_sigma": 0.1, "target_smoothing": 0.1,
              "gain_method": "scalar_lq", "cost_targets": 16, "riccati_tol": 1e-12, "dt_sweep": [0.005, 0.02],
              "plot_rollouts": 5},
    run=run, validate=_validate))
