"""Figure 6 / Section 5.2: hierarchical (y = p, y = [p; pd]) vs optimal reaching with the
six-muscle arm (:func:`hocp.plants.arm.human_arm`, docs/plants.md, human_arm).

Task (paper eq. 60): start at rest at (q1, q2) = ``q_start``, reach one of ``n_targets``
targets on a ``radius`` circle around the start hand position in ``duration`` s, per-step
cost s(t) ||p - p*||^2 + u^T R u with s(t) = 1 for t > ``s_start`` and R = ``r`` diag(PCSA)
(PCSA in cm^2; the paper gives no scale). In hocp's convention (hocp.model) the running cost
is dt [q + 1/2 u^T R_h u], so the spec maps to q = s(t) ||p - p*||^2, R_h = 2 r diag(PCSA),
and the terminal cost dt ||p(T) - p*||^2 (the state at t = T lies in the last 0.1 s too):
J = dt sum_{k=0}^{N} [s(t_k) ||p_k - p*||^2 + u_k^T R u_k] (no u_N), i.e. dt times the sum
of the paper's per-step costs. Targets are numbered counter-clockwise from +x (direction
360 i / n_targets degrees). Euler steps of ``dt`` (0.01 s, 1/5 of tau_act).

Initial state: the paper's "at rest" with a = 0 is a dead end for the hierarchy (dA/da = 0
at a = 0, so H B~ = 0 and the low level returns u = 0 forever). x0 holds the arm at rest
with a small co-contraction: a0 = argmin ||a - ``rest_activation``||^2 s.t. joint torque
m(q) T(a, l(q), 0) = 0 (IPOPT), so x0 = [q_start, 0, 0, a0] is an equilibrium of
u = a0. Every controller starts from this x0.

Built once per study (``build_solvers``; the targets are CasADi parameters, every object is
bound to each target with ``bind``): the NLP, and per hierarchy its low level and the
augmented plant of its trajectory optimiser (compiled Functions; C code with ``--codegen``,
which also compiles the noise-aware reference's iLQG).

Controllers (per target):

- ``y_p``: y = p (hand position), implicit model (eq. 37) with G = I (v: the control-induced
  hand velocity of one step), predictive a~, B~ (H B = 0 for this third-order plant).
- ``y_p_pd``: y = [p; pd], implicit model with ``G_p_pd`` = ``acceleration`` (default,
  G = [0; I]: v a 2-D hand-acceleration ("force") command, eq. 51) or ``identity``. The
  position rows are implied by the velocity rows (p' = pd, eq. 52) and left out of the
  constraint (hocp.lowlevel), so the QP is feasible; since the row spaces of H B~ for y = p
  and y = [p; pd] coincide, both hierarchies can realise the same controls; they differ in
  what the high level sees (feedback on p only, or on p and pd).
- Both low levels (``lowlevel_p``, ``lowlevel_p_pd``, default ``qp``): the bounded QP of
  eq. 7, exact (Clarabel then the active-set polish; eq. 15 with hard bounds where it is
  infeasible), with the recruitment potential of eq. 12 (a_min = 0.01) on the activations.
- Both high levels: trajectory optimisation of v through the augmented plant
  (:class:`hocp.highlevel.trajopt.HighLevelTrajOpt`: iLQR, continuation on the control-cost
  weight 1000 ... 1), from v = 0, at most ``trajopt_max_iter`` steps per stage, relative
  ftol ``trajopt_ftol``; with ``cross_starts`` each is then re-optimised from the other's
  controls and keeps the lower cost. Feedback v = v_bar + K_y (y - y_bar), K_y = K_x H^+;
  with ``noise_aware_hierarchy`` the gains are the best on ``tuning_rollouts`` training
  rollouts (seeds apart from the evaluation's) among gains designed for sigma in 0, 0.5, 1, 2.
  With ``noisy_design_floors`` (opt-in, e.g. [0.05, 0.1]) the candidates under noise also
  include, for each floor, the same design made with every command bounded below by it
  (:func:`floored`: constraint tightening, a minimum co-contraction) with its gains: the noisy
  rollouts run the best of all on the training rollouts, always through the hierarchy's own
  low level (bounds [0, 1]); the deterministic rollout stays the design's own nominal. The
  noisy cost sits in the steps where the bounded QP is infeasible, which cluster where the
  nominal holds muscles at 0; [0.05, 0.1] took the mean noisy gaps from +198% / +763% to
  +140% / +513% at 2.8x the study's time (docs/reproduction.md, section 5). With
  ``noisy_design_recruitment`` (opt-in, e.g. [0.1]) the candidates also include, for each
  a_min, the design made on a low level whose recruitment potential (eq. 12) holds that
  a_min instead of 0.01, on the same reach with the control cost r times
  ``noisy_design_effort`` (default 1; its nominals named ``recruitment_A/...``, run the same
  way): a nominal that keeps the muscles further from 0 and commands less, whose hand
  accelerations the bounded QP can still realise when the noise moves the activations.
- ``optimal``: the full NLP (:class:`hocp.optimal.OptimalControl`, IPOPT, objective scaled
  by 0.1 / r) solved from u = 0 and re-solved from each hierarchy's trajectory; the lowest
  cost is the optimum (the NLP has local minima). Its deterministic rollout is that optimum;
  under noise (``noise_aware``) its feedback is the best on the training rollouts among TVLQR
  gains for the same sigmas and the iLQG nominal with its gains
  (:func:`hocp.optimal.noise_tuned_feedback`).
- ``warm_start_check``: each hierarchy is also optimised from the v that reproduces the
  optimum's u (``cost_warm``): how close the hierarchical family can get to the optimum.

Noise: ``rollouts`` rollouts per controller and target, u (1 + ``noise_sigma`` eps) clipped
to [0, 1], common random numbers across controllers (seed ``[seed, target]``).

summary.json ``study`` keys (costs in hocp's convention, J above; lengths in m):

- ``cost``, ``cost_noisy`` {y_p, y_p_pd, optimal}: means over targets (deterministic; noisy
  means over rollouts and targets); ``cost_per_target``, ``cost_noisy_per_target``,
  ``cost_noisy_median_per_target`` (lists)
- ``gap``, ``gap_noisy`` {y_p, y_p_pd}: mean cost / mean optimal cost - 1;
  ``gap_per_target``, ``gap_noisy_per_target``, ``gap_noisy_median_over_targets``
- ``cost_warm``, ``gap_warm`` {y_p, y_p_pd} (with ``warm_start_check``)
- ``activation_similarity`` {y_p, y_p_pd}: Pearson correlation of the deterministic
  (open-loop) control maps u (targets x time x muscles, flattened) with the optimum's;
  ``activation_similarity_temporal``: mean over muscles and targets of the correlation of the
  time courses (where both vary); ``activation_similarity_muscle`` {c: {muscle: r}}
- ``final_error``, ``final_error_noisy`` {c}: mean |p(T) - p*|; ``final_error_per_target``
- ``lowlevel`` {y_p, y_p_pd}: form, G, statuses and fallbacks of the deterministic and noisy
  rollouts (counts of steps), ``steps``, ``trajopt_rollouts`` (compiled / stepwise / resumed
  steps), ``compiled_vs_clarabel_max_du`` (the designed, compiled trajectories replayed with
  Clarabel at every step)
- ``u_range`` {c}: [min, max] of the commanded and applied controls over all rollouts
- ``trajopt`` {y_p, y_p_pd}: statuses (counts), iterations and iterations per stage,
  feedback_mu, the chosen gains and their training costs, per target
- ``optimal_nlp``: statuses of the zero start, ``best_start`` per target, the chosen feedback
  and its training costs; per target the chosen one's ``predicted_noisy_cost`` (its model's
  E[J]), ``training_noisy_cost`` (its mean on the 200 training rollouts), ``prediction_error``
  and ``prediction_error_se`` (predicted / evaluation mean - 1 and its standard error from the
  40 draws) and ``prediction_error_training`` (predicted / training mean - 1)
- ``timing``: {y_p, y_p_pd: {build_s, design_s, feedback_s (the gain tuning and each
  hierarchy's share of the extra designs for the noise)}, optimal: {build_s, solve_s (the
  zero-start NLP), restarts_s, feedback_s}} (lists per target), ``design_over_solve`` (ratio
  of the medians)
- ``targets`` (n x 2), ``start_hand``, ``x0``, ``rest_activation``, ``R_hocp`` (diag of
  R_h), ``dt``, ``steps``, ``r``, ``noise_sigma``, ``rollouts``, ``seed``, ``seconds``
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from .. import _interrupt
from ..noise import MAX_SIGMA
from . import MAX_WEIGHT
from ..errors import SpecError
from ..optimal.nlp import OK_STATUSES
from . import StudyOutput, StudyType, register_study

__all__ = ["CONTROLLERS", "rest_activation", "reaching_setup", "floored", "with_effort", "eq60_cost", "reach_target",
           "activation_similarity", "run"]

CONTROLLERS = ("y_p", "y_p_pd", "optimal")
LABELS = {"y_p": "hierarchical y = p", "y_p_pd": "hierarchical y = [p; pd]", "optimal": "optimal"}
HIERARCHIES = ("y_p", "y_p_pd")
#: design noise levels of the candidate feedback gains, for the optimum and the hierarchies
TUNING_SIGMAS = (0.0, 0.5, 1.0, 2.0)


def rest_activation(q, base: float) -> np.ndarray:
    """a0 = argmin ||a - base||^2 s.t. m(q) T(a, l(q), 0) = 0, 0 <= a <= 1 (IPOPT, tol 1e-12)."""
    from ..plants.arm import arm_functions
    af = arm_functions()
    a = ca.SX.sym("a", 6)
    tau = af.torque(np.asarray(q, float), np.zeros(2), a)
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-12, "print_time": False}
    solver = ca.nlpsol("rest_activation", "ipopt", {"x": a, "f": ca.sumsqr(a - base), "g": tau}, opts)
    with _interrupt.guard():
        sol = solver(x0=np.full(6, float(base)), lbx=0.0, ubx=1.0, lbg=0.0, ubg=0.0)
    ak, t = np.array(sol["x"], float).ravel(), np.array(sol["g"], float).ravel()
    if not solver.stats()["success"] or np.abs(t).max() > 1e-9 or ak.min() <= 1e-6:
        raise SpecError("study.rest_activation", f"no positive rest co-contraction near {base} "
                        f"(found a = {np.round(ak, 4).tolist()}, torque {t.tolist()})")
    return ak


def reaching_setup(o: dict) -> dict:
    """Plant, tasks y = p and y = [p; pd], eq. 60 cost, x0 and targets (module docstring)."""
    import hocp
    from ..plants.arm import ARM_DEFAULTS, MUSCLES, human_arm
    pl = human_arm(extra_params={"px_star": 0.0, "py_star": 0.0})
    S, sig = pl.sym, pl.signals
    p = ca.vertcat(sig["hand_x"], sig["hand_y"])
    a0 = rest_activation(o["q_start"], o["rest_activation"])
    x0 = np.concatenate([o["q_start"], [0.0, 0.0], a0])
    p0 = np.array(ca.Function("p", [S.x, S.p], [p])(x0, S.param_vector()), float).ravel()
    err = ca.sumsqr(p - ca.vertcat(S["px_star"], S["py_star"]))
    s = ca.if_else(S.t > o["s_start"] + 1e-9, 1.0, 0.0)
    pcsa = np.array([ARM_DEFAULTS[f"pcsa_{m}"] for m in MUSCLES])
    dt = float(o["dt"])
    cost = hocp.Cost(S, q=s * err, R=2.0 * o["r"] * pcsa, terminal=dt * err)
    tasks = {"y_p": hocp.Task(pl, p, outputs=["px", "py"], name="y_p"),
             "y_p_pd": hocp.Task(pl, ca.vertcat(p, sig["hand_vx"], sig["hand_vy"]),
                                 outputs=["px", "py", "vx", "vy"], name="y_p_pd")}
    ang = 2 * np.pi * np.arange(o["n_targets"]) / o["n_targets"]
    targets = p0 + o["radius"] * np.column_stack([np.cos(ang), np.sin(ang)])
    steps = int(round(o["duration"] / dt))
    return {"plant": pl, "tasks": tasks, "cost": cost, "x0": x0, "a0": a0, "p0": p0,
            "targets": targets, "steps": steps, "dt": dt, "pcsa": pcsa}


def _problem(setup: dict, key: str, target):
    import hocp
    return hocp.Problem(setup["plant"], setup["tasks"][key], setup["cost"], dt=setup["dt"],
                        steps=setup["steps"], x0=setup["x0"], name=f"fig6_{key}",
                        params={"px_star": float(target[0]), "py_star": float(target[1])})


def eq60_cost(t, p, u, target, r: float, pcsa, dt: float, s_start: float) -> float:
    """dt sum_k [s(t_k) ||p_k - p*||^2 + u_k^T (r diag PCSA) u_k] over k = 0..N (u to N-1),
    computed directly from a hand path p (N+1, 2) and controls u (N, 6) (for tests)."""
    s = (np.asarray(t) > s_start + 1e-9).astype(float)
    e = np.sum((np.asarray(p) - np.asarray(target)) ** 2, axis=1)
    return float(dt * (np.sum(s * e) + np.sum((np.asarray(u) ** 2) @ (r * np.asarray(pcsa)))))


def _G(key: str, o: dict):
    if key == "y_p" or o["G_p_pd"] == "identity":
        return None
    return ca.vertcat(ca.SX.zeros(2, 2), ca.SX.eye(2))


def _form(key: str, o: dict) -> str:
    return o["lowlevel_p"] if key == "y_p" else o["lowlevel_p_pd"]


def floored(setup: dict, floor: float) -> dict:
    """The same reach with the commands bounded below by ``floor`` instead of 0 (the same
    dynamics, tasks and cost): a design on it keeps every muscle co-contracted at least that
    much (constraint tightening; the noise-aware hierarchies' extra nominals)."""
    import hocp
    pl = setup["plant"]
    plf = hocp.Plant(pl.sym, pl.a_expr, pl.B_expr, u_lb=float(floor), u_ub=pl.u_ub,
                     name=f"{pl.name}_floor_{floor:g}", signals=pl.signals)
    tasks = {k: hocp.Task(plf, t.h_expr, outputs=list(t.outputs), g=t.g_expr, name=t.name)
             for k, t in setup["tasks"].items()}
    return {**setup, "plant": plf, "tasks": tasks}


def with_effort(setup: dict, o: dict, factor: float) -> dict:
    """The same reach (plant, tasks, start, targets, state cost) with the control-cost weight
    r times ``factor`` (the recruitment designs for the noise, ``noisy_design_effort``)."""
    import hocp
    if factor == 1:
        return setup
    c = setup["cost"]
    cost = hocp.Cost(setup["plant"].sym, q=c.q_expr, R=2.0 * (o["r"] * factor) * setup["pcsa"],
                     terminal=c.terminal_expr)
    return {**setup, "cost": cost}


def _noise_designs(o: dict, key: str) -> list:
    """The values of option ``key`` (``noisy_design_floors``, ``noisy_design_recruitment``): the
    noise-aware hierarchies' extra designs (none without noise or gain tuning)."""
    return list(o[key]) if o["noise_aware_hierarchy"] and o["noise_sigma"] > 0 else []


def _hierarchy_solvers(o: dict, setup: dict, codegen: bool, recruitment="auto") -> dict:
    """Per hierarchy its low level (``recruitment``: the a_min of its recruitment potential) and
    the augmented plant of its trajectory optimiser, with the seconds each build took."""
    import hocp
    from ..highlevel.trajopt import HighLevelTrajOpt
    out = {"build_s": {}, "lowlevel": {}, "augmented": {}}
    for key in HIERARCHIES:
        t1 = time.perf_counter()
        pr = _problem(setup, key, setup["targets"][0])
        ll = hocp.LowLevelController(pr, hocp.HighLevelModel.implicit_model(pr.task, _G(key, o)),
                                     form=_form(key, o), predictive="always", recruitment=recruitment)
        out["lowlevel"][key] = ll
        out["augmented"][key] = HighLevelTrajOpt(ll, codegen=codegen).plant
        out["build_s"][key] = time.perf_counter() - t1
    return out


def build_solvers(o: dict, setup: dict, codegen: bool = False) -> dict:
    """Everything built once per study (the targets are CasADi parameters): the NLP, and per
    hierarchy the low level and the augmented plant of its trajectory optimiser (compiled to C
    with ``codegen``), also on the setup of each design floor (``floors``: floor -> (setup,
    solvers)) and with each recruitment floor (``recruitment``: a_min -> (setup, solvers), the
    setup's control cost r times ``noisy_design_effort``); with the seconds each build took.
    ``codegen`` (kept as ``solvers["codegen"]``) compiles the noise-aware reference's iLQG too."""
    from ..optimal import OptimalControl
    t0 = time.perf_counter()
    pr0 = _problem(setup, "y_p", setup["targets"][0])
    out = {"ocp": OptimalControl(pr0, ipopt={"obj_scaling_factor": 0.1 / o["r"]}),
           "build_s": {"optimal": time.perf_counter() - t0}, "codegen": bool(codegen)}
    h = _hierarchy_solvers(o, setup, codegen)
    out.update(lowlevel=h["lowlevel"], augmented=h["augmented"])
    out["build_s"].update(h["build_s"])
    out["floors"], out["recruitment"] = {}, {}
    for f in _noise_designs(o, "noisy_design_floors"):
        sf = floored(setup, f)
        out["floors"][f] = (sf, _hierarchy_solvers(o, sf, codegen))
    rec = _noise_designs(o, "noisy_design_recruitment")
    setup_r = with_effort(setup, o, o["noisy_design_effort"]) if rec else setup
    for a in rec:
        out["recruitment"][a] = (setup_r, _hierarchy_solvers(o, setup_r, codegen, recruitment=a))
    return out


def _trajopt(solvers: dict, key: str, pr, o: dict, sigma: float, continuation="auto"):
    from ..highlevel.trajopt import HighLevelTrajOpt
    ll = solvers["lowlevel"][key].bind(pr)
    return HighLevelTrajOpt(ll, max_iter=o["trajopt_max_iter"], ftol=o["trajopt_ftol"],
                            tol=1e-2 * o["trajopt_ftol"], noise_sigma=sigma, continuation=continuation,
                            augmented=solvers["augmented"][key]), ll


@dataclass(frozen=True)
class _Design:
    """One hierarchy's design for one target: its trajectory optimiser, the result, the
    design seconds and the optimiser's rollout counts (summed over the runs it took)."""

    opt: object                 # HighLevelTrajOpt
    res: object                 # TrajOptResult
    seconds: float
    rollouts: dict


def _hierarchy(solvers, setup, key, target, o, U_init=None) -> _Design:
    """The trajectory-optimised high level on the bound low level for one task. ``U_init``:
    start from the v that reproduces these controls."""
    pr = _problem(setup, key, target)
    sigma = o["noise_sigma"] if o["noise_aware_hierarchy"] else 0.0
    t0 = time.perf_counter()
    # from the optimum's controls there is nothing to globalise: no continuation
    opt, ll = _trajopt(solvers, key, pr, o, sigma, "auto" if U_init is None else None)
    res = opt.solve(None if U_init is None else ll.commands_reproducing(U_init))
    return _Design(opt, res, time.perf_counter() - t0, res.rollouts)


def _cross_started(solvers, setup, target, o, designs: dict) -> dict:
    """Cheap multi-start: each hierarchy re-optimised (no continuation) from the controls the
    other one designed (both realise the same controls: the row spaces of their H B~ coincide),
    keeping the lower cost; the design time includes both runs."""
    out = {}
    for key, other in zip(HIERARCHIES, HIERARCHIES[::-1]):
        d, d2 = designs[key], _hierarchy(solvers, setup, key, target, o, designs[other].res.u)
        rollouts = {k: d.res.rollouts[k] + d2.res.rollouts[k] for k in d.res.rollouts}
        best = d2 if d2.res.cost.total < d.res.cost.total else d
        out[key] = _Design(best.opt, best.res, d.seconds + d2.seconds, rollouts)
    return out


def _designs(solvers, setup, target, o) -> dict:
    """Both hierarchies' designs for one target (cross-started with ``cross_starts``)."""
    designs = {key: _hierarchy(solvers, setup, key, target, o) for key in HIERARCHIES}
    return _cross_started(solvers, setup, target, o, designs) if o["cross_starts"] else designs


def _tuned_hierarchy(opt, res, key, o, i, nominals: dict | None = None) -> tuple:
    """The controllers for the noise (module docstring): the high level's gain tuning
    (:func:`hocp.highlevel.gains.tuned_policies`) among the gains designed for each of the
    design noise levels, on the design's nominal and on each of ``nominals`` (the extra designs
    for the noise, :func:`_variants`; name -> (optimiser, result)), on training rollouts (seeds apart from the
    evaluation's; the same procedure as the optimum's), all run by the design's own low level.
    (controller under noise, controller of the deterministic rollout (the best gains on the
    design's own nominal), record)."""
    from ..controllers import HierarchicalController
    from ..highlevel.gains import tuned_policies
    if not (o["noise_aware_hierarchy"] and o["noise_sigma"] > 0):
        ctrl = opt.controller(res, LABELS[key])
        return ctrl, ctrl, {"chosen": "gains_sigma_0", "mean_cost": {}}
    rng = np.random.default_rng(int(np.random.default_rng([o["seed"], i, 2]).integers(2**62)))
    cands, means = tuned_policies(opt, res, o["noise_sigma"], rng, o["tuning_rollouts"], candidates=TUNING_SIGMAS,
                                  nominals=nominals)
    chosen = min(means, key=means.get)
    own = min((n for n in means if not any(n.startswith(f"{p}/") for p in nominals or {})), key=means.get)
    ctrl = HierarchicalController(opt.lowlevel, cands[chosen], label=LABELS[key])
    det = ctrl if own == chosen else HierarchicalController(opt.lowlevel, cands[own], label=LABELS[key])
    return ctrl, det, {"chosen": chosen, "mean_cost": means}


def _rollouts(pr, ctrl, ctrl_det, o, i):
    """The deterministic rollout of ``ctrl_det`` (the deterministic design's controller, which
    may be ``ctrl`` itself) and the noisy rollouts of ``ctrl``."""
    import hocp
    det = hocp.simulate(pr, ctrl_det)
    rng = np.random.default_rng([o["seed"], i])      # common random numbers per target
    noisy = hocp.simulate(pr, ctrl, sigma=o["noise_sigma"], rollouts=o["rollouts"], rng=rng)
    return det, noisy


@dataclass(frozen=True)
class _Evaluation:
    """One controller on one target: the deterministic rollout's states, controls, hand path,
    cost and final hand error; the noisy rollouts' hand paths, costs and final errors; the
    range of the commanded and delivered controls; the low level's diagnostics."""

    x: np.ndarray
    u: np.ndarray
    hand: np.ndarray
    hand_noisy: np.ndarray
    cost: float
    cost_noisy: np.ndarray
    final_error: float
    final_error_noisy: np.ndarray
    u_range: tuple
    diag: dict


#: the arrays of an evaluation that trajectories.npz keeps, per controller
_ARRAYS = ("x", "u", "hand", "hand_noisy", "cost_noisy", "final_error_noisy")


def _record(det, noisy, target) -> _Evaluation:
    hand = lambda ro: ro.y[..., :2]   # noqa: E731  (both tasks start with px, py)
    return _Evaluation(x=det.x[0], u=det.u[0], hand=hand(det)[0], hand_noisy=hand(noisy),
                       cost=float(det.cost_total[0]), cost_noisy=noisy.cost_total.copy(),
                       final_error=float(np.linalg.norm(hand(det)[0, -1] - target)),
                       final_error_noisy=np.linalg.norm(hand(noisy)[:, -1] - target, axis=1),
                       u_range=(float(min(det.u.min(), noisy.u.min(), noisy.u_applied.min())),
                                float(max(det.u.max(), noisy.u.max(), noisy.u_applied.max()))),
                       diag={"deterministic": det.diagnostics, "noisy": noisy.diagnostics})


@dataclass(frozen=True)
class _HierarchyOutcome:
    """One hierarchy on one target: its controller (None once it crossed a process), the
    design's result and seconds, the gain tuning's record and seconds, the optimiser's rollout
    counts, and the largest difference between the design's controls and the Clarabel rollout's."""

    ctrl: object
    res: object                 # TrajOptResult
    seconds: float
    tuning: dict
    tuning_s: float
    rollouts: dict
    qp_check: float


@dataclass(frozen=True)
class _TargetOutcome:
    """Everything for one target (:func:`reach_target`): per hierarchy its outcome, per
    controller its evaluation, the optimum's search record and feedback choice, and
    (``warm_start_check``) each hierarchy's cost from the optimum's controls."""

    hier: dict                  # key -> _HierarchyOutcome
    runs: dict                  # controller -> _Evaluation
    best_start: str
    nlp_status: str
    best_status: str
    nlp_solve_s: float
    nlp_restarts_s: float
    tuning: dict
    tuning_s: float
    optimum_starts: dict
    warm: dict | None = None

    def data_only(self) -> "_TargetOutcome":
        """The same without the controllers (no CasADi objects cross processes)."""
        return replace(self, hier={k: replace(h, ctrl=None) for k, h in self.hier.items()})


@dataclass(frozen=True)
class _OptimumOutcome:
    """The reference for one target: its controller under noise and the deterministic
    optimum's, the winning start and its status, the zero start's status and solve seconds, the
    other starts' seconds, the feedback choice's record and seconds, every start's cost, and the
    optimum's result."""

    ctrl: object
    ctrl_det: object
    best_start: str
    best_status: str
    zero_status: str
    solve_s: float
    restarts_s: float
    tuning: dict
    tuning_s: float
    starts: dict
    result: object              # OptimalResult


def _optimum(solvers, pr, starts: dict, o: dict, i: int) -> _OptimumOutcome:
    """The reference for one target (:func:`hocp.optimal.reference.design_reference`): the NLP
    from zero, rest, a continuation on R and (``optimum_restarts``) each hierarchy's trajectory
    and random starts and hops where those disagree, the lowest cost kept; under noise (``noise_aware``) the noise-aware iLQG from the optimum,
    rest and each hierarchy, with the optimum's TVLQR, the one with the lowest mean cost on
    training rollouts (seeds apart from the evaluation's)."""
    from ..noise import ControlNoise
    from ..optimal.noise import TRAINING_ROLLOUTS
    from ..optimal.reference import design_reference
    ocp = solvers["ocp"].bind(pr)
    noise = ControlNoise.for_plant(pr.plant, o["noise_sigma"]) if o["noise_aware"] and o["noise_sigma"] > 0 else None
    eps = None if noise is None else noise.draws(np.random.default_rng([o["seed"], i, 1]), TRAINING_ROLLOUTS, pr.steps)
    from ..optimal.search import HOPS, RANDOM_STARTS, WINDINGS
    from ..optimal.search import SEARCH_STREAM
    ref = design_reference(ocp, {k: (r.x, r.u) for k, r in starts.items()} if o["optimum_restarts"] else None,
                           noise=noise, training_eps=eps, label=LABELS["optimal"],
                           random=RANDOM_STARTS if o["optimum_restarts"] else 0, hops=HOPS if o["optimum_restarts"] else 0,
                           windings=WINDINGS if o["optimum_restarts"] else 0,
                           seed=[o["seed"], SEARCH_STREAM, i], codegen=solvers["codegen"])
    rec = {r.name: r for r in ref.optimum.starts}
    zero = rec["zero"]
    tuning = ({"chosen": ref.noisy.chosen, "mean_cost": ref.noisy.training_mean,
               "predicted_cost": ref.noisy.predicted} if ref.noisy is not None
              else {"chosen": "tvlqr", "mean_cost": {}, "predicted_cost": {}})
    return _OptimumOutcome(ctrl=ref.under_noise, ctrl_det=ref.controller, best_start=ref.optimum.start,
                           best_status=ref.optimum.result.status, zero_status=zero.status,
                           solve_s=zero.solve_time_s, restarts_s=ref.optimum.solve_time_s - zero.solve_time_s,
                           tuning=tuning, tuning_s=ref.noisy_design_s, starts={n: r.cost for n, r in rec.items()},
                           result=ref.optimum.result)


def _variants(solvers: dict) -> dict:
    """The extra designs for the noise, name -> (setup, solvers): ``floor_F`` for each design
    floor, then ``recruitment_A`` for each recruitment floor."""
    out = {f"floor_{f:g}": v for f, v in solvers["floors"].items()}
    out.update({f"recruitment_{a:g}": v for a, v in solvers["recruitment"].items()})
    return out


def reach_target(o: dict, i: int, setup: dict | None = None, solvers: dict | None = None) -> _TargetOutcome:
    """Everything for target i: the three controllers, their rollouts and diagnostics."""
    setup = reaching_setup(o) if setup is None else setup
    solvers = build_solvers(o, setup) if solvers is None else solvers
    target = setup["targets"][i]
    designs = _designs(solvers, setup, target, o)
    t0 = time.perf_counter()
    variants = _variants(solvers)
    extra = {name: _designs(sv, sf, target, o) for name, (sf, sv) in variants.items()}
    extra_s = time.perf_counter() - t0
    tuned = {}
    for key, d in designs.items():
        t0 = time.perf_counter()
        nominals = {name: (ed[key].opt, ed[key].res) for name, ed in extra.items()}
        ctrl, ctrl_det, tuning = _tuned_hierarchy(d.opt, d.res, key, o, i, nominals)
        # the extra designs are part of the design for the noise: their time counts there
        tuned[key] = (ctrl, ctrl_det, tuning, time.perf_counter() - t0 + extra_s / len(designs))
    pr = _problem(setup, "y_p", target)
    opt = _optimum(solvers, pr, {k: d.res for k, d in designs.items()}, o, i)
    ctrls = {k: (tuned[k][0], tuned[k][1]) for k in designs}
    ctrls["optimal"] = (opt.ctrl, opt.ctrl_det)
    runs = {}
    for key, (ctrl, ctrl_det) in ctrls.items():
        prk = pr if key == "optimal" else ctrl.lowlevel.problem
        runs[key] = _record(*_rollouts(prk, ctrl, ctrl_det, o, i), target)
    # the designs' compiled trajectories against the Clarabel rollouts: qp_check
    hier = {k: _HierarchyOutcome(ctrl=tuned[k][0], res=d.res, seconds=d.seconds, tuning=tuned[k][2],
                                 tuning_s=tuned[k][3], rollouts=d.rollouts,
                                 qp_check=float(np.abs(runs[k].u - d.res.u).max()))
            for k, d in designs.items()}
    warm = ({k: _hierarchy(solvers, setup, k, target, o, opt.result.u).res.cost.total for k in HIERARCHIES}
            if o["warm_start_check"] else None)
    return _TargetOutcome(hier=hier, runs=runs, best_start=opt.best_start, nlp_status=opt.zero_status,
                          best_status=opt.best_status, nlp_solve_s=opt.solve_s, nlp_restarts_s=opt.restarts_s,
                          tuning=opt.tuning, tuning_s=opt.tuning_s, optimum_starts=opt.starts, warm=warm)


def _corr(a, b, min_std: float = 1e-3) -> float:
    """Pearson r; NaN when either signal is constant to ``min_std`` (e.g. an unused muscle)."""
    if np.std(a) < min_std or np.std(b) < min_std:
        return float("nan")
    a, b = np.ravel(a) - np.mean(a), np.ravel(b) - np.mean(b)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def activation_similarity(U: np.ndarray, U_opt: np.ndarray) -> dict:
    """Similarity of control maps U, U_opt (targets, N, 6): overall Pearson r of the flattened
    maps, the mean r of single time courses (muscle, target) where both vary (s.d. >= 1e-3),
    per-muscle r (NaN for a muscle one controller does not use)."""
    from ..plants.arm import MUSCLES
    tc = [r for r in (_corr(U[t, :, m], U_opt[t, :, m]) for t in range(U.shape[0]) for m in range(6))
          if np.isfinite(r)]
    return {"overall": _corr(U, U_opt), "temporal": float(np.mean(tc)) if tc else float("nan"),
            "muscle": {m: _corr(U[:, :, j], U_opt[:, :, j]) for j, m in enumerate(MUSCLES)}}


def _merge_counts(dicts) -> dict:
    c = Counter()
    for d in dicts:
        c.update(d)
    return dict(c)


def _lowlevel_summary(per, o) -> dict:
    out = {}
    for key in HIERARCHIES:
        diag = [p.runs[key].diag for p in per]
        out[key] = {"form": _form(key, o),
                    "G": "identity" if _G(key, o) is None else "[0; I]",
                    **{f"{m}_{what}": _merge_counts(d[m][what] for d in diag)
                       for m in ("deterministic", "noisy") for what in ("statuses", "fallbacks")},
                    "steps": int(len(per) * per[0].runs[key].u.shape[0]),
                    "compiled_vs_clarabel_max_du": max(p.hier[key].qp_check for p in per),
                    "trajopt_rollouts": _merge_counts(p.hier[key].rollouts for p in per)}
    return out


def _gap(c, c_opt) -> float:
    from ..analysis import gap
    return gap(float(c), float(c_opt))


def _per_target_gaps(cost: dict, ref: list) -> dict:
    return {c: [_gap(a, b) for a, b in zip(cost[c], ref)] for c in HIERARCHIES}


def _timing(per: list, build_s: dict) -> dict:
    """``{label: {build_s, design_s: [per target]}, optimal: {build_s, solve_s, restarts_s,
    feedback_s}}`` and the ratios of the medians (design / the NLP's zero-start solve)."""
    t = {k: {"build_s": build_s[k], "design_s": [p.hier[k].seconds for p in per],
             "feedback_s": [p.hier[k].tuning_s for p in per]} for k in HIERARCHIES}
    t["optimal"] = {"build_s": build_s["optimal"], "solve_s": [p.nlp_solve_s for p in per],
                    "restarts_s": [p.nlp_restarts_s for p in per],
                    "feedback_s": [p.tuning_s for p in per]}
    med = float(np.median(t["optimal"]["solve_s"]))
    t["design_over_solve"] = {k: float(np.median(t[k]["design_s"])) / med for k in HIERARCHIES}
    return t


def _predictions(per: list) -> dict:
    """Per target, the chosen reference's predicted E[J] and its mean on the 200 training
    rollouts, and the prediction against the Monte Carlo mean of the 40 evaluation rollouts
    (error and standard error, :func:`hocp.analysis.prediction_error`) and against the training
    mean (the candidate was chosen on those draws, so they favour it slightly)."""
    from ..analysis import prediction_error
    pred = [p.tuning["predicted_cost"].get(p.tuning["chosen"]) for p in per]
    ev = [prediction_error(e, p.runs["optimal"].cost_noisy) for e, p in zip(pred, per)]
    tr = [p.tuning["mean_cost"].get(p.tuning["chosen"]) for p in per]
    return {"predicted_noisy_cost": pred, "training_noisy_cost": tr,
            "prediction_error": [e for e, _ in ev], "prediction_error_se": [s for _, s in ev],
            "prediction_error_training": [None if e is None or not t else e / t - 1.0 for e, t in zip(pred, tr)]}


def _study_dict(o: dict, setup: dict, per: list, build_s: dict) -> dict:
    C = CONTROLLERS
    cost = {c: [p.runs[c].cost for p in per] for c in C}
    noisy = {c: [float(np.mean(p.runs[c].cost_noisy)) for p in per] for c in C}
    noisy_median = {c: [float(np.median(p.runs[c].cost_noisy)) for p in per] for c in C}
    mean = lambda d: {c: float(np.mean(v)) for c, v in d.items()}  # noqa: E731
    m, mn = mean(cost), mean(noisy)
    U = {c: np.array([p.runs[c].u for p in per]) for c in C}
    sim = {c: activation_similarity(U[c], U["optimal"]) for c in HIERARCHIES}
    gnt = _per_target_gaps(noisy, noisy["optimal"])
    from ..analysis import paired_gap_se
    se = {c: [paired_gap_se(p.runs[c].cost_noisy, p.runs["optimal"].cost_noisy) for p in per] for c in HIERARCHIES}
    s = {"cost": m, "cost_noisy": mn, "cost_per_target": cost, "cost_noisy_per_target": noisy,
         "cost_noisy_median_per_target": noisy_median,
         "gap": {c: _gap(m[c], m["optimal"]) for c in HIERARCHIES},
         "gap_noisy": {c: _gap(mn[c], mn["optimal"]) for c in HIERARCHIES},
         "gap_per_target": _per_target_gaps(cost, cost["optimal"]),
         "gap_noisy_per_target": gnt,
         "gap_noisy_se_per_target": se,
         # the s.e. of the mean over targets of the per-target gaps (independent draws per target)
         "gap_noisy_mean_over_targets": {c: float(np.mean(gnt[c])) for c in HIERARCHIES},
         "gap_noisy_mean_over_targets_se": {c: float(np.sqrt(np.sum(np.square(se[c]))) / len(se[c]))
                                            for c in HIERARCHIES},
         "gap_noisy_median_over_targets": {c: float(np.median(gnt[c])) for c in HIERARCHIES},
         "activation_similarity": {c: sim[c]["overall"] for c in HIERARCHIES},
         "activation_similarity_temporal": {c: sim[c]["temporal"] for c in HIERARCHIES},
         "activation_similarity_muscle": {c: sim[c]["muscle"] for c in HIERARCHIES},
         "final_error": {c: float(np.mean([p.runs[c].final_error for p in per])) for c in C},
         "final_error_noisy": {c: float(np.mean([np.mean(p.runs[c].final_error_noisy) for p in per])) for c in C},
         "final_error_per_target": {c: [p.runs[c].final_error for p in per] for c in C},
         "lowlevel": _lowlevel_summary(per, o),
         "u_range": {c: [min(p.runs[c].u_range[0] for p in per), max(p.runs[c].u_range[1] for p in per)] for c in C},
         "trajopt": {k: {"statuses": dict(Counter(p.hier[k].res.status for p in per)),
                         "iterations": [int(p.hier[k].res.iterations) for p in per],
                         "stage_iterations": [[st["iterations"] for st in p.hier[k].res.stages] for p in per],
                         "feedback_mu": [float(p.hier[k].res.feedback_regularization) for p in per],
                         "feedback": [p.hier[k].tuning["chosen"] for p in per],
                         "feedback_training_costs": [p.hier[k].tuning["mean_cost"] for p in per]}
                     for k in HIERARCHIES},
         "optimal_nlp": {"zero_start_statuses": dict(Counter(p.nlp_status for p in per)),
                         "best_statuses": dict(Counter(p.best_status for p in per)),
                         "best_start": [p.best_start for p in per],
                         "start_costs": [p.optimum_starts for p in per],
                         "feedback": [p.tuning["chosen"] for p in per],
                         "feedback_training_costs": [p.tuning["mean_cost"] for p in per],
                         **_predictions(per)},
         "timing": _timing(per, build_s)}
    if o["warm_start_check"]:
        warm = {c: [p.warm[c] for p in per] for c in HIERARCHIES}
        s["cost_warm"] = mean(warm)
        s["gap_warm"] = {c: _gap(s["cost_warm"][c], m["optimal"]) for c in HIERARCHIES}
        s["cost_warm_per_target"] = warm
    s.update(targets=setup["targets"].tolist(), start_hand=setup["p0"].tolist(), x0=setup["x0"].tolist(),
             rest_activation=setup["a0"].tolist(), R_hocp=(2 * o["r"] * setup["pcsa"]).tolist(),
             dt=setup["dt"], steps=setup["steps"], r=o["r"], noise_sigma=o["noise_sigma"],
             rollouts=o["rollouts"], seed=o["seed"], n_targets=o["n_targets"])
    return s


def _arrays(setup, per) -> dict:
    a = {"t": setup["dt"] * np.arange(setup["steps"] + 1), "targets": setup["targets"],
         "start_hand": setup["p0"], "x0": setup["x0"]}
    for c in CONTROLLERS:
        for k in _ARRAYS:
            a[f"{c}/{k}"] = np.array([getattr(p.runs[c], k) for p in per])
    return a


def _build(o: dict, codegen: bool) -> tuple[dict, dict]:
    setup = reaching_setup(o)
    return setup, build_solvers(o, setup, codegen)


def _build_key(o: dict, codegen: bool) -> str:
    from ..parallel import spec_key
    return "fig6:" + spec_key({"options": o, "codegen": codegen})


def _target_unit(context: tuple[dict, bool], i: int, progress=None) -> _TargetOutcome:
    """One target as an independent work unit (hocp.parallel; ``context``: the options and
    ``codegen``): the setup and solvers are built once per process (cached on both), the
    result is data only."""
    from ..parallel import cached
    o, codegen = context
    setup, solvers = cached(_build_key(o, codegen), lambda: _build(o, codegen))
    out = reach_target(o, i, setup, solvers).data_only()
    if progress is not None:
        progress(1)
    return out


def run(o: dict, progress=None, executor=None, codegen: bool = False) -> StudyOutput:
    from ..parallel import remember
    from ..progress import as_progress
    from . import executor_or_serial
    t0 = time.perf_counter()
    progress = as_progress(progress)
    progress.reset(o["n_targets"], desc="fig6: targets", unit="target")
    built = _build(o, codegen)
    setup, solvers = built
    remember(_build_key(o, codegen), built)
    per = executor_or_serial(executor).map(_target_unit, range(o["n_targets"]), context=(o, codegen),
                                           names=[f"target {i}" for i in range(o["n_targets"])],
                                           progress=progress)
    study = _study_dict(o, setup, per, solvers["build_s"])
    study["seconds"] = time.perf_counter() - t0
    failed = (any(p.best_status not in OK_STATUSES for p in per)
              or any(p.hier[k].res.status == "error" for p in per for k in HIERARCHIES))
    arrays = _arrays(setup, per)
    figs = _figures(study, arrays, o["plot_rollouts"]) if o["figures"] else {}
    return StudyOutput(study=study, arrays=arrays, figures=figs, failed=failed)


# -- figures ---------------------------------------------------------------------------------

def _figures(study: dict, arrays: dict, n_plot: int) -> dict:
    from .fig6_figures import figures
    return figures(study, arrays, n_plot)


def _validate(o: dict) -> None:
    checks = [("n_targets", 1 <= o["n_targets"] <= 64, "must be between 1 and 64"),
              ("radius", 0 < o["radius"] <= 0.3, "must lie in (0, 0.3] m"),
              ("q_start", len(o["q_start"]) == 2, "needs two joint angles"),
              ("duration", o["duration"] > 0, "must be > 0"),
              ("dt", 0 < o["dt"] <= 0.025, "must lie in (0, 0.025] s (Euler with tau_act = 0.05 s)"),
              ("s_start", 0 <= o["s_start"] < o["duration"], "must lie in [0, duration)"),
              ("r", 0 < o["r"] <= MAX_WEIGHT, f"must lie in (0, {MAX_WEIGHT:g}]"),
              ("rest_activation", 0 < o["rest_activation"] < 1, "must lie in (0, 1)"),
              ("noise_sigma", 0 <= o["noise_sigma"] <= MAX_SIGMA, f"must lie in [0, {MAX_SIGMA:g}]"),
              ("rollouts", 1 <= o["rollouts"] <= 10_000, "must be between 1 and 10000"),
              ("tuning_rollouts", 1 <= o["tuning_rollouts"] <= 10_000, "must be between 1 and 10000"),
              ("lowlevel_p", o["lowlevel_p"] in ("qp", "penalty"), "expected qp or penalty"),
              ("lowlevel_p_pd", o["lowlevel_p_pd"] in ("qp", "penalty"), "expected qp or penalty"),
              ("G_p_pd", o["G_p_pd"] in ("acceleration", "identity"), "expected acceleration or identity"),
              ("trajopt_max_iter", o["trajopt_max_iter"] >= 1, "must be >= 1"),
              ("trajopt_ftol", 0 < o["trajopt_ftol"] < 1, "must lie in (0, 1)"),
              ("plot_rollouts", o["plot_rollouts"] >= 0, "must be >= 0"),
              ("noisy_design_effort", 1 <= o["noisy_design_effort"] <= 100, "must lie in [1, 100]")]
    for key in ("noisy_design_floors", "noisy_design_recruitment"):
        vals = o[key]
        checks.append((key, len(vals) <= 4 and len(set(vals)) == len(vals) and all(0 < v < 1 for v in vals),
                       "expected at most 4 distinct floors in (0, 1)"))
    for key, ok, msg in checks:
        if not ok:
            raise SpecError(f"study.{key}", f"{msg}, found {o[key]!r}")
    steps = o["duration"] / o["dt"]
    if abs(steps - round(steps)) > 1e-6 or not 2 <= round(steps) <= 2000:
        raise SpecError("study.dt", f"duration / dt must be an integer number of steps in 2..2000, found {steps:g}")


register_study(StudyType(
    name="fig6_arm_reaching",
    description="Section 5.2 / Figure 6: hierarchical (y = p, y = [p; pd]) vs optimal reaching with the six-muscle arm",
    defaults={"n_targets": 8, "radius": 0.15, "q_start": [float(np.pi / 4), float(np.pi / 2)], "duration": 0.5,
              "dt": 0.01, "s_start": 0.4, "r": 1e-5, "rest_activation": 0.05, "noise_sigma": 1.0,
              "rollouts": 40, "seed": 2005, "noise_aware": True, "noise_aware_hierarchy": True,
              "lowlevel_p": "qp", "lowlevel_p_pd": "qp",
              "G_p_pd": "acceleration", "trajopt_max_iter": 100, "trajopt_ftol": 1e-3,
              "optimum_restarts": True, "warm_start_check": True, "tuning_rollouts": 20, "cross_starts": True,
              "noisy_design_floors": [], "noisy_design_recruitment": [], "noisy_design_effort": 1.0,
              "plot_rollouts": 5, "figures": True},
    run=run, validate=_validate,
    element_types={"noisy_design_floors": 0.0, "noisy_design_recruitment": 0.0}))
