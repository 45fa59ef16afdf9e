"""One continuation stage of the high level's iLQR (:mod:`hocp.highlevel.trajopt`): backward
pass, line search, Levenberg-Marquardt mu, and the stopping rules (tolerance on the expected
decrease, two small decreases in a row, max_iter, the stall rules below)."""
from __future__ import annotations

from dataclasses import dataclass

from .. import _interrupt
from .diagnosis import derivative_message, nonfinite_step
from .ilqr import lower_mu, raise_mu

__all__ = ["StageOutcome", "run_stage", "stalled", "SHORT_STEP", "CRAWL_STEPS", "CRAWL_FTOL", "SLOW_STEPS", "SLOW_FTOL"]

#: with ``short_steps``, an accepted step shorter than this raises mu instead of lowering it
SHORT_STEP = 0.1
#: a stage stops (status ``inaccurate``, "stalled") after CRAWL_STEPS accepted steps in a row
#: shorter than SHORT_STEP that together lowered J by at most CRAWL_FTOL of it (the local model
#: fails at the low level's active-set changes and the iteration crawls), or after SLOW_STEPS
#: accepted steps of any length that together lowered it by at most SLOW_FTOL (the UR5 and
#: UR10 cases behind these numbers: docs/reproduction.md, section 10)
CRAWL_STEPS, CRAWL_FTOL = 10, 1e-2
SLOW_STEPS, SLOW_FTOL = 20, 1e-3


@dataclass(frozen=True)
class StageOutcome:
    """How one continuation stage ended: the last accepted trajectory ``tr``, its derivatives
    ``D``, the backward pass ``bw`` there (None where none is usable), the regularisation
    ``mu``, hocp's ``status`` and ``message``, and the accepted ``iterations``."""

    tr: object                  # ClosedLoopRollout
    D: dict
    bw: tuple | None
    mu: float
    status: str
    message: str
    iterations: int


def run_stage(opt, tr, s: float, history: list) -> StageOutcome:
    """iLQR of ``opt`` (a :class:`~hocp.highlevel.trajopt.HighLevelTrajOpt`) at control-cost
    weight s from the trajectory ``tr``. ``history`` gets J after each accepted step at s = 1."""
    mu, it, small, alpha0 = opt.mu0, 0, 0, 1.0
    crawl, Js = 0, [tr.J]             # accepted short steps in a row; J after each accepted step
    ftol = opt.ftol if s == 1.0 else opt.stage_ftol
    status, message = "max-iterations", f"{opt.max_iter} accepted steps without convergence"
    D = opt._derivatives(tr, s)
    opt.last_failed_trial = opt._derivative_failure = None
    while True:
        _interrupt.check()
        bad = nonfinite_step(D)
        if bad is not None:
            return StageOutcome(tr, D, None, mu, "error", derivative_message(opt, tr, bad, "the trajectory"), it)
        bw, mu = opt._backward_regularized(D, mu)
        if bw is None:
            return StageOutcome(tr, D, None, mu, "inaccurate", "Q_vv not positive definite up to mu_max", it)
        scale = max(opt.cost_scale, abs(tr.J))
        if -(bw[2][0] + bw[2][1]) <= opt.tol * scale:
            return StageOutcome(tr, D, bw, mu, "optimal", "expected decrease below tolerance", it)
        if it >= opt.max_iter:
            return StageOutcome(tr, D, bw, mu, status, message, it)
        new, alpha, D_new = opt._line_search(tr, bw, s, alpha0)
        if new is None:
            mu, alpha0 = raise_mu(mu, D), 1.0
            if mu > opt.mu_max:
                bw, mu = opt._backward_regularized(D, opt.mu0)
                why = opt._derivative_failure or opt.explain_trial()
                return StageOutcome(tr, D, bw, mu, "inaccurate",
                                    "no step decreased the cost with mu up to mu_max"
                                    + (f"; the last failed trial: {why}" if why else ""), it)
            continue
        # a step accepted only at alpha < SHORT_STEP means the quadratic model is poor at
        # this mu: raise it (and such a step says nothing about convergence), otherwise
        # the iteration crawls at alpha ~1e-3 (null-space refinements of 4-5 link arms)
        short = opt.short_steps and alpha < SHORT_STEP
        small = small if short else (small + 1 if (tr.J - new.J) <= ftol * scale else 0)
        crawl = crawl + 1 if alpha < SHORT_STEP else 0
        tr, it = new, it + 1
        if s == 1.0:
            history.append(tr.J)
        D = D_new
        mu = raise_mu(mu, D) if short else lower_mu(mu, D, opt.mu0)
        alpha0 = min(1.0, 4.0 * alpha)
        if small >= 2:
            bw, mu = opt._backward_regularized(D, mu)
            return StageOutcome(tr, D, bw, mu, "optimal", f"cost decrease below ftol = {ftol:g} twice "
                                "(the local model stops at active-set changes)", it)
        Js.append(tr.J)
        stall = stalled(opt.cost_scale, crawl, Js) if opt.stall else None
        if stall:
            bw, mu = opt._backward_regularized(D, mu)
            return StageOutcome(tr, D, bw, mu, "inaccurate", stall, it)
        if crawl >= CRAWL_STEPS:
            crawl = 0


def stalled(cost_scale: float, crawl: int, Js: list) -> str | None:
    """Why the stage stops stalled (module constants CRAWL_*, SLOW_*) after ``crawl`` short
    steps in a row and the costs ``Js`` after each accepted step, or None."""
    scale = max(cost_scale, abs(Js[-1]), 1e-300)
    if crawl >= CRAWL_STEPS and Js[-crawl - 1] - Js[-1] <= CRAWL_FTOL * scale:
        return (f"stalled: {crawl} accepted steps in a row shorter than alpha = {SHORT_STEP:g} lowered the cost "
                f"by {(Js[-crawl - 1] - Js[-1]) / scale:.2g} of it together (at most {CRAWL_FTOL:g}: the local model "
                "fails at the low level's active-set changes)")
    if len(Js) > SLOW_STEPS and Js[-SLOW_STEPS - 1] - Js[-1] <= SLOW_FTOL * scale:
        return (f"stalled: the last {SLOW_STEPS} accepted steps lowered the cost by "
                f"{(Js[-SLOW_STEPS - 1] - Js[-1]) / scale:.2g} of it together (at most {SLOW_FTOL:g})")
    return None
