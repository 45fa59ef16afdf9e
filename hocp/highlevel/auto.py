"""The default hierarchical design (``design: auto``): the best hierarchy hocp can build for a
task, with the paper's plain design kept beside it.

Candidates, each a two-level controller with the same low level (eq. 7, 11, 13-15):

- ``lq``: the reduced LQ on the task's model (eq. 59), where the model is explicit and the
  costs are written on the outputs;
- ``trajopt``: trajectory optimisation of v through the augmented plant
  (:mod:`hocp.highlevel.trajopt`, its own starts: v = 0 and the reduced LQ on the outputs'
  kinematics), also started from the ``lq`` policy where there is one;
- ``nullspace`` (redundant plants: X = H B has fewer rows than controls): the same low level
  with null-space commands w (``LowLevelController(nullspace=True)``: d - R N0 w, N0 an
  orthonormal basis of the null space of X at x0, so that w drives the controls the task does
  not see) and iLQR over [v; w] from the best of the above with w = 0. The minimum-effort low
  level puts no effort in that null space; the optimum of a redundant arm puts 2-88% of its
  squared torque there (the share of the cost-to-go that only a high level can know: eq. 14
  with g the optimum's value function).

The lowest deterministic cost wins; a more elaborate candidate must be lower by more than
``TIE_RTOL`` (so where the paper's LQ is already optimal, as for the Figure 2 problem, it
stays). The record keeps every candidate's cost, the winner, and the plain design's
(``trajopt``, or ``lq`` without it) cost and null-space share of the effort beside the
winner's.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..errors import HocpError
from ..lowlevel import LowLevelController
from ..simulate import simulate
from .lq import design_reduced_lq
from .trajopt import HighLevelTrajOpt

__all__ = ["design_auto", "nullspace_share", "TIE_RTOL"]

#: a candidate replaces a simpler one only when its cost is lower by more than this (relative)
TIE_RTOL = 1e-6


def nullspace_share(lowlevel: LowLevelController, x: np.ndarray, u: np.ndarray) -> float:
    """Mean over the steps of |u - P u|^2 / |u|^2, P the projection onto the row space of the
    low level's X = H B (or H B~) at the trajectory's states: the share of the effort the task
    does not see (0 for the minimum-effort low level of eq. 11)."""
    shares = []
    v0 = np.zeros(lowlevel.n_v)
    for k in range(u.shape[0]):
        if not (np.isfinite(x[k]).all() and np.isfinite(u[k]).all()):
            break                   # a diverged rollout: the share of its finite part
        X = lowlevel.evaluate(v0, x[k])[0]
        uk = u[k]
        nrm = float(uk @ uk)
        if X.size == 0 or nrm <= 1e-300 or not np.isfinite(X).all():
            continue
        Pu = X.T @ np.linalg.lstsq(X @ X.T, X @ uk, rcond=1e-12)[0]
        shares.append(float(np.sum((uk - Pu) ** 2)) / nrm)
    return float(np.mean(shares)) if shares else 0.0


def _redundant(lowlevel: LowLevelController) -> bool:
    """Whether X has a null space at x0 (fewer independent rows than controls)."""
    X = lowlevel.evaluate(np.zeros(lowlevel.n_v), lowlevel.problem.x0)[0]
    return X.shape[1] > np.linalg.matrix_rank(X) if X.size else False


def design_auto(problem, model, lowlevel_options: dict | None = None, *, label: str = "hierarchical",
                R_v=None, tune_sigma: float = 0.0, tune_rng=None, **trajopt_options):
    """(controller, record): the best of the candidates of the module docstring.
    ``trajopt_options`` go to :class:`HighLevelTrajOpt` (``tune_gains`` is the caller's);
    with ``tune_sigma`` > 0 a trajectory-optimised winner's feedback gains are chosen under
    that noise on training rollouts from ``tune_rng``
    (:meth:`HighLevelTrajOpt.tuned_policy`)."""
    t0 = time.perf_counter()
    opts = dict(lowlevel_options or {})
    ll = LowLevelController(problem, model, **opts)
    costs, notes, dets, best = {}, {}, {}, None   # best: (name, cost, controller, opt, result, rollout)

    def consider(name, ctrl, opt=None, res=None):
        nonlocal best
        det = dets[name] = simulate(problem, ctrl, label=label, on_diverge="record")
        c = float(det.cost_total[0]) if not det.divergence else np.inf
        costs[name] = c
        margin = TIE_RTOL * abs(best[1]) if best is not None and np.isfinite(best[1]) else 0.0
        if best is None or c < best[1] - margin:
            best = (name, c, ctrl, opt, res, det)

    lq_ctrl = None
    if not model.implicit:
        try:
            lq_ctrl = design_reduced_lq(ll, R_v=R_v, label=label)
            consider("lq", lq_ctrl)
        except HocpError as exc:
            notes["lq"] = str(exc)
    opt = HighLevelTrajOpt(ll, **trajopt_options)
    runs = []
    try:
        runs.append(opt.solve())
    except HocpError as exc:
        notes["trajopt"] = str(exc)
    if lq_ctrl is not None:
        try:
            with np.errstate(over="ignore", invalid="ignore"):   # a diverging start is reported, not warned
                runs.append(dataclasses.replace(opt.solve(lq_ctrl.policy), start="reduced_lq"))
        except HocpError as exc:
            notes["trajopt_from_lq"] = str(exc)
    ok = [r for r in runs if r.status != "error"]
    plain = min(ok, key=lambda r: r.cost.total) if ok else None
    if plain is not None:
        consider("trajopt", opt.controller(plain, label), opt, plain)
    if best is None:
        raise HocpError(f"design auto: no candidate could be designed ({'; '.join(f'{k}: {v}' for k, v in notes.items())})")
    plain_name = "trajopt" if plain is not None else best[0]
    if _redundant(ll):
        v0 = best[4].v if best[4] is not None else _commands(best[2], best[5])
        try:
            lln = LowLevelController(problem, model, **opts, nullspace=True)
            ext_opts = {**trajopt_options, "continuation": None, "starts": None, "short_steps": True}
            opt_n = HighLevelTrajOpt(lln, **ext_opts)
            res_n = opt_n.solve(np.hstack([v0, np.zeros((problem.steps, lln.n_w))]))
            if res_n.status != "error":
                consider("nullspace", opt_n.controller(res_n, label), opt_n, res_n)
        except HocpError as exc:
            notes["nullspace"] = str(exc)
    name, cost, ctrl, o, res, det = best
    plain_det = dets[plain_name]
    share = nullspace_share(ll, det.x[0], det.u[0])
    record = {"design": name, "candidates": costs,
              "plain": {"design": plain_name, "cost_total": costs.get(plain_name),
                        "nullspace_share": share if name == plain_name else
                        nullspace_share(ll, plain_det.x[0], plain_det.u[0])},
              "nullspace_share": share,
              **({"notes": notes} if notes else {})}
    if res is not None:
        ctrl.trajopt = res
        if tune_sigma > 0:
            ctrl.policy, ctrl.gain_tuning = o.tuned_policy(res, tune_sigma, np.random.default_rng(tune_rng))
    record["design_time_s"] = time.perf_counter() - t0
    return ctrl, record


def _commands(ctrl, det) -> np.ndarray:
    """The commands v_k = policy(k, y_k) of a two-level controller along its deterministic
    rollout (the LQ's), as a start."""
    y = det.y[0]
    return np.array([np.atleast_1d(ctrl.policy(k, y[k])) for k in range(y.shape[0] - 1)], float)
