"""Figure 5 / Section 5.1 (second half, eq. 57-59): adapting the high-level dynamics.

The 2-link member of the Section 5.1 family (:func:`hocp.plants.planar_manipulator`, n = 2,
equal uniform cylinders, 1 m, 1 kg; docs/plants.md, planar_manipulator) moves in a vertical plane with
gravity ``gravity`` along -y. Task y = [p; pd] = (hand_x, hand_y, hand_vx, hand_vy).

**Total cost, eq. 57**, ||p(T) - p*||^2 + w Delta sum_t ||tau(t)||^2. In hocp's convention
(cost = terminal + dt sum_k [q + 1/2 u^T R u], :mod:`hocp.model`) this is the terminal
cost (p_N - p*)^T (p_N - p*), q = 0 and R = 2 w I on the torques: dt 1/2 tau^T (2w) tau =
w dt ||tau||^2. hocp sums over the N = ``steps`` controls u_0..u_{N-1} that move the arm
through N steps (the paper writes t = 1..T-1); the paper's T = 500 steps of 1 ms is
``steps`` 500, ``dt`` 0.001.

**Before learning (trivial dynamics, eq. 51)**: f = [pd; 0], G = [0; I]
(:meth:`HighLevelModel.point_mass`), high-level cost v^T R v with the paper's R = w Delta I
(eq. 59). hocp's reduced LQ charges dt 1/2 v^T R_v v per step, so R_v = 2 w I (in general
the paper's R = dt R_v / 2). The low level is the explicit form of eq. 11 (eq. 52-54: the 2x2
J M^-1 is invertible, so every high-level command is realised exactly), the high level the
finite-horizon LQ of eq. 59 (:func:`hocp.highlevel.lq.design_reduced_lq`); the ``targets``
reaches are simulated deterministically (``steps`` x ``targets`` samples (x, tau): 4000).

**Fit, eq. 58** (:func:`hocp.highlevel.fitting.iterate_fit` / :func:`~hocp.highlevel.fitting.fit_rollouts`,
``rows`` = the velocity rows, the kinematic rows p' = pd kept from eq. 51):
pdd = F [p; pd] + f0 + G v~ with v~ = (J J^T)^-1 J tau, the end-effector force, and
r ~ 1/2 v~^T R_v v~ with r = 1/2 tau^T R tau = w ||tau||^2 (the paper's r = w Delta ||tau||^2 =
dt r; variance explained is scale free). The paper's eq. 58 has no constant f0; with
gravity the accelerations are offset (p is not measured from an equilibrium), so ``affine``
(default true) keeps f0; false fits the literal eq. 58. **After learning**: the low level is
redesigned with the fitted f, G (it now realises pdd = F y + f0 + G v) and the high-level
LQ with the fitted R_v; the reaches are rerun. ``iterations`` > 1 repeats fit -> redesign ->
collect (Section 3.4), refitting on the newest data; "adapted" is the last model.

**Optimum**: the full NLP (:class:`hocp.optimal.OptimalControl`: multiple shooting over
states and torques, IPOPT, the same Euler step and cost) for each target, with the shoulder
and elbow inside the physiological ranges :data:`hocp.plants.manipulator.HUMAN_JOINT_RANGES`
as state bounds (``joint_limits``), solved from several starts: at rest (``zero``), the
trivial and adapted trajectories (``optimum_hierarchy_starts``) and
``optimum_random_starts`` seeded random starts (:func:`random_starts`: a minimum-jerk path
from x0 to a random posture in the ranges, zero torques; seeded by (``seed``, target)), the
search of every other optimum in hocp (:func:`hocp.optimal.search.search_optimum` with these
starts). The lowest cost among the successful solves is the optimum (the first start to reach
it within 1e-8 is named the winner), so each controller's gap
J / J_opt - 1 can be read off. Without the ranges the NLP has local optima (swings that flex
the elbow past pi), and the starts disagree (docs/reproduction.md, section 4).

Start posture: the paper does not give it. The default (q1, q2) = (pi/4, 11 pi/18 = 110 deg)
puts the hand 0.574 m from the shoulder at (-0.100, 0.565) m: the elbow angle nearest the
earlier default 2 pi/3 (in 5 deg steps) for which every target (0.3 m away) lies inside the
joint ranges (at 2 pi/3 the 270 deg target needs 154 deg of elbow flexion). With
``joint_limits`` the validation checks the start posture and every target's inverse
kinematics against the ranges. Targets are at angles 2 pi i / ``targets`` (i = 0 ..
targets-1, 0 = +x) from the start hand position.

summary.json ``study`` keys:

- options: ``steps``, ``dt``, ``w``, ``gravity``, ``targets``, ``target_distance``,
  ``start_posture`` [q1, q2], ``start_hand`` [x, y] (m), ``iterations``, ``affine``,
  ``compute_optimum``, ``joint_limits``, ``optimum_random_starts``,
  ``optimum_hierarchy_starts``, ``seed`` (of the random starts), ``samples`` (fitted
  samples, steps x targets), ``joint_ranges_deg`` {q1, q2: [lower, upper]}
- ``R_torque`` (hocp's R = 2 w), ``R_v_trivial`` (2 w I), ``R_paper_trivial`` (w dt I)
- ``r2_accel``: variance explained of pdd by the first fit, pooled over both outputs
  (1 - sum SS_res / sum SS_tot; paper 0.87); ``r2_accel_per_output`` {vx, vy};
  ``r2_cost``: of r (paper 0.95)
- ``fit``: F (4x4), f0 (4), G (4x2), R_v (2x2, hocp: r~ = 1/2 v^T R_v v) and R_paper
  (= dt R_v / 2, the R of eq. 58-59) of the model used by the adapted controller;
  ``R_v_projected`` (the fitted R_v was not positive definite and was projected)
- ``cost_trivial``, ``cost_adapted``, ``cost_optimal``: mean over targets of the total cost
  eq. 57 (``cost_optimal`` null without the optimum); ``cost_reduction`` = 1 - adapted /
  trivial (paper 0.23); ``gap_trivial``, ``gap_adapted`` = mean J / mean J_opt - 1
- ``cost_terminal`` {trivial, adapted, optimal}: mean ||p(T) - p*||^2
- ``gravity_cost`` {trivial, adapted, optimal}: mean w dt sum_k ||g(q_k)||^2, the part of
  eq. 57 that gravity compensation alone would charge along each path (g = the gravity
  torques); ``hold_cost`` = w dt steps ||g(q0)||^2, the cost of holding the start posture
- ``path_curvature`` {trivial, adapted, optimal}: max perpendicular distance (m) of the
  hand path from the straight start-target line, mean over targets
- ``per_target`` {direction_deg, cost_trivial, cost_adapted, cost_optimal, gap_trivial,
  gap_adapted, curvature_trivial, curvature_adapted, curvature_optimal,
  deviation_adapted, deviation_optimal, final_error_trivial, final_error_adapted}: lists
  over targets; ``deviation_*`` is the signed perpendicular distance of largest magnitude,
  positive on the upper side of the line (for a vertical reach: the +x side)
- ``iteration_costs``: mean total cost of the model used for each round of data (trivial
  first); ``r2_accel_by_iteration``, ``r2_cost_by_iteration``: of every fit;
  ``fit_loop_stopped``: None, or why the loop ended early (a refitted design whose closed
  loop diverged; "adapted" is then the last round that ran, and the study is marked failed)
- ``optimal_status`` (per target, of the best start), ``optimal_iterations``, ``seconds``
- ``optimum_starts``: ``names`` of the starts, ``cost`` {start: per target, null where the
  solve failed}, ``status`` {start: per target}, ``best`` (start per target), ``rtol``,
  ``targets_disagreeing`` (targets where a successful start ended more than rtol above the
  best), ``solves_above_best``, ``solves``, ``failed_solves``, ``zero_start_excess_max``
  (max over targets of J_zero / J_best - 1); null without the optimum
- ``joint_range_violation`` {trivial, adapted, optimal}: the largest excursion (rad) of the
  joint angles outside the ranges (0 inside); the hierarchies are not bounded, only checked

trajectories.npz: ``t``, ``targets`` (targets, 2), ``start_hand``, and per controller
``trivial/x``, ``adapted/x``, ``optimal/x`` (targets, steps+1, 4), ``.../u``
(targets, steps, 2), ``.../hand`` (targets, steps+1, 2). Figure ``fig5``: hand paths.
"""
from __future__ import annotations

