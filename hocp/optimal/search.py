"""The deterministic optimum, searched rather than assumed: the NLP from several starts, the
lowest cost kept and the winner named.

IPOPT from one start stops at a local optimum, and on redundant arms users write the zero
start's can be many times the best one (a 3-link reach: 1.63e-4 from zero, 1.38e-5 from the
hierarchy's rollout). :func:`search_optimum` solves the NLP of an :class:`OptimalControl`
(built once: every start reuses its solver) from

- ``zero``: u = 0 (clipped to the bounds), the states held at x0;
- ``rest``: the controls that hold the plant at x0 (:func:`rest_controls`: a least-squares
  equilibrium within the bounds, e.g. gravity compensation, or a muscle arm's co-contraction),
  rolled out; left out where it equals the zero start;
- ``continuation``: the control cost weighted by each of :data:`CONTINUATION` in turn (the NLP
  parameter ``r_scale``), each stage started from the last, the last at the problem's own cost
  (with R high the optimum is smooth and near the start; lowering it follows that basin);
- every trajectory passed in ``starts`` (the rollouts of the run's other controllers,
  hierarchies included), by name;

then a globalisation from the best so far (``random``, ``hops``; seeded, so reproducible), which
stops early where every start, the first ``PROBES`` random ones included, reached the same
optimum (a problem with one basin, as Figure 6's targets mostly are):

- ``random_i``: smooth random controls (a cubic spline through 3-7 normal knots per control,
  zero-centred, twice the best solution's RMS control; rest-centred where the controls are
  bounded), rolled out and halved until the rollout stays finite and moderate;
- ``wind ...``: on a plant with states of period 2 pi (joint angles without a range), the best
  solution of the starts above (not of the random ones: from a random start's optimum, often
  wound already, the planar 4-link reaches below did not reach their best known) moved into
  the other winding classes, each such joint a turn more or less
  alone and each pair of them oppositely (:mod:`hocp.optimal.windings`; at most ``windings``,
  cheapest guess first);
- ``hop_i``: basin hopping, the best solution's controls plus such a spline (alternately twice
  and half the RMS), kept when the solve from it is lower; it stops after ``patience``
  hops in a row that do not improve.

The winding starts offer directly the optima that turn a link a full revolution, basins the
random starts and hops rarely reach (docs/reproduction.md, section 10).

The result keeps the lowest-cost usable solve (status in ``OK_STATUSES``). A start that is
itself a feasible trajectory cheaper than every solve (IPOPT moved away from it and stopped
higher) is kept as the optimum, with a message saying so: the optimum reported is never above a
trajectory the run already has.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from .. import _interrupt
from .._fast import FastFunction
from ..errors import DimensionError
from ..model import Problem
from ..simulate import Rollouts
from .nlp import OK_STATUSES, OptimalControl, OptimalResult
from .windings import WINDINGS, periodic_states, winding_starts

__all__ = ["CONTINUATION", "GlobalOptimum", "StartRecord", "rest_controls", "search_optimum", "DEFAULT_STARTS",
           "RANDOM_STARTS", "HOPS", "PATIENCE", "SEARCH_STREAM", "WINDINGS"]

#: the control-cost weights of the continuation start, the last the problem's own
CONTINUATION = (1000.0, 100.0, 10.0, 1.0)
#: the built-in starts :func:`search_optimum` tries by default
DEFAULT_STARTS = ("zero", "rest", "continuation")
#: the globalisation's defaults: random starts, basin hops, hops without improvement to stop
RANDOM_STARTS, HOPS, PATIENCE = 6, 12, 6
#: the seed stream of the globalisation in a run (seed [noise.seed, SEARCH_STREAM, target])
SEARCH_STREAM = 6007


@dataclass(frozen=True)
class StartRecord:
    """One start of the search: its name, the cost it reached, IPOPT's status and work."""

    name: str
    cost: float
    status: str
    iterations: int
    solve_time_s: float
    message: str = ""

    @property
    def success(self) -> bool:
        """Whether the solve ended usable (as :attr:`OptimalResult.success`)."""
        return self.status in OK_STATUSES

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class GlobalOptimum:
    """The best of the starts: ``result`` (an :class:`OptimalResult`), the winning ``start``,
    every start's record, and the total solve time."""

    result: OptimalResult
    start: str
    starts: tuple[StartRecord, ...]
    solve_time_s: float

    @property
    def success(self) -> bool:
        return self.result.success

    def summary(self) -> dict:
        return {"start": self.start, "starts": {r.name: r.as_dict() for r in self.starts},
                "solve_time_s": self.solve_time_s}


