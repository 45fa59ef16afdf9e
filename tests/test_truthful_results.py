"""Every run's result survives a partial failure and tells the truth (issue 11).

Categories: (1) a controller's design that raises becomes that controller's failed entry, the
others stay; (2) diverged, non-finite, blown-up, indefinite-cost and unreached results are
never ``optimal``; (3) what a partial failure used to throw away is kept (noisy rollouts that
diverged, figures, trial steps of trajopt, the compatibility of implied rows, QP fallbacks,
IPOPT's inaccurate-but-feasible stops). Small point-mass problems, in process; a few CLI runs
check the exit code 3 with every file written.
"""
import copy
import json
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import hocp
from hocp.cli import main
from hocp.runner import FAILED_STATUSES, run_study
from hocp.simulate import BLOWUP, simulate
from hocp.errors import SpecError
from hocp.spec.loader import build_study

ROOT = Path(__file__).resolve().parent.parent

BASE = {
    "name": "pm_custom",
    "plant": {"states": ["p", "v"], "controls": ["f"], "params": {"mass": 1.0},
              "a": ["v", 0], "B": [[0], ["1 / mass"]]},
    "parameters": {"target": 1.0},
    "task": {"h": {"pos": "p"}, "target": ["target"], "model": "integrator"},
    "cost": {"terminal": "100 * (pos - target)**2", "R": 0.01},
    "horizon": {"steps": 50, "dt": 0.02},
    "x0": [0.0, 0.0],
    "controllers": [{"type": "hierarchical", "label": "hier", "design": "lq", "R_v": [[1.0]]},
                    {"type": "state_lq", "label": "slq", "x_target": [1.0, 0.0]}],
    "noise": {"sigma": 0.1, "rollouts": 4, "seed": 0},
    "outputs": {"figures": False},
}
NUMBERS = ("cost_total", "cost_state", "cost_control", "cost_terminal", "final_error")


def spec(**changes) -> dict:
    """BASE with top-level keys replaced; ``plant_a``, ``plant_B``, ``cost_X`` set one field."""
    d = copy.deepcopy(BASE)
    for k, v in changes.items():
        if k.startswith("plant_"):
            d["plant"][k[6:]] = v
        elif k.startswith("cost_"):
            d["cost"][k[5:]] = v
        else:
            d[k] = v
    return d


def run(doc):
    return run_study(build_study(copy.deepcopy(doc), None))


def assert_truthful(summary: dict) -> None:
    """The invariants of summary.json: valid JSON without NaN; every null number comes with a
    failed status and a message; ``failed`` agrees with the entries."""
    json.dumps(summary, allow_nan=False)
    entries = [e for t in summary.get("targets", [{"controllers": summary["controllers"]}])
               for e in t["controllers"].values()]
    for e in entries:
        nulls = [k for k in NUMBERS if k != "final_error" and e.get(k) is None]
        nulls += [f"noisy.{k}" for k, v in (e.get("noisy") or {}).items() if v is None]
        if nulls:
            assert e["status"] in FAILED_STATUSES and e["message"], (nulls, e)
        assert e["failed"] == (e["status"] in FAILED_STATUSES), e
    assert summary["failed"] == any(e["failed"] for e in entries)


# -- 1. a failing design is one controller's entry, the run goes on ------------------------------

BLOWS_UP_ANYWAY = {"states": ["p", "v", "w"], "controls": ["f"], "params": {"mass": 1.0},
                   "a": ["v", 0, "1e3 * w**2"], "B": [[0], ["1 / mass"], [0]]}   # w -> inf, uncontrolled

EXP_GROWTH = {**BLOWS_UP_ANYWAY, "a": ["v", 0, "30 * w"]}                      # w = e^(30 t)