import math
import time

import numpy as np

from .. import _interrupt
from . import MAX_WEIGHT
from ..errors import SolverError, SpecError
from . import StudyOutput, StudyType, register_study

__all__ = ["DEFAULTS", "reaching_setup", "end_effector_force", "trivial_R_v", "reach",
           "combine_rollouts", "path_deviation", "gravity_cost", "joint_bounds", "random_starts", "run"]

DEFAULTS = {"steps": 500, "dt": 0.001, "w": 1e-4, "gravity": 9.81, "targets": 8,
            "target_distance": 0.3, "start_posture": [math.pi / 4, 11 * math.pi / 18],
            "iterations": 1, "affine": True, "compute_optimum": True, "joint_limits": True,
            "optimum_random_starts": 4, "optimum_hierarchy_starts": True, "seed": 2005}
PAPER = {"r2_accel": 0.87, "r2_cost": 0.95, "cost_reduction": 0.23}
CONTROLLERS = ("trivial", "adapted", "optimal")


def end_effector_force(plant):
    """v~ = (J J^T)^-1 J tau (Section 5.1) as an SX expression in the plant's symbols."""
    import casadi as ca
    S, sig = plant.sym, plant.signals
    J = ca.jacobian(ca.vertcat(sig["hand_x"], sig["hand_y"]), S.x[:2])
    return ca.solve(ca.mtimes(J, J.T), ca.mtimes(J, S.u))


