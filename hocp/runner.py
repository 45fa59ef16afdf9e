"""Run a loaded :class:`~hocp.spec.Study`: design each controller, simulate it without and
with noise, analyse, and collect the numbers of summary.json (keys in docs/outputs.md)."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from .analysis import gap, paired_gap_se, ucm_variance
from .controllers import design_state_lq
from .errors import HocpError, SpecError
from .highlevel.lq import design_reduced_lq
from .highlevel.trajopt import TRAINING_ROLLOUTS
from .lowlevel import LowLevelController
from .model import Problem
from .status import FAILED_STATUSES, OK_STATUSES, join_messages, worst
from .parallel import SerialExecutor
from .progress import as_progress
from .results import json_safe
from .simulate import Rollouts, simulate
from .spec.loader import ControllerSpec, PaperStudy, Study, design_of, noise_aware_sigma, optimises_v
from .verdicts import apply_verdict, below_optimum, lowlevel_counts, noisy_prediction, noisy_state_limits, verdict

__all__ = ["run_study", "StudyResult", "FAILED_STATUSES", "OK_STATUSES"]



@dataclass
class StudyResult:
    summary: dict
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    rollouts: list[dict[str, Rollouts]] = field(default_factory=list)   # per target: label -> deterministic
    noisy: list[dict[str, Rollouts]] = field(default_factory=list)
    failed: bool = False
    figures: dict = field(default_factory=dict)     # name -> matplotlib Figure (paper studies)
    controllers: dict = field(default_factory=dict)  # name -> saved form (hocp.persist), with save_controllers


@dataclass
class Designed:
    """One controller as designed for one target: what its deterministic and noisy rollouts
    run (``noisy_controller`` None: the same), its status and message, the design's seconds
    and what the entry records of it (``record``: e.g. the optimum's starts)."""

    controller: object
    status: str
    message: str
    seconds: float
    noisy_controller: object = None
    record: dict = field(default_factory=dict)


def _design(spec: ControllerSpec, problem: Problem, study: Study, done: dict, fitted=None, ti: int = 0,
            optimum=None) -> Designed:
    """Build one controller for target ``ti``; ``done`` holds the deterministic rollouts of
    the controllers designed before it (label -> Rollouts). The design is
    ``DESIGNS[(type, design)]`` (a hierarchy's ``design``; None for the other types)."""
    t0 = time.perf_counter()
    key = (spec.type, design_of(spec.options) if spec.type == "hierarchical" else None)
    job = _Job(spec, problem, study, done, fitted, ti, optimum, t0)
    return DESIGNS[key](job)


@dataclass(frozen=True)
class _Job:
    """What a design function of :data:`DESIGNS` gets: the controller's spec, the target's
    problem, the study, the rollouts designed before it, a fitted model (or None), the
    target's index, an optimum searched already (or None) and the start time."""

    spec: ControllerSpec
    problem: Problem
    study: Study
    done: dict
    fitted: tuple | None
    ti: int
    optimum: object
    t0: float

    def model(self):
        """(high-level model, R_v) of a hierarchy: the fitted one's or the spec's."""
        o = self.spec.options
        if self.fitted:
            return self.fitted[0], o.get("R_v", self.fitted[1].R_v)
        return self.spec.model or self.study.models[0], o.get("R_v")

    def lowlevel(self, model) -> LowLevelController:
        return LowLevelController(self.problem, model, **dict(self.spec.lowlevel))


def _hier_auto(job: _Job) -> Designed:
    model, R_v = job.model()
    return _design_auto(job.spec, job.problem, job.study, model, R_v, job.t0)


def _hier_trajopt(job: _Job) -> Designed:
    from .highlevel.trajopt import design_trajopt
    spec, study, o = job.spec, job.study, job.spec.options
    tro, tune = _trajopt_options(o)
    # the gains under the spec's noise: training draws apart from the evaluation's (a
    # seed sequence [noise.seed, TRAINING_STREAM] instead of the integer seeds)
    ctrl = design_trajopt(job.lowlevel(job.model()[0]), label=spec.label, noise_sigma=noise_aware_sigma(o, study.noise),
                          tune_sigma=study.noise.sigma if tune else 0.0,
                          tune_rng=[study.noise.seed, TRAINING_STREAM], **tro)
    res = ctrl.trajopt
    msg = res.message + (f"; the better of two starts (v = 0, LQ): {res.start}" if res.starts else "")
    if hasattr(ctrl, "gain_tuning"):
        means = ctrl.gain_tuning["training_mean_cost"]
        costs = ", ".join(f"{k} {v:.3g}" for k, v in means.items())
        msg += (f"; feedback gains chosen on {TRAINING_ROLLOUTS} training rollouts under the noise: "
                f"{ctrl.gain_tuning['chosen']} ({costs})")
    return Designed(ctrl, res.status, msg, time.perf_counter() - job.t0)


def _hier_lq(job: _Job) -> Designed:
    model, R_v = job.model()
    ctrl = design_reduced_lq(job.lowlevel(model), R_v=R_v, label=job.spec.label)
    return Designed(ctrl, "optimal", "", time.perf_counter() - job.t0)


def _state_lq(job: _Job) -> Designed:
    o = job.spec.options
    ctrl = design_state_lq(job.problem, Q=o.get("Q"), QN=o.get("QN"), x_target=o.get("x_target"),
                           label=job.spec.label)
    return Designed(ctrl, "optimal", "", time.perf_counter() - job.t0)


def _optimal(job: _Job) -> Designed:
    return _design_optimal(job.spec, job.problem, job.study, job.done, job.t0, job.ti, job.optimum)


#: the design of each (controller type, hierarchy design): a function of a :class:`_Job`
DESIGNS = {("hierarchical", "auto"): _hier_auto, ("hierarchical", "trajopt"): _hier_trajopt,
           ("hierarchical", "lq"): _hier_lq, ("state_lq", None): _state_lq, ("optimal", None): _optimal}


def _trajopt_options(o: dict) -> tuple[dict, bool]:
    """(HighLevelTrajOpt options, tune_gains) of a spec's ``trajopt:`` section."""
    tro = dict(o.get("trajopt") or {})
    tune = tro.pop("tune_gains", True)
    if "starts" in tro:
        tro["starts"] = None if tro["starts"] == "none" else tro["starts"]
    return tro, tune


def _design_auto(spec: ControllerSpec, problem: Problem, study: Study, model, R_v, t0: float) -> Designed:
    """``design: auto`` (:func:`hocp.highlevel.auto.design_auto`): the best of the reduced LQ,
    trajopt and its null-space refinement; the entry's ``design`` says which and keeps the
    plain design's cost and null-space share beside it."""
    from .highlevel.auto import design_auto
    o = spec.options
    tro, tune = _trajopt_options(o)
    ctrl, rec = design_auto(problem, model, dict(spec.lowlevel), label=spec.label, R_v=R_v,
                            noise_sigma=noise_aware_sigma(o, study.noise),
                            tune_sigma=study.noise.sigma if tune else 0.0,
                            tune_rng=[study.noise.seed, TRAINING_STREAM], **tro)
    costs = ", ".join(f"{k} {v:.6g}" for k, v in rec["candidates"].items())
    res = getattr(ctrl, "trajopt", None)
    status = res.status if res is not None else "optimal"
    msg = join_messages(res.message if res is not None else "", f"design auto: {rec['design']} (of {costs})",
                f"model: {model.name}")
    if hasattr(ctrl, "gain_tuning"):
        means = ctrl.gain_tuning["training_mean_cost"]
        msg += (f"; feedback gains chosen on {TRAINING_ROLLOUTS} training rollouts under the noise: "
                f"{ctrl.gain_tuning['chosen']} ({', '.join(f'{k} {v:.3g}' for k, v in means.items())})")
    return Designed(ctrl, status, msg, time.perf_counter() - t0, record={"design": rec})


#: the seed stream of the hierarchy's training rollouts (hocp.highlevel.trajopt.tuned_policy)
TRAINING_STREAM = 104729


def _fit(spec: ControllerSpec, study: Study, done_all: dict, noisy_all: dict):
    """Fit the model of a ``model: {fitted: ...}`` controller (eq. 32-34, 58) on the
    deterministic (or noisy) rollouts of the controller named in ``data``, pooled over all
    targets."""
    fs = spec.fitted
    if fs is None:
        return None
    from .highlevel.fitting import fit_highlevel
    pool = noisy_all if fs.source == "noisy" else done_all
    runs = [ro.finite() for ro in pool.get(fs.data, []) if ro is not None]    # diverged rollouts left out
    runs = [ro for ro in runs if ro is not None]
    if not runs:
        if fs.data in pool:        # it ran and failed: this controller fails with it, the run goes on
            raise HocpError(f"controller {fs.data!r} (model.fitted.data) produced no rollouts to fit on: "
                            "its design or rollouts failed")
        raise SpecError(f"{spec.path}.model.fitted.data", f"controller {fs.data!r} produced no rollouts to fit on")
    problem = (spec.problems or study.problems)[0]
    x = np.concatenate([ro.x[:, :-1].reshape(-1, ro.x.shape[2]) for ro in runs])
    u = np.concatenate([(ro.u_applied if fs.controls == "applied" else ro.u).reshape(-1, ro.u.shape[2]) for ro in runs])
    base = fs.base_model(problem.task) if fs.base_model is not None else None
    return fit_highlevel(problem, x, u, fs.v_tilde, rows=fs.rows, base=base, affine=fs.affine)


def _design_optimal(spec: ControllerSpec, problem: Problem, study: Study, done: dict, t0: float,
                    ti: int, optimum=None) -> Designed:
    """The reference (:func:`hocp.optimal.reference.design_reference`): the NLP searched from
    zero, rest, a continuation on R, every other controller's deterministic rollout and random
    starts and hops (``starts: auto``, the default; :mod:`hocp.optimum_runs`), or from ``init``
    alone (``starts: none``), or ``optimum`` already searched (across targets); under the spec's
    noise (unless ``noise_aware: false``) the noise-aware reference, chosen on training draws
    of the stream [noise.seed, TRAINING_STREAM, target]."""
    from .noise import ControlNoise
    from .optimal.noise import TRAINING_ROLLOUTS as REF_ROLLOUTS, TRAINING_STREAM as REF_STREAM
    from .optimal.reference import design_reference
    from .optimum_runs import optimal_control, optimum_starts, search_target
    o = spec.options
    starts, _, _, note = optimum_starts(spec, study, done)
    if optimum is None:
        optimum, note = search_target(spec, problem, study, done, ti)
    nz = study.noise
    sigma = noise_aware_sigma(o, nz, default=True)
    noise = ControlNoise.for_plant(problem.plant, sigma, nz.clip) if sigma > 0 and nz.rollouts > 0 else None
    eps = None
    if noise is not None:
        eps = noise.draws(np.random.default_rng([nz.seed, REF_STREAM, ti]), REF_ROLLOUTS, problem.steps)
    ref = design_reference(optimal_control(spec, problem), starts, noise=noise, training_eps=eps, label=spec.label,
                           optimum=optimum)
    res = ref.optimum.result
    record = {"optimum": ref.optimum.summary()}
    n = len(ref.optimum.starts)
    message = join_messages(res.message, note, f"the best of {n} starts: {ref.optimum.start}" if n > 1 else "")
    if ref.noisy is not None:
        record["noisy_reference"] = ref.noisy.as_dict()
        message = join_messages(message, f"under noise: {ref.noisy.chosen} (the best of {len(ref.noisy.training_mean)} "
                                 f"candidates on {REF_ROLLOUTS} training rollouts)")
    return Designed(ref.controller, res.status, message, time.perf_counter() - t0,
                    noisy_controller=ref.noisy_controller, record=record)


def _final_error(ro: Rollouts, y_target, problem: Problem) -> float | None:
    """Mean |h(x_N) - y*| with the spec's main task h (comparable across y maps), over the
    outputs that have a target (a null entry of ``task.target`` has none)."""
    if y_target is None:
        return None
    has = np.isfinite(np.asarray(y_target, float))
    h = problem.task.h
    yN = np.array([np.array(h(x, problem.p), float).ravel() for x in ro.x[:, -1, :]])
    return float(np.linalg.norm((yN - y_target)[:, has], axis=1).mean())


def _failed_entry(status: str, message: str, t_design: float) -> dict:
    keys = ("cost_total", "cost_state", "cost_control", "cost_terminal", "final_error", "rollout_time_s")
    return {**{k: None for k in keys}, "status": status, "message": message, "failed": True,
            "design_time_s": t_design, "solve_time_s": t_design}


def _caught(exc: Exception, what: str) -> dict:
    """A failure of one controller's design or rollout as its entry (the run goes on)."""
    from . import _interrupt
    if _interrupt.requested():          # a solver turned Ctrl-C / SIGTERM into an error
        raise KeyboardInterrupt
    return _failed_entry("error", f"{what} failed: {type(exc).__name__}: {exc}", 0.0)


def _one_controller(spec, main_problem, study, ti, done, progress, fitted=None, on_design=None, optimum=None):
    problem = (spec.problems or study.problems)[ti]
    try:
        designed = _design(spec, problem, study, done, fitted, ti, optimum)
    except SpecError:
        raise
    except Exception as exc:  # noqa: BLE001 - any solver's failure becomes this controller's entry
        return _caught(exc, f"design of {spec.label!r}"), None, None
    ctrl, status, message, t_design = designed.controller, designed.status, designed.message, designed.seconds
    if ctrl is None:                   # no usable trajectory: never an ok status
        return _failed_entry(status if status in FAILED_STATUSES else "error", message, t_design), None, None
    if on_design is not None:          # e.g. keep the controller's saved form (--save-controllers)
        on_design(ctrl, problem, designed.noisy_controller)
    det = simulate(problem, ctrl, label=spec.label, on_diverge="record")
    if not det.divergence:             # an init for later controllers only when it is finite
        done[spec.label] = det
    d = det.summary()
    entry = {k: d[k] for k in ("cost_total", "cost_state", "cost_control", "cost_terminal")}
    entry.update(final_error=_final_error(det, study.y_target[ti], main_problem), status=status, message=message,
                 design_time_s=t_design, rollout_time_s=det.wall_time_s,
                 solve_time_s=t_design + det.wall_time_s,
                 lowlevel={k: d[k] for k in ("statuses", "fallbacks", "max_constraint_residual",
                                             "mean_step_time_s", "min_singular_ratio")})
    entry.update(designed.record)
    warnings: list[str] = []
    lowlevel_counts(entry, det, warnings)
    if (spec.type == "hierarchical" and optimises_v(spec.options)) or spec.type == "optimal":
        entry["gains_noise_sigma"] = noise_aware_sigma(spec.options, study.noise, default=spec.type == "optimal")
    if fitted is not None:
        entry["fit"] = fitted[1].as_dict()
    noisy = None
    nz = study.noise
    own = (spec.options.get("x_lb"), spec.options.get("x_ub")) if spec.type == "optimal" else None
    if nz.active:
        rng = np.random.default_rng(nz.seed + 7919 * ti)   # common random numbers across controllers
        under_noise = designed.noisy_controller if designed.noisy_controller is not None else ctrl
        noisy = simulate(problem, under_noise, sigma=nz.sigma, rollouts=nz.rollouts, rng=rng,
                         clip=nz.clip, label=spec.label, progress=progress, on_diverge="record")
        all_bad = _noisy_entry(entry, noisy, study, ti, main_problem, warnings)
        if not all_bad:
            noisy_state_limits(entry, noisy, problem, spec.label, warnings, own)
        ref = designed.record.get("noisy_reference")
        if ref is not None and "noisy" in entry:
            noisy_prediction(entry, noisy, ref, spec.label, warnings)
    else:
        all_bad = None
    verdict(entry, det, problem, main_problem, study.y_target[ti], spec.label, warnings, study.y_tolerance,
             x_bounds=own)
    if all_bad:                # no noisy number at all: the entry cannot stay ok
        apply_verdict(entry, ("diverged", f"{spec.label!r}: {all_bad}"))
    if warnings:
        entry["warnings"] = warnings
    entry["failed"] = entry["status"] in FAILED_STATUSES
    return entry, det, noisy


def _noisy_entry(entry: dict, noisy: Rollouts, study: Study, ti: int, main_problem, warnings: list) -> str | None:
    """The Monte Carlo numbers, over the rollouts that did not diverge (how many did is kept).
    Returns a message when every rollout diverged, else None."""
    s = noisy.summary()
    entry["noisy"] = {k: s[k] for k in ("cost_total", "cost_state", "cost_control", "cost_terminal",
                                        "cost_total_std", "rollouts", "sigma")}
    good = noisy.finite()
    n_bad = noisy.n_rollouts - (0 if good is None else good.n_rollouts)
    entry["noisy"]["diverged_rollouts"] = n_bad
    entry["noisy"]["final_error"] = None if good is None else _final_error(good, study.y_target[ti], main_problem)
    if noisy.fallback_steps is not None and noisy.fallback_steps.any():
        entry["noisy"]["fallback_steps_max"] = int(noisy.fallback_steps.max())
        entry["noisy"]["fallback_steps_mean"] = float(noisy.fallback_steps.mean())
    if n_bad:
        first = noisy.divergence[0]
        warnings.append(f"{n_bad} of {noisy.n_rollouts} noisy rollouts diverged (first: rollout "
                        f"{first['rollout']}: {first['reason']}); the noisy statistics are over the "
                        f"{noisy.n_rollouts - n_bad} finite ones")
    if good is None:
        return f"every noisy rollout diverged (first: {noisy.divergence[0]['reason']})"
    if study.analysis.ucm:
        H = _H_function(main_problem)
        var = ucm_variance(good, H)
        entry["var_task"] = float(var["task"][-1])
        entry["var_redundant"] = float(var["redundant"][-1])
        entry["var_task_mean"] = float(var["task"].mean())
        entry["var_redundant_mean"] = float(var["redundant"].mean())
    return None


def _H_function(problem: Problem):
    """x -> H(x) = dh/dx of the main task (for the uncontrolled-manifold analysis)."""
    sym = problem.plant.sym
    H = ca.Function("H", [sym.x, sym.p], [ca.jacobian(problem.task.h_expr, sym.x)])
    return lambda x: np.array(H(x, problem.p), float)


def _gaps(entries: dict, study: Study, noisy_runs: dict | None = None, dets: dict | None = None) -> None:
    """Gaps to the first optimum (``gap``, ``gap_noisy`` with ``gap_noisy_se``, the standard
    error of the paired difference on common random numbers), and a warning on every
    controller that ends below an optimum (:func:`below_optimum`)."""
    opt = [c.label for c in study.controllers if c.type == "optimal"]
    if not opt:
        return
    ref = entries[opt[0]]
    if ref["cost_total"] is None or ref["status"] in FAILED_STATUSES:     # no gap to a failed optimum
        return
    noisy_runs = noisy_runs or {}
    specs = {c.label: c for c in study.controllers}
    bounds = lambda c: (repr(c.options.get("x_lb")), repr(c.options.get("x_ub")))  # noqa: E731
    for label, e in entries.items():
        if label == opt[0] or e["cost_total"] is None or e["status"] in FAILED_STATUSES:
            continue
        if specs[label].type == "optimal" and bounds(specs[label]) != bounds(specs[opt[0]]):
            # another problem (other state bounds): its cost is no controller's gap to the optimum
            e["gap_note"] = f"not compared: its state bounds differ from those of the optimum {opt[0]!r}"
            continue
        e["gap"] = gap(e["cost_total"], ref["cost_total"])
        if "noisy" in e and "noisy" in ref and None not in (e["noisy"]["cost_total"], ref["noisy"]["cost_total"]):
            e["gap_noisy"] = gap(e["noisy"]["cost_total"], ref["noisy"]["cost_total"])
            se = _paired_se(noisy_runs.get(label), noisy_runs.get(opt[0]))
            if se is not None:
                e["gap_noisy_se"] = se
    for o in opt:
        if entries[o]["cost_total"] is not None and entries[o]["status"] not in FAILED_STATUSES:
            below_optimum(entries, o, specs[o], dets or {})


def _paired_se(runs, ref_runs) -> float | None:
    """:func:`hocp.analysis.paired_gap_se` of two noisy Rollouts on the same draws (a diverged
    rollout of either is left out)."""
    if runs is None or ref_runs is None or runs.n_rollouts != ref_runs.n_rollouts:
        return None
    bad = runs.diverged | ref_runs.diverged
    a, b = runs.cost_total.astype(float), ref_runs.cost_total.astype(float)
    a[bad], b[bad] = np.nan, np.nan
    return paired_gap_se(a, b)


def _recipe(study: Study, base_dir=None) -> dict:
    """What a worker needs to rebuild the study: the spec document (data, no CasADi) and the
    directory its model files are resolved in."""
    from .parallel import remember, spec_key
    doc = json.loads(json.dumps(study.spec, default=str))
    base = None if base_dir is None else str(Path(base_dir).resolve())
    remember("study:" + spec_key([doc, base]), study)      # in process: reuse the study already built
    return {"doc": doc, "base_dir": base}


def _controller_unit(recipe: dict, item: tuple, progress=None):
    """One (controller, target) unit, in process or on a worker: (entry, det, noisy, saved)."""
    from .spec import cached_study
    from .persist import controller_payload, model_from_data
    ci, ti, done, fitted_data, save, optimum = item
    study = cached_study(recipe["doc"], recipe["base_dir"])
    spec = study.controllers[ci]
    fitted = None
    if fitted_data is not None:
        task = (spec.problems or study.problems)[0].task
        fitted = (model_from_data(fitted_data[0], task), fitted_data[1])
    saved = []

    def keep(ctrl, problem, noisy=None):
        saved.append(controller_payload(ctrl, problem))
        if noisy is not None:           # the reference under noise: saved as LABEL.noisy
            saved.append(controller_payload(noisy, problem))
    keep = keep if save else None
    bar = as_progress(progress)
    n_roll = study.noise.rollouts if study.noise.active else 0
    name = spec.label + (f", target {ti}" if len(study.problems) > 1 else "")
    with bar.sub(name, n_roll or None, "rollout") as sub:     # the noisy rollouts of this unit
        try:
            entry, det, noisy = _one_controller(spec, study.problems[ti], study, ti, done, sub, fitted, keep, optimum)
        except SpecError:
            raise
        except Exception as exc:  # noqa: BLE001 - a diverging rollout, a singular design, a solver's error
            entry, det, noisy = _caught(exc, f"controller {spec.label!r}"), None, None
    bar(1)
    return entry, det, noisy, (saved or None)


def _done_for(spec, done_all: dict, ti: int) -> dict:
    """The deterministic rollouts an optimum starts from: every controller designed before it
    (a diverged rollout is no initial guess); the other controllers need none."""
    if spec.type != "optimal":
        return {}
    return {label: runs[ti] for label, runs in done_all.items() if runs[ti] is not None and not runs[ti].divergence}


def _search_unit(recipe: dict, item: tuple, progress=None):
    """The searched optimum of one (optimal controller, target), in process or on a worker:
    (GlobalOptimum, None) or (None, the error's text)."""
    from .optimum_runs import search_target
    from .spec import cached_study
    ci, ti, done = item
    study = cached_study(recipe["doc"], recipe["base_dir"])
    spec = study.controllers[ci]
    try:
        return search_target(spec, study.problems[ti], study, done, ti)[0], None
    except SpecError:
        raise
    except Exception as exc:  # noqa: BLE001 - the design of this target will say so again
        from . import _interrupt
        if _interrupt.requested():
            raise KeyboardInterrupt
        return None, f"{type(exc).__name__}: {exc}"


def _searched_optima(ex, doc, ci, spec, study, done_all) -> list:
    """An optimum's targets searched one unit each, then improved across targets
    (:func:`hocp.optimum_runs.cross_targets`); None where a search failed."""
    from .optimum_runs import cross_targets
    n_t = len(study.problems)
    items = [(ci, ti, _done_for(spec, done_all, ti)) for ti in range(n_t)]
    names = [f"search of {spec.label!r}, target {ti}" for ti in range(n_t)]
    found = [r[0] if r else None for r in ex.map(_search_unit, items, context=doc, names=names)]
    return cross_targets(spec, study.problems, found)


def _map_targets(ex, doc, ci, spec, study, done_all, fitted, progress, save=False) -> list:
    """Every target of controller ``ci`` as one unit each, on the executor, in target order (an
    optimum of several targets: its searched optima first, :func:`_searched_optima`)."""
    from .persist import model_to_data
    shipped = None if fitted is None else (model_to_data(fitted[0]), fitted[1])
    n_t = len(study.problems)
    optima = ([None] * n_t if spec.type != "optimal" or n_t < 2 or spec.options.get("starts", "auto") != "auto"
              else _searched_optima(ex, doc, ci, spec, study, done_all))
    items = [(ci, ti, _done_for(spec, done_all, ti), shipped, save, optima[ti]) for ti in range(n_t)]
    names = [f"controller {spec.label!r}" + (f", target {ti}" if n_t > 1 else "") for ti in range(n_t)]
    return ex.map(_controller_unit, items, context=doc, names=names, progress=progress)


def _mean_entries(per_target: list[dict]) -> dict:
    """Mean over targets of every numeric field, per controller; the worst status; a cost
    is null when any target's is (no mean over a partial set)."""
    out = {label: _mean_of([t[label] for t in per_target]) for label in per_target[0]}
    for label, e in out.items():
        sts = [t[label]["status"] for t in per_target]
        e["status"] = worst(sts)
        e["message"] = "; ".join(sorted({t[label]["message"] for t in per_target if t[label]["message"]}))
        e["failed"] = any(t[label].get("failed", False) for t in per_target)
        warns = [f"target {ti}: {w}" for ti, t in enumerate(per_target) for w in t[label].get("warnings", [])]
        e.pop("warnings", None)
        if warns:
            e["warnings"] = warns
    return out


def _mean_of(vals):
    """Mean of numbers, recursively through dicts; equal values kept; None if any is None."""
    if all(isinstance(v, dict) for v in vals):
        keys = {k for v in vals for k in v}
        return {k: _mean_of([v.get(k) for v in vals]) for k in keys}
    if any(v is None for v in vals):
        return None
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return float(np.mean(vals))
    return vals[0] if all(v == vals[0] for v in vals) else vals


def _depends_on(spec: ControllerSpec) -> set:
    """Labels a controller needs the rollouts of: a fitted model's data, an optimum's init."""
    fs = spec.fitted
    need = {fs.data} if fs is not None else set()
    init = spec.options.get("init", "zero")
    return need | ({init} if spec.type == "optimal" and init != "zero" else set())


def design_order(controllers: list[ControllerSpec]) -> list[int]:
    """The order controllers are designed in: the spec's, except that an optimum waits for
    every controller that does not need it (directly or not), so that their rollouts are
    among its starts (:func:`hocp.optimal.search.search_optimum`)."""
    labels = [c.label for c in controllers]
    deps = {c.label: _depends_on(c) & set(labels) for c in controllers}
    done, order = set(), []
    while len(order) < len(controllers):
        ready = [i for i, c in enumerate(controllers) if i not in order and deps[c.label] <= done]
        pick = next((i for i in ready if controllers[i].type != "optimal"), ready[0] if ready else None)
        if pick is None:           # a cycle cannot be declared (labels refer backwards); keep the spec's order
            pick = next(i for i in range(len(controllers)) if i not in order)
        order.append(pick)
        done.add(controllers[pick].label)
    return order


def _run_paper_study(study: PaperStudy, progress, executor=None) -> StudyResult:
    from .studies import STUDIES, call_run
    out = call_run(STUDIES[study.type], study.options, progress, executor, codegen=study.codegen)
    summary = {"problem": study.name, "description": study.description, "study_type": study.type,
               "controllers": out.controllers, "study": out.study, "failed": out.failed}
    res = StudyResult(summary=json_safe(summary), arrays=out.arrays, failed=out.failed)
    res.figures = out.figures
    return res


def run_study(study: Study | PaperStudy, *, progress=None, executor=None, save_controllers: bool = False,
              base_dir=None) -> StudyResult:
    """Design, simulate and analyse every controller for every target.

    ``executor`` (:mod:`hocp.parallel`; default serial) runs the targets of each controller
    as independent units, each rebuilt from the spec; results are identical to the serial
    run. ``save_controllers``: keep every designed controller's saved form (:mod:`hocp.persist`)
    in ``result.controllers`` (``LABEL``, or ``targetI/LABEL`` with several targets).
    ``base_dir``: where the spec's model files (``plant: {urdf: ...}``) are resolved on the
    workers, the spec file's directory (``load_study`` resolves them there too)."""
    if isinstance(study, PaperStudy):
        return _run_paper_study(study, progress, executor)
    n_t = len(study.problems)
    per_target = [dict() for _ in range(n_t)]
    dets = [dict() for _ in range(n_t)]
    noisies = [dict() for _ in range(n_t)]
    arrays: dict = {}
    done_all: dict[str, list] = {}
    noisy_all: dict[str, list] = {}
    saved: dict = {}
    ex = executor if executor is not None else SerialExecutor()
    recipe = _recipe(study, base_dir)
    for ci in design_order(study.controllers):
        spec = study.controllers[ci]
        try:
            fitted = _fit(spec, study, done_all, noisy_all)
        except SpecError:
            raise
        except Exception as exc:  # noqa: BLE001 - the fit failed: this controller's entries say so
            outs = [(_caught(exc, f"fitting the model of {spec.label!r}"), None, None, None)] * n_t
        else:
            outs = _map_targets(ex, recipe, ci, spec, study, done_all, fitted, progress, save_controllers)
        mine, mine_noisy = [], []
        for ti, (entry, det, noisy, payload) in enumerate(outs):
            per_target[ti][spec.label] = entry
            for payload_i, suffix in zip(payload or (), ("", ".noisy")):
                saved[(f"target{ti}/{spec.label}" if n_t > 1 else spec.label) + suffix] = payload_i
            mine.append(det)
            mine_noisy.append(noisy)
            if det is None:
                continue
            dets[ti][spec.label] = det
            prefix = f"target{ti}/{spec.label}" if n_t > 1 else spec.label
            arrays.update({f"{prefix}/x": det.x[0], f"{prefix}/u": det.u[0], f"{prefix}/y": det.y[0]})
            if noisy is not None:
                noisies[ti][spec.label] = noisy
                arrays.update({f"{prefix}/x_noisy": noisy.x, f"{prefix}/u_noisy": noisy.u,
                               f"{prefix}/y_noisy": noisy.y})
        done_all[spec.label], noisy_all[spec.label] = mine, mine_noisy
    order = [c.label for c in study.controllers]         # entries in the spec's order
    per_target = [{label: entries[label] for label in order if label in entries} for entries in per_target]
    for ti, entries in enumerate(per_target):
        _gaps(entries, study, noisies[ti], dets[ti])
    first = study.problems[0]
    arrays["t"] = first.times
    arrays["state_names"] = np.array(first.plant.sym.states)
    arrays["control_names"] = np.array(first.plant.sym.controls)
    arrays["output_names"] = np.array(first.task.outputs)
    failed = any(e["status"] in FAILED_STATUSES or e.get("failed") for t in per_target for e in t.values())
    summary = {"problem": study.name, "description": study.description,
               "controllers": per_target[0] if len(per_target) == 1 else _mean_entries(per_target),
               "failed": failed}
    if len(per_target) > 1:
        summary["targets"] = [{"params": tp, "controllers": e} for tp, e in zip(study.target_params, per_target)]
    return StudyResult(summary=json_safe(summary), arrays=arrays, rollouts=dets, noisy=noisies, failed=failed,
                       controllers=saved)