DESIGN_FAILURES = {
    # R(x_target) < 0: tvlqr raises SolverError in the state LQ design
    "state_lq_indefinite": (spec(cost_R="0.01 - p"), "slq", "SolverError"),
    # the initial rollout of trajopt diverges: HocpError naming the step
    "trajopt_initial_diverges": (spec(plant=BLOWS_UP_ANYWAY, x0=[0, 0, 1], controllers=[
        {"type": "hierarchical", "label": "tj", "design": "trajopt"},
        {"type": "state_lq", "label": "slq", "x_target": [1.0, 0.0, 0.0]}]), "tj", "initial rollout diverged at step"),
    # the fitted model's data controller failed: the fit fails, not the run
    "fit_on_failed_data": (spec(cost_R="0.01 - p", controllers=[
        {"type": "state_lq", "label": "slq", "x_target": [1.0, 0.0]},
        {"type": "hierarchical", "label": "adapted", "design": "trajopt",
         "model": {"fitted": {"v_tilde": ["f"], "data": "slq"}}},
        {"type": "hierarchical", "label": "hier", "R_v": [[1.0]]}]), "adapted", "no rollouts to fit on"),
}


def test_a_design_the_spec_cannot_support_is_refused_before_computing():
    """The reduced LQ with the terminal cost on the states (once a HocpError from
    design_reduced_lq after the other controllers had run) is a SpecError at validation."""
    with pytest.raises(hocp.SpecError, match="cost.terminal.*design: lq"):
        build_study(spec(cost_terminal="100 * (p - target)**2",
                         controllers=[{"type": "hierarchical", "label": "hier", "design": "lq"}]), None)


@pytest.mark.parametrize("case", sorted(DESIGN_FAILURES))
def test_failing_design_is_an_entry_and_the_others_stay(case):
    doc, label, words = DESIGN_FAILURES[case]
    res = run(doc)
    c = res.summary["controllers"]
    assert res.failed and res.summary["failed"]
    e = c[label]
    assert e["status"] == "error" and e["failed"] and words in e["message"] and repr(label) in e["message"]
    assert all(e[k] is None for k in NUMBERS)
    if case == "trajopt_initial_diverges":
        assert "w = inf after it" in e["message"]                   # the state that went non-finite
    assert "slq" in c and label != "slq" or "hier" in c      # the others have their entries
    assert_truthful(res.summary)


def test_an_optimum_initialised_from_a_failed_controller_starts_from_zero():
    doc = spec(plant=BLOWS_UP_ANYWAY, x0=[0, 0, 1], noise={"sigma": 0.0, "rollouts": 0}, controllers=[
        {"type": "hierarchical", "label": "tj", "design": "trajopt"},
        {"type": "optimal", "label": "optimal", "init": "tj"}])
    res = run(doc)
    e = res.summary["controllers"]["optimal"]
    assert "started from zero" in e["message"] and e["failed"]       # it diverges too, but is an entry
    assert_truthful(res.summary)


def test_failing_design_on_the_executor_path_several_targets():
    """The (controller, target) units on an executor: every target's failure is its entry."""
    from hocp.parallel import SerialExecutor
    doc = spec(cost_R="0.01 - p", targets=[{"target": 0.5}, {"target": 1.0}])
    st = build_study(copy.deepcopy(doc), None)
    assert len(st.problems) == 2
    res = run_study(st, executor=SerialExecutor())
    for t in res.summary["targets"]:
        assert t["controllers"]["slq"]["status"] == "error"
        assert "hier" in t["controllers"]
    assert res.summary["controllers"]["slq"]["failed"] is True
    assert_truthful(res.summary)


def test_failing_design_on_dask_workers_is_an_entry():
    """The same on a Dask cluster: the unit catches on the worker, the entry comes back."""
    pytest.importorskip("dask.distributed")
    from hocp.parallel import DaskExecutor
    doc = spec(cost_R="0.01 - p", targets=[{"target": 0.5}, {"target": 1.0}], noise={"sigma": 0.0, "rollouts": 0})
    serial = run(doc)
    with DaskExecutor(workers=2) as ex:
        res = run_study(build_study(copy.deepcopy(doc), None), executor=ex)
    assert res.failed and res.summary["controllers"]["slq"]["status"] == "error"
    for a, b in zip(res.summary["targets"], serial.summary["targets"]):
        for label in ("slq", "hier"):
            ea, eb = a["controllers"][label], b["controllers"][label]
            assert (ea["status"], ea["message"], ea["cost_total"]) == (eb["status"], eb["message"], eb["cost_total"])
    assert_truthful(res.summary)


# -- 2. silent garbage is flagged -----------------------------------------------------------------