def rest_controls(problem: Problem) -> np.ndarray:
    """u that holds the plant at x0: argmin ||a(x0) + B(x0) u||^2 (+ 1e-18 of ||B||^2 ||u||^2,
    for a unique answer) within the control bounds."""
    from scipy.optimize import lsq_linear
    plant, x0, p = problem.plant, problem.x0, problem.p
    a = np.array(plant.a(x0, p), float).ravel()
    B = np.array(plant.B(x0, p), float)
    n_u = plant.n_u
    lam = 1e-9 * max(np.linalg.norm(B), 1e-300)
    A = np.vstack([B, lam * np.eye(n_u)])
    b = np.concatenate([-a, np.zeros(n_u)])
    lb, ub = plant.u_lb, plant.u_ub
    if not (np.isfinite(A).all() and np.isfinite(b).all()):
        raise DimensionError("rest_controls: a(x0) or B(x0) is not finite")
    sol = lsq_linear(A, b, bounds=(lb, ub), method="bvls" if np.isfinite(np.r_[lb, ub]).all() else "trf",
                     lsmr_tol="auto")
    return np.clip(sol.x, lb, ub)


def _rollout(problem: Problem, u: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(x, u) of constant or per-step controls rolled out from x0; None if it blows up."""
    F, N = FastFunction(problem.F), problem.steps
    us = np.broadcast_to(np.asarray(u, float), (N, problem.plant.n_u)).copy()
    xs = np.zeros((N + 1, problem.plant.n_x))
    xs[0] = problem.x0
    with np.errstate(all="ignore"):
        for k in range(N):
            xs[k + 1] = F(xs[k], us[k], problem.p)[0].ravel()
    return (xs, us) if np.isfinite(xs).all() and np.abs(xs).max() < 1e10 else None


def _as_start(problem: Problem, init) -> tuple[np.ndarray, np.ndarray] | None:
    """An (x, u) pair from a Rollouts (its rollout 0), an OptimalResult-like object or a pair;
    None when it is not finite."""
    if isinstance(init, Rollouts):
        x, u = init.x[0], init.u[0]
    elif hasattr(init, "x") and hasattr(init, "u"):
        x, u = init.x, init.u
    else:
        x, u = init
    x, u = np.asarray(x, float), np.asarray(u, float)
    if not (np.isfinite(x).all() and np.isfinite(u).all()):
        return None
    return x, u


def _record(name: str, res: OptimalResult, seconds: float | None = None) -> StartRecord:
    return StartRecord(name=name, cost=float(res.cost.total), status=res.status, iterations=int(res.iterations),
                       solve_time_s=float(res.solve_time_s if seconds is None else seconds),
                       message=res.message)


def _continuation(ocp: OptimalControl, schedule) -> tuple[OptimalResult, float, int]:
    """The NLP through the continuation stages from zero; (last result, seconds, iterations)."""
    res, secs, its = None, 0.0, 0
    for s in schedule:
        _interrupt.check()
        res = ocp.solve(None if res is None or not np.isfinite(res.x).all() else (res.x, res.u), r_scale=s)
        secs, its = secs + res.solve_time_s, its + res.iterations
    return res, secs, its


def _trajectory_cost(problem: Problem, x: np.ndarray, u: np.ndarray, ocp: OptimalControl) -> float | None:
    """The cost of a start that is itself a feasible trajectory (dynamics from x0, the NLP's
    bounds); None when it is not."""
    N = problem.steps
    if x.shape != (N + 1, problem.plant.n_x) or u.shape != (N, problem.plant.n_u):
        return None
    replay = _rollout(problem, u)
    if replay is None or np.abs(replay[0] - x).max() > 1e-8 * (1 + np.abs(x).max()):
        return None
    lb, ub = problem.plant.u_lb, problem.plant.u_ub
    if (u < lb - 1e-12).any() or (u > ub + 1e-12).any():
        return None
    if (x < ocp.x_lb - 1e-9).any() or (x > ocp.x_ub + 1e-9).any():
        return None
    return float(problem.evaluate_cost(x, u).total)


def search_optimum(ocp: OptimalControl, starts: dict | None = None, *,
                   builtin=DEFAULT_STARTS, schedule=CONTINUATION, random: int = 0, hops: int = 0,
                   windings: int = 0, patience: int = PATIENCE, seed=0) -> GlobalOptimum:
    """The lowest-cost solve of ``ocp`` over the built-in starts ``builtin`` (a subset of
    :data:`DEFAULT_STARTS`), the named trajectories ``starts``, ``random`` random starts, at
    most ``windings`` winding starts and ``hops`` basin hops seeded with ``seed`` (module
    docstring)."""
    unknown = set(builtin) - set(DEFAULT_STARTS)
    if unknown:
        raise ValueError(f"search_optimum: unknown built-in starts {sorted(unknown)}; "
                         f"expected some of {DEFAULT_STARTS}")
    problem = ocp.problem
    t0 = time.perf_counter()
    sols: dict[str, OptimalResult] = {}
    records: list[StartRecord] = []
    if "zero" in builtin:
        sols["zero"] = ocp.solve(None)
        records.append(_record("zero", sols["zero"]))
    u_rest = rest_controls(problem) if "rest" in builtin or random else None
    if "rest" in builtin:
        zero_u = np.clip(np.zeros(problem.plant.n_u), problem.plant.u_lb, problem.plant.u_ub)
        start = _rollout(problem, u_rest)
        if start is not None and not ("zero" in builtin and np.allclose(u_rest, zero_u, rtol=0, atol=1e-12)):
            sols["rest"] = ocp.solve(start)
            records.append(_record("rest", sols["rest"]))
    if "continuation" in builtin and len(schedule) > 1:
        res, secs, its = _continuation(ocp, schedule)
        sols["continuation"] = res
        records.append(dataclasses.replace(_record("continuation", res, secs), iterations=its))
    own: dict[str, float] = {}
    for name, init in (starts or {}).items():
        pair = None if init is None else _as_start(problem, init)
        if pair is None:
            continue
        sols[name] = ocp.solve(pair)
        records.append(_record(name, sols[name]))
        c = _trajectory_cost(problem, *pair, ocp)
        if c is not None:
            own[name] = c
    if random or hops or windings:
        _globalise(ocp, sols, records, u_rest, (random, windings, hops), patience, np.random.default_rng(seed))
    ok = {n: r for n, r in sols.items() if r.status in OK_STATUSES and np.isfinite(r.cost.total)}
    pool = ok or {n: r for n, r in sols.items() if np.isfinite(r.cost.total)} or sols
    low = min((r.cost.total for r in pool.values() if np.isfinite(r.cost.total)), default=np.inf)
    # the first start (in the order tried) at the lowest cost, to round-off (SAME_RTOL, far
    # inside the 1e-6 below which hocp calls a controller cheaper than the optimum): the same
    # optimum found again by a later start does not rename the winner
    name = next((n for n, r in pool.items() if np.isfinite(low) and r.cost.total <= low + SAME_RTOL * abs(low)),
                next(iter(pool)))
    best = pool[name]
    cheaper = {n: c for n, c in own.items() if c < best.cost.total}
    if ok and cheaper:
        n0 = min(cheaper, key=cheaper.get)
        best = _start_as_result(ocp, n0, starts[n0], best)
        name = n0 + " (as given)"
    return GlobalOptimum(result=best, start=name, starts=tuple(records), solve_time_s=time.perf_counter() - t0)


#: two starts whose optima differ by more than this (relative) show the problem is multimodal
DISTINCT_RTOL = 1e-6
#: random starts tried before the search may stop because every start found the same optimum
PROBES = 2
#: optima within this (relative) of the lowest are the same one (IPOPT's tol is 1e-10)
SAME_RTOL = 1e-8


def lower(c: float, ref: float, rtol: float) -> bool:
    """Whether cost ``c`` is below ``ref`` by more than ``rtol`` of its magnitude (a tolerance
    that widens the gap for negative costs too, unlike ``c < ref (1 - rtol)``)."""
    return c < ref - rtol * abs(ref)


def _multimodal(sols: dict) -> bool:
    """Whether the starts so far reached more than one local optimum (else the globalisation
    is skipped: every start led to the same solution)."""
    costs = sorted(r.cost.total for r in sols.values() if r.status in OK_STATUSES and np.isfinite(r.cost.total))
    return len(costs) >= 2 and costs[-1] > costs[0] + DISTINCT_RTOL * abs(costs[0]) + 1e-300


def _best_ok(sols: dict) -> OptimalResult | None:
    ok = [r for r in sols.values() if r.status in OK_STATUSES and np.isfinite(r.cost.total)]
    return min(ok, key=lambda r: r.cost.total) if ok else None


def _spline_start(problem: Problem, rng, center: np.ndarray, scale: np.ndarray):
    """A rollout of center + a smooth random spline (cubic through 3-7 normal knots per
    control, times ``scale``), clipped to the bounds and halved until finite and moderate
    (|x| within 100 (1 + |x0|)); None if it never is."""
    times = problem.times
    knots = int(rng.integers(3, 8))
    tk = np.linspace(0.0, times[-1], knots)
    vals = rng.standard_normal((knots, problem.plant.n_u))
    limit = 100.0 * (1.0 + np.abs(problem.x0).max())
    for _ in range(8):
        u = np.clip(center + CubicSpline(tk, vals * scale, axis=0)(times[:-1]), problem.plant.u_lb, problem.plant.u_ub)
        start = _rollout(problem, u)
        if start is not None and np.abs(start[0]).max() <= limit:
            return start
        scale = 0.5 * scale
    return None


def _wind(ocp, sols, records, best, limit: int) -> None:
    """The winding starts from ``best`` (module docstring)."""
    periodic = periodic_states(ocp.problem, best.x, best.u) if best is not None and limit > 0 else []
    for w in winding_starts(ocp.problem, best.x, best.u, periodic, x_bounds=(ocp.x_lb, ocp.x_ub),
                            limit=limit) if periodic else ():
        _interrupt.check()
        sols[w.name] = r = ocp.solve((w.x, w.u))
        records.append(_record(w.name, r))


def _globalise(ocp, sols, records, u_rest, counts: tuple[int, int, int], patience: int, rng) -> None:
    """The random starts, winding starts and basin hops (``counts``) of the module docstring,
    into ``sols`` / ``records``."""
    random, windings, hops = counts
    problem = ocp.problem
    best = base = _best_ok(sols)
    if best is None:
        return
    rms = lambda u: np.maximum(np.sqrt(np.mean(u ** 2, axis=0)), 1e-6 * np.sqrt(np.mean(u ** 2)) + 1e-300)  # noqa: E731
    bounded = np.isfinite(problem.plant.u_lb) | np.isfinite(problem.plant.u_ub)
    center = np.where(bounded, u_rest, 0.0)
    for i in range(random):
        _interrupt.check()
        if i >= PROBES and not _multimodal(sols):
            return              # every start so far, random ones included, found the same optimum
        start = _spline_start(problem, rng, np.broadcast_to(center, best.u.shape), 2.0 * rms(best.u))
        if start is not None:
            sols[f"random_{i}"] = r = ocp.solve(start)
            records.append(_record(f"random_{i}", r))
    if random and not _multimodal(sols):
        return
    _wind(ocp, sols, records, base, windings)
    best, misses = _best_ok(sols), 0
    for i in range(hops):
        _interrupt.check()
        start = _spline_start(problem, rng, best.u, (2.0 if i % 2 == 0 else 0.5) * rms(best.u))
        if start is None:
            continue
        sols[f"hop_{i}"] = r = ocp.solve(start)
        records.append(_record(f"hop_{i}", r))
        if r.status in OK_STATUSES and lower(r.cost.total, best.cost.total, 1e-9):
            best, misses = r, 0
        else:
            misses += 1
            if misses >= patience:
                break


def _start_as_result(ocp: OptimalControl, name: str, init, solved: OptimalResult) -> OptimalResult:
    """A feasible start cheaper than every solve, as the optimum (module docstring)."""
    x, u = _as_start(ocp.problem, init)
    cost = ocp.problem.evaluate_cost(x, u)
    rel = (solved.cost.total - cost.total) / max(abs(solved.cost.total), 1e-300)
    why = ("IPOPT left its basin" if rel > SAME_RTOL else
           f"the same optimum to round-off (by {rel:.2g} of it: {name!r} is optimal)")
    msg = (f"the trajectory of {name!r} itself: cheaper ({cost.total:.6g}) than every NLP solve "
           f"(best {solved.cost.total:.6g}, {solved.message}); {why}")
    return dataclasses.replace(solved, x=np.array(x), u=np.array(u), cost=cost, objective=float(cost.total),
                               message=msg, constraint_violation=0.0)
