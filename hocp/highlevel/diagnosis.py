"""Where a high-level rollout failed: the messages of :class:`~hocp.highlevel.trajopt.HighLevelTrajOpt`
when a start or a trial does not roll out or its derivatives are not finite, found by redoing
the rollout step by step (only when a message needs it)."""
from __future__ import annotations

import numpy as np

from .. import _interrupt
from .._fast import FastFunction
from ..errors import SolverError
from ..simulate import describe_state, first_bad
from .augmented import ClosedLoopRollout

__all__ = ["explain_trial", "diverged_message", "derivative_message", "nonfinite_step"]


def explain_trial(opt, trial=None) -> str:
    """Where a failed trial rollout left the finite states: the step, time and state,
    found stepwise (only when a message needs it)."""
    trial = trial or opt.last_failed_trial
    if trial is None:
        return ""
    v_bar, x_bar, k_ff, K, alpha, why = trial
    x = opt.problem.x0.copy()
    F, p, names = FastFunction(opt.problem.F), opt.plant.p, opt.problem.plant.sym.states
    for k in range(opt.N):
        v = v_bar[k].copy()
        if k_ff is not None:
            v = v + alpha * k_ff[k] + K[k] @ (x - x_bar[k])
        try:
            with np.errstate(all="ignore"):
                u = opt.lowlevel.step(v, x).u
                xn = F(x, u, p)[0].ravel()
        except Exception as exc:  # noqa: BLE001 - described, not raised
            return (f"the trial rollout with alpha = {alpha:g} failed at step {k} (t = {k * opt.problem.dt:g}; "
                    f"{describe_state(names, x)}): {type(exc).__name__}: {exc}")
        i = first_bad(xn)
        if i is not None:
            return (f"the trial rollout with alpha = {alpha:g} diverged at step {k} (t = {k * opt.problem.dt:g}): "
                    f"{names[i]} = {xn[i]:.3g} after the step, from {describe_state(names, x)}")
        x = xn
    return f"the trial rollout with alpha = {alpha:g} failed ({why or 'no step identified'})"


def diverged_message(opt, v_init) -> str:
    """Where the initial rollout left the finite states (stepwise, to name the step)."""
    v0 = np.zeros((opt.N, opt.n_v)) if v_init is None or callable(v_init) else np.asarray(v_init, float)
    x = opt.problem.x0.copy()
    F, p = FastFunction(opt.problem.F), opt.plant.p
    for k in range(opt.N):
        _interrupt.check()
        try:
            u = opt.lowlevel.step(v0[k], x).u
        except SolverError as exc:
            return f"trajopt: the initial rollout failed at step {k}: {exc}"
        xn = F(x, u, p)[0].ravel()
        if not np.isfinite(xn).all():
            i = int(np.argmax(~np.isfinite(xn)))
            return (f"trajopt: the initial rollout diverged at step {k} (t = {k * opt.problem.dt:g}, "
                    f"{opt.problem.plant.sym.states[i]} = {xn[i]:.3g} after it, "
                    f"max |x| = {np.abs(x).max():.3g} before the step); give a better v_init")
        x = xn
    return "trajopt: the initial rollout diverged (non-finite state); give a better v_init"


def derivative_message(opt, tr: ClosedLoopRollout, bad: tuple, what: str) -> str:
    k, key = bad
    names = opt.problem.plant.sym.states
    state = describe_state(names, tr.x[min(k, opt.N)])
    where = "the terminal cost" if k == opt.N else f"step {k} (t = {k * opt.problem.dt:g})"
    return f"non-finite derivatives ({key}) along {what} at {where}; {state}"


def nonfinite_step(D: dict) -> tuple[int, str] | None:
    """(first step, derivative name) where a derivative is not finite; step N: the terminal."""
    first = None
    for key, a in D.items():
        a = np.asarray(a)
        if np.isfinite(a).all():
            continue
        k = D["A"].shape[0] if key in ("px", "pxx") else int(np.argwhere(~np.isfinite(a))[0][0])
        if first is None or k < first[0]:
            first = (k, key)
    return first