GARBAGE = {
    # NaN costs: functions out of their domain part-way along the rollout (finite at x0)
    "asin_q": (spec(cost_q="asin(3 * pos)"), "non_finite", "running cost q"),
    "sqrt_q": (spec(cost_q="sqrt(0.5 - pos)"), "non_finite", "running cost q"),
    "log_q": (spec(cost_q="log(0.5 - pos)"), "non_finite", "running cost q"),
    "acos_terminal": (spec(cost_terminal="100 * (pos - target)**2 + acos(2 * pos)"), "non_finite", "terminal cost"),
    "sqrt_dynamics": (spec(plant_a=["v", "sqrt(0.5 - p)"]), ("non_finite", "diverged"), "step"),
    # blow-ups: exponential or finite-time growth beyond BLOWUP
    "exp_growth": (spec(plant=EXP_GROWTH, x0=[0, 0, 1], horizon={"steps": 100, "dt": 0.02},
                        controllers=[{"type": "hierarchical", "label": "hier", "R_v": [[1.0]]}]), "diverged", "blow-up"),
    "finite_time": (spec(plant=BLOWS_UP_ANYWAY, x0=[0, 0, 1],
                         controllers=[{"type": "hierarchical", "label": "hier", "R_v": [[1.0]]}]), "diverged", "w ="),
    "exp_dynamics": (spec(plant_a=["v", "exp(50 * p)"]), "diverged", "step"),
    "tiny_B": (spec(plant_B=[[0], ["1e-9"]]), "diverged", "f ="),           # u ~ 1e11 to move at all
    # R(x) indefinite along the rollout: a negative "optimal" cost
    "indefinite_R": (spec(cost_R="0.01 - 0.5 * p**2"), "indefinite_cost", "not positive definite"),
    "indefinite_R_sign": (spec(cost_R="0.01 * (1 - 4 * p)"), "indefinite_cost", "not positive definite"),
    # the control cannot move the output
    "unreachable": (spec(plant_a=[0, 0]), "unreached", "did not move toward its target"),
    "unreachable_other_state": (spec(plant={"states": ["p", "v"], "controls": ["f"], "params": {"mass": 1.0},
                                            "a": ["0", "0"], "B": [[0], ["1 / mass"]]}), "unreached", "final error"),
}


def test_garbage_results_are_never_optimal():
    """Each case in process; the deterministic check names controller, signal and step."""
    seen = {}
    for case, (doc, status, words) in GARBAGE.items():
        res = run(doc)
        e = res.summary["controllers"]["hier"]
        seen[case] = e["status"]
        assert e["status"] in ((status,) if isinstance(status, str) else status), (case, e["status"], e["message"])
        assert e["failed"] and res.failed, case
        assert words in e["message"] and "'hier'" in e["message"], (case, e["message"])
        if e["status"] in ("diverged", "non_finite"):
            assert "step" in e["message"], (case, e["message"])
        assert_truthful(res.summary)
    assert len(seen) == len(GARBAGE) >= 12


def test_garbage_results_of_the_default_design_are_never_optimal():
    """The same garbage with the default design (auto: trajopt, its starts, the LQ): whatever
    the design finds, the checks never let a garbage result pass as ok."""
    from hocp.runner import OK_STATUSES
    for case, (doc, _, _) in GARBAGE.items():
        doc = copy.deepcopy(doc)
        for c in doc["controllers"]:
            if c.get("label") == "hier":
                c.pop("design", None)
        summary = run(doc).summary
        e = summary["controllers"]["hier"]
        assert e["status"] not in OK_STATUSES, (case, e["status"], e["message"])
        assert_truthful(summary)


def test_one_unreachable_output_among_reachable_ones_is_flagged():
    """y = [x1; x2] where the control moves x1 only: the norm of the error shrinks, but x2's
    does not (the per-output check)."""
    doc = spec(plant={"states": ["x1", "x2"], "controls": ["u"], "a": [0, 0], "B": [[1], [0]]},
               task={"h": {"y1": "x1", "y2": "x2"}, "target": [1, 1]},
               cost={"terminal": "100 * ((y1 - 1)**2 + (y2 - 1)**2)", "R": 0.01},
               controllers=[{"type": "state_lq", "label": "slq", "x_target": [1.0, 1.0]},
                            {"type": "optimal", "label": "optimal"}])
    res = run(doc)
    for label in ("slq", "optimal"):
        e = res.summary["controllers"][label]
        assert e["status"] == "unreached" and "y2: final error" in e["message"] and "y1" not in e["message"], e
    assert_truthful(res.summary)


