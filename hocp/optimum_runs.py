"""How a run builds its optima (the runner's side of :mod:`hocp.optimal.reference`): the NLP of an
``optimal`` controller built once per process and bound to each target, its starts from the
spec (``starts``, ``init``, ``search``), the per-target search, and the pass across targets.

Across targets (:func:`cross_targets`): the reaches of one spec are neighbours, and the basin a
search found for one is often the better basin of another (on planar 4-link reaches every
target but one reached its best known optimum from another target's). So once every target's
optimum is searched, each target's NLP is solved from every other target's optimum; an
improvement is kept (its start named ``target J``) and its target's optimum is offered to the
others again, for at most :data:`CROSS_ROUNDS` rounds.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from .errors import SpecError
from .model import Problem
from .optimal.nlp import OK_STATUSES, OptimalControl
from .optimal.search import (DEFAULT_STARTS, HOPS, RANDOM_STARTS, SEARCH_STREAM, WINDINGS, GlobalOptimum, StartRecord,
                             lower, search_optimum)
from .spec.loader import ControllerSpec, Study

__all__ = ["optimal_control", "optimum_starts", "search_target", "cross_targets", "CROSS_ROUNDS"]

#: rounds of the pass across targets
CROSS_ROUNDS = 3
_CACHE: dict = {}


def optimal_control(spec: ControllerSpec, problem: Problem) -> OptimalControl:
    """The NLP of an optimal controller for ``problem``: built once per process, spec and
    problem structure (plant, task, cost, horizon), and bound to ``problem`` (its target)."""
    o = spec.options
    key = (spec.label, spec.path, id(problem.plant), id(problem.task), id(problem.cost), problem.dt, problem.steps)
    ocp = _CACHE.get(key)
    if ocp is None:
        ocp = OptimalControl(problem, solver=o.get("solver", "ipopt"), expand=o.get("expand", True),
                             ipopt=o.get("ipopt"), x_lb=o.get("x_lb"), x_ub=o.get("x_ub"))
        _CACHE.clear() if len(_CACHE) > 16 else None
        _CACHE[key] = ocp
        return ocp
    return ocp.bind(problem)


def optimum_starts(spec: ControllerSpec, study: Study, done: dict) -> tuple[dict, tuple, dict, str]:
    """(named starts, built-in starts, globalisation {random, hops}, a note) of an optimal
    controller: ``starts: auto`` (the default) the built-in ones and every controller designed
    before it, ``starts: none`` its ``init`` alone."""
    o = spec.options
    init, note = o.get("init", "zero"), ""
    labels = [c.label for c in study.controllers]
    if init != "zero" and init not in done and init in labels[:labels.index(spec.label)]:
        init, note = "zero", f"init: controller {o.get('init')!r} has no rollout (it failed); started from zero"
    if init != "zero" and init not in done:
        raise SpecError(f"{spec.path}.init", f"'zero' or the label of a controller listed before "
                        f"this one; found {init!r} (have {', '.join(done) or 'none'})")
    if o.get("starts", "auto") == "auto":
        search = {"random": RANDOM_STARTS, "hops": HOPS, "windings": WINDINGS, **(o.get("search") or {})}
        return dict(done), DEFAULT_STARTS, search, note
    starts = {init: done[init]} if init != "zero" else {}
    return starts, (("zero",) if init == "zero" else ()), {"random": 0, "hops": 0, "windings": 0}, note


def search_target(spec: ControllerSpec, problem: Problem, study: Study, done: dict, ti: int) -> tuple[GlobalOptimum, str]:
    """The searched optimum of one target (:func:`hocp.optimal.search.search_optimum`, seeded
    with [noise.seed, SEARCH_STREAM, target]) and the note of its starts."""
    starts, builtin, search, note = optimum_starts(spec, study, done)
    best = search_optimum(optimal_control(spec, problem), starts, builtin=builtin, random=int(search["random"]),
                          hops=int(search["hops"]), windings=int(search["windings"]), seed=[study.noise.seed, SEARCH_STREAM, ti])
    return best, note


def cross_targets(spec: ControllerSpec, problems: list[Problem], optima: list) -> list:
    """The pass across targets of the module docstring: ``optima`` (a GlobalOptimum or None per
    target) improved where another target's optimum leads to a lower one."""
    if spec.options.get("starts", "auto") != "auto" or len(problems) < 2:
        return optima
    optima = list(optima)
    fresh = {j for j, g in enumerate(optima) if g is not None and g.success}
    for _ in range(CROSS_ROUNDS):
        if not fresh:
            break
        improved = set()
        for i, g in enumerate(optima):
            if g is None or not g.success:
                continue
            ocp = optimal_control(spec, problems[i])
            for j in sorted(fresh - {i}):
                t0 = time.perf_counter()
                r = ocp.solve((optima[j].result.x, optima[j].result.u))
                rec = StartRecord(f"target {j}", float(r.cost.total), r.status, int(r.iterations),
                                  float(time.perf_counter() - t0), r.message)
                best = optima[i]
                better = (r.status in OK_STATUSES and np.isfinite(r.cost.total)
                          and lower(r.cost.total, best.result.cost.total, 1e-8))
                optima[i] = dataclasses.replace(best, result=r if better else best.result,
                                                start=rec.name if better else best.start,
                                                starts=best.starts + (rec,),
                                                solve_time_s=best.solve_time_s + rec.solve_time_s)
                if better:
                    improved.add(i)
        fresh = improved
    return optima