def trivial_R_v(w: float) -> np.ndarray:
    """hocp's R_v of the paper's trivial cost model R = w dt I (eq. 59): 2 w I."""
    return 2.0 * w * np.eye(2)


def reaching_setup(o: dict) -> dict:
    """Plant, task, cost (eq. 57), start state and one Problem per target."""
    import casadi as ca
    import hocp
    from ..plants import make_plant, manipulator_functions
    pl = make_plant("planar_manipulator", {"gravity": float(o["gravity"])},
                    extra_params={"target_x": 0.0, "target_y": 0.0})
    S, sig = pl.sym, pl.signals
    task = hocp.Task(pl, ca.vertcat(sig["hand_x"], sig["hand_y"], sig["hand_vx"], sig["hand_vy"]),
                     outputs=["px", "py", "vx", "vy"], name="hand")
    target = ca.vertcat(S["target_x"], S["target_y"])
    cost = hocp.Cost(S, task=task, terminal_y=ca.sumsqr(task.y[:2] - target), R=2.0 * o["w"])
    x0 = np.array([*map(float, o["start_posture"]), 0.0, 0.0])
    start = np.array(task.h(x0, S.param_vector()), float).ravel()[:2]
    angles = 2 * np.pi * np.arange(o["targets"]) / o["targets"]
    targets = start + o["target_distance"] * np.column_stack([np.cos(angles), np.sin(angles)])
    problems = [hocp.Problem(pl, task, cost, dt=o["dt"], steps=o["steps"], x0=x0,
                             params={"target_x": tx, "target_y": ty}, name=f"reach{i}")
                for i, (tx, ty) in enumerate(targets)]
    return {"plant": pl, "task": task, "cost": cost, "x0": x0, "start": start, "angles": angles,
            "targets": targets, "problems": problems, "v_tilde": end_effector_force(pl),
            "fns": manipulator_functions(2, gravity=float(o["gravity"]))}


def reach(problems, model, R_v, label: str):
    """Design the two-level controller (eq. 11 + reduced LQ of eq. 59) and run each reach."""
    import hocp
    out = []
    for pr in problems:
        ctrl = hocp.design_reduced_lq(hocp.LowLevelController(pr, model), R_v=R_v, label=label)
        out.append(hocp.simulate(pr, ctrl))
    return out


def combine_rollouts(rollouts, label: str):
    """One :class:`~hocp.simulate.Rollouts` holding rollout 0 of each (one per target)."""
    from ..simulate import Rollouts
    first = rollouts[0]
    cat = lambda name: np.concatenate([getattr(r, name)[:1] for r in rollouts])  # noqa: E731
    return Rollouts(label=label, t=first.t, x=cat("x"), u=cat("u"), u_applied=cat("u_applied"),
                    y=cat("y"), state_names=first.state_names, control_names=first.control_names,
                    output_names=first.output_names, cost_state=cat("cost_state"),
                    cost_control=cat("cost_control"), cost_terminal=cat("cost_terminal"),
                    sigma=first.sigma, wall_time_s=sum(r.wall_time_s for r in rollouts))