def test_non_finite_trajectories_are_nan_after_the_divergence_and_named():
    res = run(GARBAGE["exp_growth"][0])
    det = res.rollouts[0]["hier"]
    d = det.divergence[0]
    k = d["step"]
    assert np.abs(det.x[0, k + 1]).max() > BLOWUP and np.isnan(det.x[0, k + 2:]).all()
    assert np.isfinite(det.x[0, :k + 1]).all()
    assert res.arrays["hier/x"].shape == (101, 3)                 # the trajectory is still written
    assert d["signal"] == "w" and "w =" in res.summary["controllers"]["hier"]["message"]


def test_negative_cost_from_the_state_cost_is_a_warning_not_a_failure():
    res = run(spec(cost_terminal="100 * (pos - target)**2 - 50"))   # an offset: legitimate, but gaps are not ratios
    e = res.summary["controllers"]["hier"]
    assert e["cost_total"] < 0 and e["status"] == "optimal" and not e["failed"]
    assert any("negative" in w for w in e["warnings"])


def test_ok_result_stays_ok():
    res = run(BASE)
    for e in res.summary["controllers"].values():
        assert e["status"] == "optimal" and not e["failed"] and "warnings" not in e
        assert e["noisy"]["diverged_rollouts"] == 0
    assert not res.failed
    assert_truthful(res.summary)


# -- 3. what a partial failure used to throw away -------------------------------------------------

PARTIAL = spec(plant_a=["v", "if_else(p > 1.01, 1e4 * v**3, 0)"], noise={"sigma": 0.5, "rollouts": 50, "seed": 0},
               controllers=[{"type": "hierarchical", "label": "hier", "R_v": [[1.0]]}])


def test_some_noisy_rollouts_diverge_the_rest_is_kept():
    res = run(PARTIAL)
    e = res.summary["controllers"]["hier"]
    n = e["noisy"]["diverged_rollouts"]
    assert 0 < n < 50
    assert e["status"] == "optimal" and not e["failed"] and not res.failed       # deterministic kept
    assert np.isfinite(e["cost_total"]) and np.isfinite(e["noisy"]["cost_total"])
    assert any(f"{n} of 50 noisy rollouts diverged" in w and f"over the {50 - n} finite ones" in w
               for w in e["warnings"])
    from hocp.results import results_table
    assert "warning: " in results_table(res.summary)[0]["message"]          # results.csv says it too
    noisy = res.noisy[0]["hier"]
    good = noisy.finite()
    assert good.n_rollouts == 50 - n
    assert e["noisy"]["cost_total"] == pytest.approx(float(good.cost_total.mean()))
    assert_truthful(res.summary)


def test_all_noisy_rollouts_diverged_is_a_failed_entry():
    doc = spec(plant_a=["v", "if_else(v < -1e-3, 1e4 * v**3, 0)"], noise={"sigma": 3.0, "rollouts": 5, "seed": 0})
    res = run(doc)
    for label, e in res.summary["controllers"].items():
        if e["noisy"]["diverged_rollouts"] == 5:
            assert e["noisy"]["cost_total"] is None and e["status"] == "diverged" and e["failed"]
    assert_truthful(res.summary)


def test_simulate_default_still_raises_and_record_mode_records():
    from tests.conftest import point_mass_problem
    prob = point_mass_problem()

    class Boom:
        label = "boom"

        def reset(self):
            return None

        def step(self, x, k):
            return np.array([1e12 if k == 3 else 0.0]), None

    ro = simulate(prob, Boom(), on_diverge="record")
    assert ro.diverged.tolist() == [True] and ro.divergence[0]["step"] == 3 and ro.divergence[0]["signal"] == "f"
    assert ro.finite() is None and np.isnan(ro.summary()["cost_total"])

    class NaNer(Boom):
        def step(self, x, k):
            return np.array([np.nan if k == 5 else 0.0]), None

    with pytest.raises(hocp.SolverError, match="step 5"):
        simulate(prob, NaNer())


def test_figures_with_a_controller_lacking_signals_and_diverged_rollouts():
    """A controller with its own task of fewer outputs, one with diverged noisy rollouts: the
    figures are drawn (the missing signal noted), never an exception."""
    from hocp.run_plots import run_figures
    doc = spec(task={"h": {"pos": "p", "vel": "v"}, "target": ["target", 0], "model": "point_mass"},
               cost={"terminal": "100 * (p - target)**2 + v**2", "R": 0.01},
               plant_a=["v", "if_else(p > 1.01, 1e4 * v**3, 0)"], noise={"sigma": 0.5, "rollouts": 20, "seed": 0},
               controllers=[{"type": "state_lq", "label": "slq", "x_target": [1.0, 0.0]},
                            {"type": "hierarchical", "label": "hier_p", "design": "trajopt",
                             "task": {"h": {"pos": "p"}, "model": "integrator", "target": ["target"]}}],
               analysis={"ucm": True})
    st = build_study(copy.deepcopy(doc), None)
    res = run_study(st)
    figs = run_figures(st, res)
    fig = figs["comparison"]
    assert not hasattr(fig, "failed")
    titles = " ".join(ax.get_title(loc="left") for ax in fig.axes)
    assert "not a signal of hier_p" in titles


def test_a_failing_figure_becomes_a_note(tmp_path, capsys):
    from hocp.plotting import save_figure
    from hocp.run_plots import run_figures
    st = build_study(copy.deepcopy(BASE), None)
    res = run_study(st)
    res.rollouts[0]["hier"] = object()           # not a Rollouts: the comparison cannot be drawn
    res.noisy[0] = {}
    figs = run_figures(st, res)
    assert "could not be drawn" in figs["comparison"].failed
    assert "warning" in capsys.readouterr().err

    class Broken:
        def savefig(self, *a, **k):
            raise ValueError("cannot render")

    paths = save_figure(Broken(), tmp_path / "broken")
    assert all(p.stat().st_size > 0 for p in paths)


def test_trajopt_line_search_shrinks_past_a_diverging_trial():
    """A step scaled far past the blow-up: the full step diverges, a shorter one is taken."""
    from hocp.highlevel.trajopt import HighLevelTrajOpt
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={"target": 1.0})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 1e-3 * ca.sqrt(2 - S["p"])), B=ca.vertcat(0, 1))  # NaN for p > 2
    task = hocp.Task(plant, h=S["p"], outputs=["pos"])
    cost = hocp.Cost(S, task=task, terminal_y=100 * (task.y[0] - S["target"]) ** 2, R=0.01)
    prob = hocp.Problem(plant, task, cost, dt=0.02, steps=30, x0=[0.0, 0.0])
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(task))
    opt = HighLevelTrajOpt(ll, max_iter=5)
    tr = opt.rollout(np.zeros((30, 1)))
    D = opt._derivatives(tr, 1.0)
    k_ff, K, dec = opt.backward(D, opt.mu0)
    big = (200.0 * k_ff, K, (200.0 * dec[0], 200.0 ** 2 * dec[1]))
    new, alpha, D_new = opt._line_search(tr, big, 1.0)
    assert opt.last_failed_trial is not None                     # the long trials failed ...
    assert new is not None and alpha < 1 and new.J < tr.J        # ... and the step shrank
    assert all(np.isfinite(a).all() for a in D_new.values())
    why = opt.explain_trial()
    assert "step" in why and "alpha" in why and ("p =" in why or "v =" in why)


COMPAT = {
    # (task outputs as functions of S, expected compatible, expected effective rows)
    "y = p (predictive, Section 3.2)": (lambda S: [S["p"]], True, [0]),
    "y = [p; pd] (README, eq. 47/52)": (lambda S: [S["p"], S["v"]], True, [1]),
    "y = [pd; p] (order swapped)": (lambda S: [S["v"], S["p"]], True, [0]),
    "y = pd": (lambda S: [S["v"]], True, [0]),
    "y = [p; 2 p] (dependent rows)": (lambda S: [S["p"], 2 * S["p"]], False, [0, 1]),
}


@pytest.mark.parametrize("case", sorted(COMPAT))
def test_compatibility_uses_the_effective_rows(case):
    make, compatible, rows = COMPAT[case]
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={"mass": 1.0})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 0), B=ca.vertcat(0, 1 / S["mass"]))
    task = hocp.Task(plant, h=ca.vertcat(*make(S)))
    rep = hocp.Derivation(task, 0.01).compatibility(np.zeros(2))
    assert rep.compatible is compatible and list(rep.rows) == rows
    assert rep.as_dict()["compatible"] is compatible