def path_deviation(path: np.ndarray, start: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """(max |perpendicular distance|, the signed one of largest magnitude) of a hand path
    (K, 2) from the line start -> target; sign + on the upper side (+x for a vertical line)."""
    d = (target - start) / np.linalg.norm(target - start)
    n = np.array([-d[1], d[0]])
    if n[1] < -1e-12 or (abs(n[1]) <= 1e-12 and n[0] < 0):
        n = -n
    dev = (path - start) @ n
    k = int(np.argmax(np.abs(dev)))
    return float(abs(dev[k])), float(dev[k])


def gravity_cost(fns, q: np.ndarray, w: float, dt: float) -> float:
    """w dt sum_k ||g(q_k)||^2 over q (K, 2): the cost of the gravity torques along a path
    (``fns``: :func:`hocp.plants.manipulator_functions` of the plant, g = bias(q, 0))."""
    g = fns.batch(q, np.zeros_like(q))["bias"]
    return float(w * dt * np.sum(g ** 2))


def _hand(setup: dict, x: np.ndarray) -> np.ndarray:
    """Hand positions (..., 2) of states (..., 4)."""
    q = x.reshape(-1, 4)[:, :2]
    return setup["fns"].batch(q, np.zeros_like(q))["fk"].reshape(x.shape[:-1] + (2,))


def _adapt(o: dict, setup: dict):
    """Trivial design, then ``iterations`` rounds of fit -> redesign -> rerun (Section 3.4)."""
    from ..highlevel.fitting import iterate_fit
    from ..interface import HighLevelModel
    task, problems = setup["task"], setup["problems"]
    runs = []

    def design_and_simulate(model, report):
        R_v = trivial_R_v(o["w"]) if report is None else report.R_v
        runs.append(reach(problems, model, R_v, "trivial" if report is None else model.name))
        return combine_rollouts(runs[-1], runs[-1][0].label)

    trivial = HighLevelModel.point_mass(task)
    hist = iterate_fit(problems[0], trivial, design_and_simulate, setup["v_tilde"],
                       iterations=int(o["iterations"]), rows=["vx", "vy"], base=trivial,
                       affine=bool(o["affine"]))
    return hist, runs


def joint_bounds(o: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    """State bounds of the NLP: the physiological joint ranges (``joint_limits``) or none."""
    if not o["joint_limits"]:
        return None, None
    from ..plants.manipulator import joint_range_bounds
    return joint_range_bounds(2)


def random_starts(o: dict, problem, index: int) -> dict:
    """``optimum_random_starts`` deterministic NLP starts for target ``index``: the arm moves
    from x0 to a random posture (uniform in the joint ranges, or within +-pi of the start
    without limits) along a minimum-jerk path, zero torques; seeded by (seed, index)."""
    lb, ub = joint_bounds(o)
    q0 = problem.x0[:2]
    lo, hi = (lb[:2], ub[:2]) if lb is not None else (q0 - np.pi, q0 + np.pi)
    rng = np.random.default_rng([int(o["seed"]), index])
    s = np.linspace(0.0, 1.0, problem.steps + 1)[:, None]
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    out = {}
    for k in range(int(o["optimum_random_starts"])):
        _interrupt.check()
        q = q0 + shape * (rng.uniform(lo, hi) - q0)
        out[f"random{k}"] = (np.hstack([q, np.gradient(q, problem.dt, axis=0)]), np.zeros((problem.steps, 2)))
    return out


#: two successful starts "disagree" when their costs differ by more than this (relative)
START_RTOL = 1e-3


def _optimum_unit(o: dict, item: tuple, progress=None) -> dict:
    """The multi-start optimum of target i (a unit of an executor; setup cached per worker):
    :func:`hocp.optimal.search.search_optimum` from the zero start, the hierarchies' trajectories
    and the seeded random starts of :func:`random_starts` (no globalisation of its own: these
    starts agree within the joint ranges, docs/reproduction.md section 4). {"optimum":
    OptimalResult, "best": the winning start, "starts": {start: StartRecord}}."""
    from ..optimal import OptimalControl
    from ..optimal.search import search_optimum
    from ..parallel import cached, spec_key
    i, hier_starts = item
    pr = cached("fig5:" + spec_key(o), lambda: reaching_setup(o))["problems"][i]
    lb, ub = joint_bounds(o)
    best = search_optimum(OptimalControl(pr, x_lb=lb, x_ub=ub), {**hier_starts, **random_starts(o, pr, i)},
                          builtin=("zero",))
    return {"optimum": best.result, "best": best.start, "starts": {r.name: r for r in best.starts}}


def _optimum(o: dict, setup: dict, runs: dict, executor=None) -> tuple[list, dict]:
    """Multi-start reference optimum per target (:func:`_optimum_unit`): the zero start, the
    hierarchies' trajectories (``optimum_hierarchy_starts``) and the seeded random starts; the
    lowest cost among the successful solves is the optimum. Returns (best results, the starts'
    record). The targets are independent units of ``executor`` (default serial)."""
    from ..parallel import remember, spec_key
    from . import executor_or_serial
    remember("fig5:" + spec_key(o), setup)
    n = len(setup["problems"])
    items = [(i, {k: v[i] for k, v in runs.items()} if o["optimum_hierarchy_starts"] else {}) for i in range(n)]
    record = executor_or_serial(executor).map(_optimum_unit, items, context=o,
                                              names=[f"optimum, target {i}" for i in range(n)])
    return [r["optimum"] for r in record], _starts_summary(record)


def _starts_summary(record: list) -> dict:
    names = list(record[0]["starts"])
    cost = {k: [float(r["starts"][k].cost) if r["starts"][k].success else None for r in record] for k in names}
    above, disagree = 0, 0
    for r in record:
        J = r["optimum"].cost.total
        n_above = sum(1 for s in r["starts"].values() if s.success and s.cost > J * (1 + START_RTOL))
        above, disagree = above + n_above, disagree + (n_above > 0)
    zero = [c / r["optimum"].cost.total - 1 for c, r in zip(cost["zero"], record) if c is not None]
    return {"names": names, "cost": cost, "status": {k: [r["starts"][k].status for r in record] for k in names},
            "best": [r["best"] for r in record], "rtol": START_RTOL,
            "targets_disagreeing": disagree, "solves_above_best": above,
            "solves": len(names) * len(record),
            "failed_solves": sum(1 for r in record for s in r["starts"].values() if not s.success),
            "zero_start_excess_max": max(zero) if zero else None}


def _validate(o: dict) -> None:
    if not 2 <= o["steps"] <= 100_000:
        raise SpecError("study.steps", f"must be between 2 and 100000, found {o['steps']}")
    for key in ("dt", "target_distance"):
        if not o[key] > 0:
            raise SpecError(f"study.{key}", f"must be > 0, found {o[key]}")
    if not 0 < o["w"] <= MAX_WEIGHT:
        raise SpecError("study.w", f"must lie in (0, {MAX_WEIGHT:g}], found {o['w']}")
    if not 1 <= o["targets"] <= 64:
        raise SpecError("study.targets", f"must be between 1 and 64, found {o['targets']}")
    if not 1 <= o["iterations"] <= 20:
        raise SpecError("study.iterations", f"must be between 1 and 20, found {o['iterations']}")
    if len(o["start_posture"]) != 2:
        raise SpecError("study.start_posture", f"expected [q1, q2] (rad), found {o['start_posture']}")
    q1, q2 = map(float, o["start_posture"])
    hand = math.hypot(0.5 * math.cos(q1) + 0.5 * math.cos(q1 + q2), 0.5 * math.sin(q1) + 0.5 * math.sin(q1 + q2))
    if hand + o["target_distance"] > 0.98:
        raise SpecError("study.start_posture", f"the hand is {hand:.3f} m from the shoulder: targets "
                        f"{o['target_distance']} m away leave the 1 m workspace (keep hand + distance <= 0.98)")
    if hand - o["target_distance"] < 0.1:
        raise SpecError("study.start_posture", f"the hand is {hand:.3f} m from the shoulder: targets "
                        f"{o['target_distance']} m away come within 0.1 m of the shoulder (the folded singularity)")
    if o["steps"] * o["targets"] < 20:
        raise SpecError("study.steps", "steps x targets must give at least 20 samples for the fit")
    if not 0 <= o["optimum_random_starts"] <= 50:
        raise SpecError("study.optimum_random_starts", f"must be between 0 and 50, found {o['optimum_random_starts']}")
    if o["seed"] < 0:
        raise SpecError("study.seed", f"must be >= 0, found {o['seed']}")
    if o["joint_limits"]:
        _check_joint_ranges(o)


def _check_joint_ranges(o: dict) -> None:
    """With joint limits, the start posture and every target must lie inside the ranges."""
    from ..plants.manipulator import HUMAN_JOINT_RANGES, two_link_ik
    q1, q2 = map(float, o["start_posture"])
    rng = [HUMAN_JOINT_RANGES["q1"], HUMAN_JOINT_RANGES["q2"]]
    deg = lambda r: f"[{math.degrees(r[0]):.0f}, {math.degrees(r[1]):.0f}] deg"  # noqa: E731
    for name, q, r in (("q1", q1, rng[0]), ("q2", q2, rng[1])):
        if not r[0] <= q <= r[1]:
            raise SpecError("study.start_posture", f"{name} = {math.degrees(q):.1f} deg lies outside its "
                            f"joint range {deg(r)} (set study.joint_limits: false to drop the ranges)")
    start = 0.5 * np.array([math.cos(q1) + math.cos(q1 + q2), math.sin(q1) + math.sin(q1 + q2)])
    for i in range(int(o["targets"])):
        _interrupt.check()
        a = 2 * math.pi * i / o["targets"]
        qt = two_link_ik(start + o["target_distance"] * np.array([math.cos(a), math.sin(a)]))
        for name, q, r in (("q1", qt[0], rng[0]), ("q2", qt[1], rng[1])):
            if not r[0] <= q <= r[1]:
                raise SpecError("study.start_posture", f"target {i} ({math.degrees(a):.0f} deg) needs "
                                f"{name} = {math.degrees(q):.1f} deg, outside its joint range {deg(r)}; "
                                "move the start posture or set study.joint_limits: false")


def run(o: dict, progress=None, executor=None) -> StudyOutput:
    t0 = time.perf_counter()
    setup = reaching_setup(o)
    hist, runs = _adapt(o, setup)
    if len(runs) < 2:
        raise SolverError(f"fig5: no adapted design to compare: {hist.stopped}")
    res = {"trivial": runs[0], "adapted": runs[-1]}
    opt, starts = _optimum(o, setup, res, executor) if o["compute_optimum"] else (None, None)
    if progress is not None:
        progress(1)
    study = _study_dict(o, setup, hist, res, opt)
    study["optimum_starts"] = starts
    study["joint_range_violation"] = _violations(o, setup, res, opt)
    study["seconds"] = time.perf_counter() - t0
    arrays = _arrays(setup, res, opt)
    failed = (opt is not None and any(not r.success for r in opt)) or hist.stopped is not None
    from .fig5_figures import figure
    return StudyOutput(study=study, arrays=arrays, figures={"fig5": figure(study, arrays)}, failed=failed)


def _violations(o: dict, setup: dict, res: dict, opt) -> dict:
    """Largest excursion (rad) of each controller's joint angles outside the joint ranges."""
    from ..plants.manipulator import joint_range_bounds, joint_range_violation
    lb, ub = joint_range_bounds(2)
    q = {k: np.array([r.x[0][:, :2] for r in v]) for k, v in res.items()}
    if opt is not None:
        q["optimal"] = np.array([r.x[:, :2] for r in opt])
    return {k: joint_range_violation(v, lb, ub) for k, v in q.items()}


def _arrays(setup: dict, res: dict, opt) -> dict:
    arrays = {"t": setup["problems"][0].times, "targets": setup["targets"], "start_hand": setup["start"]}
    trajs = {k: (np.array([r.x[0] for r in v]), np.array([r.u[0] for r in v])) for k, v in res.items()}
    if opt is not None:
        trajs["optimal"] = (np.array([r.x for r in opt]), np.array([r.u for r in opt]))
    for k, (x, u) in trajs.items():
        arrays[f"{k}/x"], arrays[f"{k}/u"], arrays[f"{k}/hand"] = x, u, _hand(setup, x)
    return arrays


def _per_controller(o: dict, setup: dict, res: dict, opt) -> dict:
    """Costs, terminal costs, gravity costs and path deviations per controller and target."""
    data = {k: [(r.cost_total[0], r.cost_terminal[0], r.x[0]) for r in v] for k, v in res.items()}
    if opt is not None:
        data["optimal"] = [(r.cost.total, r.cost.terminal, r.x) for r in opt]
    out = {}
    for k, rows in data.items():
        hands = _hand(setup, np.array([x for _, _, x in rows]))
        devs = [path_deviation(h, setup["start"], tg) for h, tg in zip(hands, setup["targets"])]
        out[k] = {"cost": np.array([c for c, _, _ in rows]), "terminal": np.array([t for _, t, _ in rows]),
                  "gravity": np.array([gravity_cost(setup["fns"], x[:-1, :2], o["w"], o["dt"]) for _, _, x in rows]),
                  "curv": np.array([a for a, _ in devs]), "dev": np.array([s for _, s in devs]),
                  "final_error": np.linalg.norm(hands[:, -1] - setup["targets"], axis=1)}
    return out


def _ranges_deg() -> dict:
    from ..plants.manipulator import HUMAN_JOINT_RANGES
    return {k: [math.degrees(v) for v in r] for k, r in HUMAN_JOINT_RANGES.items()}


def _study_dict(o: dict, setup: dict, hist, res: dict, opt) -> dict:
    first, last = hist.reports[1], hist.reports[-1]
    pc = _per_controller(o, setup, res, opt)
    mean = {k: float(v["cost"].mean()) for k, v in pc.items()}
    J_opt = mean.get("optimal")
    gap = (lambda k: float(mean[k] / J_opt - 1.0)) if J_opt else (lambda k: None)  # noqa: E731
    ctrl = [k for k in CONTROLLERS if k in pc]
    per_target = {"direction_deg": np.degrees(setup["angles"]).tolist(),
                  **{f"cost_{k}": pc[k]["cost"].tolist() for k in ctrl},
                  **{f"curvature_{k}": pc[k]["curv"].tolist() for k in ctrl},
                  **{f"deviation_{k}": pc[k]["dev"].tolist() for k in ctrl if k != "trivial"},
                  **{f"final_error_{k}": pc[k]["final_error"].tolist() for k in ("trivial", "adapted")}}
    if J_opt:
        for k in ("trivial", "adapted"):
            per_target[f"gap_{k}"] = (pc[k]["cost"] / pc["optimal"]["cost"] - 1.0).tolist()
    g0 = gravity_cost(setup["fns"], setup["x0"][None, :2], o["w"], o["dt"]) * o["steps"]
    return {
        **{k: o[k] for k in ("steps", "dt", "w", "gravity", "targets", "target_distance", "iterations",
                             "affine", "compute_optimum", "joint_limits", "optimum_random_starts",
                             "optimum_hierarchy_starts", "seed")},
        "joint_ranges_deg": _ranges_deg(),
        "start_posture": [float(v) for v in o["start_posture"]], "start_hand": setup["start"].tolist(),
        "samples": int(first.samples), "R_torque": 2.0 * o["w"],
        "R_v_trivial": trivial_R_v(o["w"]).tolist(), "R_paper_trivial": (o["w"] * o["dt"] * np.eye(2)).tolist(),
        "r2_accel": float(first.variance_explained_pooled),
        "r2_accel_per_output": {n: float(v) for n, v, f in zip(first.output_names, first.variance_explained,
                                                                first.fitted) if f},
        "r2_cost": float(first.variance_explained_cost),
        "fit": {"F": last.F.tolist(), "f0": last.f0.tolist(), "G": last.G.tolist(), "R_v": last.R_v.tolist(),
                "R_paper": (o["dt"] * last.R_v / 2).tolist(), "R_v_projected": bool(last.R_v_projected)},
        "cost_trivial": mean["trivial"], "cost_adapted": mean["adapted"], "cost_optimal": J_opt,
        "cost_reduction": float(1.0 - mean["adapted"] / mean["trivial"]),
        "gap_trivial": gap("trivial"), "gap_adapted": gap("adapted"),
        "cost_terminal": {k: float(pc[k]["terminal"].mean()) for k in ctrl},
        "gravity_cost": {k: float(pc[k]["gravity"].mean()) for k in ctrl}, "hold_cost": g0,
        "path_curvature": {k: float(pc[k]["curv"].mean()) for k in ctrl},
        "per_target": per_target,
        "iteration_costs": hist.costs.tolist(), "fit_loop_stopped": hist.stopped,
        "r2_accel_by_iteration": [float(r.variance_explained_pooled) for r in hist.reports[1:]],
        "r2_cost_by_iteration": [float(r.variance_explained_cost) for r in hist.reports[1:]],
        "optimal_status": None if opt is None else [r.status for r in opt],
        "optimal_iterations": None if opt is None else [int(r.iterations) for r in opt],
        "paper": PAPER,
    }


register_study(StudyType(
    name="fig5_adaptation",
    description="Section 5.1 / Figure 5: trivial vs fitted high-level dynamics, 2-link arm reaching under gravity",
    defaults=dict(DEFAULTS), run=run, validate=_validate))