def test_compatibility_of_the_paper_plants_and_the_lowlevel_report():
    from hocp.plants import make_plant
    # the redundant sum of Figure 2 (first order: H B has rank 1 directly)
    pl = make_plant("redundant_sum", {"decay": 0.0})
    rep = hocp.Derivation(hocp.Task(pl, pl.sym["x1"] + pl.sym["x2"]), 0.01).compatibility(np.array([0.8, -0.4]))
    assert rep.compatible and not rep.predictive
    # the 2-link arm, y = hand position (H B = 0: predictive) and y = [p; pd] (implied rows)
    arm = make_plant("planar_manipulator", {"n": 2})
    sg, x0 = arm.signals, np.array([0.785, 2.09, 0, 0])
    for h, predictive in ((ca.vertcat(sg["hand_x"], sg["hand_y"]), True),
                          (ca.vertcat(sg["hand_x"], sg["hand_y"], sg["hand_vx"], sg["hand_vy"]), False)):
        rep = hocp.Derivation(hocp.Task(arm, h), 0.005).compatibility(x0)
        assert rep.compatible and rep.predictive is predictive, rep
    # the README's example through the low level: the report uses the rows it keeps
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={"mass": 1.0, "target": 1.0})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 0), B=ca.vertcat(0, 1 / S["mass"]))
    task = hocp.Task(plant, h=ca.vertcat(S["p"], S["v"]), outputs=["pos", "vel"])
    cost = hocp.Cost(S, task=task, terminal_y=100 * (task.y[0] - S["target"]) ** 2 + task.y[1] ** 2, R=0.01)
    prob = hocp.Problem(plant, task, cost, dt=0.01, steps=100, x0=[0.0, 0.0])
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.point_mass(task))
    assert ll.report.compatible and list(ll.report.rows) == list(ll.rows) == [1]
    ro = simulate(prob, hocp.design_reduced_lq(ll))
    assert abs(ro.y[0, -1, 0] - 1.0) < 0.05          # and it works


def test_qp_infeasible_steps_are_counted_and_warned():
    doc = spec(plant={**BASE["plant"], "u_lb": [-0.5], "u_ub": [0.5]},
               task={**BASE["task"], "lowlevel": {"form": "qp"}},
               controllers=[{"type": "hierarchical", "label": "hier", "R_v": [[0.01]]}],
               noise={"sigma": 0.1, "rollouts": 3, "seed": 0})
    res = run(doc)
    e = res.summary["controllers"]["hier"]
    ll = e["lowlevel"]
    assert ll["qp_infeasible_steps"] > 0 and ll["fallback_steps"] >= ll["qp_infeasible_steps"]
    assert any(f"infeasible or failed at {ll['qp_infeasible_steps']} of 50 steps" in w for w in e["warnings"])
    assert e["noisy"]["fallback_steps_max"] > 0
    # loose bounds: no fallback, no warning
    doc["plant"]["u_lb"], doc["plant"]["u_ub"] = [-1e3], [1e3]
    e = run(doc).summary["controllers"]["hier"]
    assert e["lowlevel"]["qp_infeasible_steps"] == 0 and "warnings" not in e


def test_ipopt_inaccurate_but_feasible_is_usable():
    from hocp.optimal import OK_STATUSES, OptimalControl
    from hocp.studies import fig6
    from tests.conftest import point_mass_problem
    ocp = OptimalControl(point_mass_problem(steps=30))
    res = ocp.solve()
    assert res.status == "optimal"
    w = np.concatenate([res.x.ravel(), res.u.ravel()])
    g = np.zeros(ocp._bounds["lbg"].shape)
    for msg in ("Search_Direction_Becomes_Too_Small", "Feasible_Point_Found"):
        r = ocp._result(w, res.objective, g, msg, 10, 0.1)
        assert r.status == "optimal_inaccurate" and r.success and "feasible point" in r.message
    w_bad = w.copy()
    w_bad[5] += 1.0                                              # x no longer follows the dynamics
    g_bad = g.copy()
    g_bad[5] = 1.0
    r = ocp._result(w_bad, res.objective, g_bad, "Search_Direction_Becomes_Too_Small", 10, 0.1)
    assert r.status == "error" and not r.success and "infeasible point" in r.message
    assert ocp._result(w, res.objective, g, "Restoration_Failed", 10, 0.1).status == "infeasible"
    assert "optimal_inaccurate" in OK_STATUSES and fig6.OK_STATUSES is OK_STATUSES   # best-of selections keep it


# -- the command line: exit 3, everything written, no traceback -----------------------------------

def _write(tmp_path, doc, name="spec.yaml"):
    import yaml
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.mark.parametrize("case", ["design", "garbage"])
def test_cli_exit_3_with_results_written(tmp_path, capsys, case):
    doc = DESIGN_FAILURES["state_lq_indefinite"][0] if case == "design" else GARBAGE["asin_q"][0]
    doc = {**doc, "outputs": {"figures": True}}
    out = tmp_path / "out"
    code = main(["run", str(_write(tmp_path, doc)), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 3 and "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())       # strict JSON: no NaN
    assert s["failed"] is True
    assert_truthful(s)
    assert (out / "results.csv").is_file() and (out / "trajectories.npz").is_file()
    # the figure shows the finite rollouts (asin_q: every controller's cost is NaN, none drawn)
    assert (out / "comparison.png").is_file() == (case == "design")
    rows = hocp.load_run(out).table()
    assert {r["controller"] for r in rows} == {"hier", "slq"}


def test_cli_subprocess_diverged_run_exits_3(tmp_path):
    doc, _, _ = GARBAGE["finite_time"]
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "hocp.cli", "run", str(_write(tmp_path, doc)), "--out", str(out),
                        "--quiet"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 3 and "Traceback" not in r.stderr, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["controllers"]["hier"]["status"] == "diverged"
    assert_truthful(s)


# -- physics checks: the target at the end, the plant's limits (issue 20) -------------------------

def test_an_output_driven_off_a_target_it_started_on_is_unreached():
    """The target is the start: a controller that drives the output away and leaves it there
    has not reached it, whatever the initial error was (zero)."""
    doc = spec(x0=[1.0, 0.0], controllers=[{"type": "state_lq", "label": "away", "x_target": [2.0, 0.0]}])
    e = run(doc).summary["controllers"]["away"]
    assert e["status"] == "unreached" and e["failed"], e
    assert "pos: final error" in e["message"] and "'away'" in e["message"]


def test_a_reach_that_stops_halfway_is_unreached_and_an_accurate_one_is_not():
    half = run(spec(cost_R=50.0, controllers=[{"type": "optimal", "label": "optimal"}])).summary["controllers"]
    assert half["optimal"]["status"] == "unreached", half["optimal"]
    assert "of the task's scale" in half["optimal"]["message"]
    full = run(spec(controllers=[{"type": "optimal", "label": "optimal"}])).summary["controllers"]
    assert full["optimal"]["status"] == "optimal" and full["optimal"]["final_error"] < 0.05


def test_the_unreached_tolerance_is_the_specs_share_of_the_task_scale():
    """task.tolerance (default 0.05): the halfway reach is unreached under the default and any
    share below its own (final error / task scale), reached at any share above it; a
    controller's own task may not set it (it is the study's)."""
    doc = spec(cost_R=50.0, controllers=[{"type": "optimal", "label": "optimal"}])
    e = run(doc).summary["controllers"]["optimal"]
    assert e["status"] == "unreached" and "5% of the task's scale" in e["message"]
    share = e["final_error"] / abs(BASE["parameters"]["target"] - BASE["x0"][0])   # the reach, from rest
    assert 0.05 < share < 1
    for tol, status in ((0.98 * share, "unreached"), (1.02 * share, "optimal"), (1.0, "optimal")):
        d = copy.deepcopy(doc)
        d["task"]["tolerance"] = tol
        got = run(d).summary["controllers"]["optimal"]
        assert got["status"] == status, (tol, share, got["message"])
        assert got["cost_total"] == e["cost_total"]                   # a verdict, not a design change
    bad = copy.deepcopy(doc)
    bad["controllers"] = [{"type": "hierarchical", "label": "h", "task": {**doc["task"], "tolerance": 0.5}}]
    with pytest.raises(SpecError, match="tolerance"):
        build_study(bad, None)


TWO_LINK = """<?xml version="1.0"?>
<robot name="two">
  <link name="base"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="50" velocity="1.0"/></joint>
  <link name="l1"><inertial><origin xyz="0.25 0 0"/><mass value="1"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.5 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="50" velocity="1.0"/></joint>
  <link name="l2"><inertial><origin xyz="0.25 0 0"/><mass value="1"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
  <joint name="hand_fixed" type="fixed"><parent link="l2"/><child link="hand"/><origin xyz="0.5 0 0"/></joint>
  <link name="hand"/>
</robot>
"""


def test_a_controller_beyond_the_urdf_velocity_limits_is_limits_exceeded(tmp_path):
    """A fast reach (0.3 m in 0.3 s) with 1 rad/s joint velocity limits: the hierarchy whose low
    level is told to ignore them (state_bounds: none, torque bounds only) exceeds them, and the
    entry says which joint and by how much; with the default low level (the limits one step
    ahead) and for the optimum (the URDF's limits as NLP bounds) they hold; an optimum given
    wider bounds of its own passes them with a warning, not a failed status."""
    (tmp_path / "two.urdf").write_text(TWO_LINK)
    doc = {"name": "fast", "plant": {"urdf": "two.urdf", "joints": ["j1", "j2"], "frame": "hand", "gravity": [0, 0, 0]},
           "parameters": {"tx": 0.6, "ty": 0.55},
           "task": {"h": {"px": "hand_x", "py": "hand_y", "vx": "hand_vx", "vy": "hand_vy"},
                    "target": ["tx", "ty", 0, 0], "model": "point_mass"},
           "cost": {"terminal": "100 * ((px - tx)**2 + (py - ty)**2) + vx**2 + vy**2", "R": 1e-3},
           "horizon": {"steps": 30, "dt": 0.01}, "x0": [0.4, 1.2, 0, 0],
           "controllers": [{"type": "hierarchical", "label": "hier", "lowlevel": {"state_bounds": "none"}},
                           {"type": "hierarchical", "label": "limited"},
                           {"type": "optimal", "label": "optimal"},
                           {"type": "optimal", "label": "free", "x_lb": -1e6, "x_ub": 1e6}],
           "outputs": {"figures": False}}
    res = run_study(build_study(doc, tmp_path))
    e = res.summary["controllers"]
    # an optimum whose spec relaxes the state limits on purpose (what the limits cost): judged
    # against its own bounds, and a warning says where it passes the plant's
    assert e["free"]["status"] == "optimal", e["free"]["message"]
    assert np.abs(res.rollouts[0]["free"].x[0][:, 2:]).max() > 1.0 + 1e-3
    assert any("which its own x_lb / x_ub relax" in w and "dq_j" in w for w in e["free"]["warnings"]), e["free"]
    assert e["hier"]["status"] == "limits_exceeded" and e["hier"]["failed"], e["hier"]
    assert "beyond the plant's limits: dq_j" in e["hier"]["message"] and "limit -1" in e["hier"]["message"]
    for label in ("limited", "optimal"):
        assert e[label]["status"] != "limits_exceeded", e[label]
        assert not any("relax" in w for w in e[label].get("warnings", []))
        assert np.abs(res.rollouts[0][label].x[0][:, 2:]).max() <= 1.0 + 1e-6


def test_a_null_target_entry_is_not_judged():
    """task.target may leave an output without a target (null): a reach whose cost asks for the
    position only ends moving; with a velocity target of 0 that is unreached, with null it is
    not, and final_error counts the position alone."""
    base = dict(task={"h": {"pos": "p", "vel": "v"}, "target": ["target", 0], "model": "integrator"},
                cost={"terminal": "100 * (pos - target)**2", "R": 0.01},
                controllers=[{"type": "optimal", "label": "optimal"}], noise={"sigma": 0.0})
    moving = run(spec(**base)).summary["controllers"]["optimal"]
    assert moving["status"] == "unreached" and "vel: final error" in moving["message"]
    base["task"] = {**base["task"], "target": ["target", None]}
    e = run(spec(**base)).summary["controllers"]["optimal"]
    assert e["status"] == "optimal", e["message"]
    assert e["final_error"] < 0.05 < moving["final_error"]
