"""The reference under noise: the best feedback law one can find for the noise the simulator
applies, chosen on training draws kept apart from the evaluation's.

:func:`noise_aware_reference` builds the candidates

- ``tvlqr``: the deterministic optimum with its time-varying LQR (what the optimum does
  without a model of the noise);
- ``ilqg_<start>/<gains>``: the noise-aware iLQG (:class:`hocp.optimal.ilqg.NoiseAwareILQG`,
  exact moments of the clipped control) started from the deterministic optimum (``optimum``),
  from the controls that hold the plant at rest (``rest``), and from every trajectory passed
  in ``starts`` (the run's other controllers, hierarchies included), each with its gains
  clamped (held controls stay held) or full (every control's feedback, one-sided at a bound);
- ``ilqg_so_<start>/<gains>``: the same with DDP's second-order dynamics term (its PSD part)
  from the optimum and rest (:data:`SECOND_ORDER_STARTS`): noise moves the mean through the
  plant's curvature too;
- ``ilqg_pe_<start>/<gains>`` and ``ilqg_sope_<start>/<gains>``: where clipping acts, from the
  optimum and rest (:data:`PREDICTED_STARTS`) with the trial policy's own predicted E[J] as the
  line search's merit (``merit="predicted"``, tolerance :data:`PREDICTED_TOL`), without and
  with the second-order term (the model merit's noise terms leave out how the feedback moves
  the mean of a clipped control; on Figure 6 these runs won on 5 of 8 targets; with unclipped
  noise the model merit is the classical iLQG's and they are not run), only where the model's
  E[J] of some model-merit candidate is off its training mean by more than
  :data:`PREDICTED_GATE` (the model merit's candidates are simulated first); a run still above
  :data:`PRUNE_RATIO` times the model merit's lowest E[J] after :data:`PRUNE_STEPS` accepted
  steps stops there (status ``pruned``, kept as a candidate);

leaves out every iLQG candidate whose mean trajectory leaves the optimum's state bounds (beyond
:data:`STATE_BOUND_TOL`; the iLQG knows the control bounds, not the state bounds, so such a
candidate solves the relaxed problem: named in the record's ``failed``; TVLQR around the
optimum always stays), simulates each other on the training draws (:data:`TRAINING_ROLLOUTS`, compiled; common random
numbers: all candidates meet the same eps) and keeps the one with the lowest Monte Carlo mean
(the number of draws: docs/reproduction.md, section 10). The record names the winner and holds every candidate's training mean and, for the iLQG ones, the
model's E[J] of that candidate's own policy (the policy evaluation of the run's model; for the
full gains of K_full, whose feedback at a bound it treats as two-sided: it does not see the clip
of the commanded control; left out where it is not finite) and, for the gate, each run's own
E[J] (``model_expected``, the clamped policy's, recorded for both variants).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import DimensionError, HocpError, SolverError
from ..model import Problem
from ..noise import ControlNoise
from ..simulate import Rollouts, leaves_bounds
from .feedback import optimal_feedback
from .ilqg import NoiseAwareILQG
from .montecarlo import feedback_costs
from .nlp import OptimalResult
from .search import rest_controls

__all__ = ["NoisyReference", "noise_aware_reference", "TRAINING_ROLLOUTS", "TRAINING_STREAM", "PREDICTED_STARTS",
           "PREDICTED_TOL", "PREDICTED_GATE", "PRUNE_STEPS", "PRUNE_RATIO"]

#: training rollouts per candidate of the reference under noise (compiled: hocp.optimal.montecarlo)
TRAINING_ROLLOUTS = 200
#: the gain variants of each iLQG candidate (NoiseAwareILQG.controller)
GAINS = ("clamped", "full")
#: the starts from which the iLQG also runs with DDP's second-order dynamics term
SECOND_ORDER_STARTS = ("optimum", "rest")
#: the starts from which it also runs with the policy's own E[J] as the line search's merit
#: (with the gradient and with the second-order dynamics)
PREDICTED_STARTS = ("optimum", "rest")
#: the relative tolerance of those runs (PATIENCE accepted steps in a row below it stop them)
PREDICTED_TOL = 1e-5
#: they run only where some model-merit candidate's predicted E[J] is off its training mean by
#: more than this (relative): where the model's E[J] matches the Monte Carlo one, the model
#: merit's line search already follows the policies' cost, and the predicted merit's repeats it at
#: ten times the price (on Figure 6 every target's worst error is 3.0-14.8%; on the bioMod, UR5,
#: Panda and arm7 reaches at most 0.4%, where these runs bought at most 0.3%)
PREDICTED_GATE = 0.01
#: a predicted-merit run whose E[J] after PRUNE_STEPS accepted steps is above PRUNE_RATIO times
#: the lowest E[J] of the model merit's runs stops there (status ``pruned``; it stays a
#: candidate): on Figure 6 three of 32 such runs were that far above at step 10 (5.8x-12.7x) and
#: all three ended 2.7x-11.8x above (4-7 s each); every other run was within 1.25x at step 10
PRUNE_STEPS, PRUNE_RATIO = 10, 1.5
#: an iLQG candidate's mean trajectory may exceed a state bound by this much of max(1, |bound|)
STATE_BOUND_TOL = 1e-6
#: the seed stream of the reference's training draws ([noise seed, TRAINING_STREAM, target])
TRAINING_STREAM = 7727


@dataclass(frozen=True)
class NoisyReference:
    """What :func:`noise_aware_reference` chose and why."""

    chosen: str
    training_mean: dict            # candidate -> Monte Carlo mean cost on the training draws
    predicted: dict                # iLQG candidate -> the model's E[J] of its own policy
    iterations: dict               # iLQG candidate -> accepted steps
    statuses: dict                 # iLQG candidate -> status
    solve_time_s: float
    failed: dict = field(default_factory=dict)    # candidate -> why it could not be built
    #: max |model E[J] / training mean - 1| of the model merit's iLQG candidates (the model:
    #: ``model_expected``, each run's own ``expected_cost``)
    model_misprediction: float | None = None
    #: whether the predicted merit's runs ran (clipping acts and the model mispredicts)
    predicted_merit: bool = False
    #: iLQG candidate -> the optimiser's model E[J] of its run (ILQGResult.expected_cost)
    model_expected: dict = field(default_factory=dict)

    @property
    def predicted_cost(self) -> float | None:
        """The model's E[J] of the chosen candidate (None for ``tvlqr``)."""
        return self.predicted.get(self.chosen)

    def as_dict(self) -> dict:
        return {"chosen": self.chosen, "training_mean_cost": self.training_mean, "predicted_cost": self.predicted,
                "iterations": self.iterations, "statuses": self.statuses, "solve_time_s": self.solve_time_s,
                "model_misprediction": self.model_misprediction, "predicted_merit": self.predicted_merit,
                "model_expected_cost": self.model_expected,
                **({"failed": self.failed} if self.failed else {})}


def _controls(problem: Problem, start) -> np.ndarray | None:
    """The commanded controls (N, n_u) of a start: a Rollouts (rollout 0), an object with ``u``,
    an (x, u) pair or an array; None when not finite."""
    if isinstance(start, Rollouts):
        u = start.u[0]
    elif hasattr(start, "u"):
        u = start.u
    elif isinstance(start, (tuple, list)) and len(start) == 2:
        u = start[1]
    else:
        u = start
    u = np.asarray(u, float)
    if u.shape != (problem.steps, problem.plant.n_u) or not np.isfinite(u).all():
        return None
    return u


def _ilqg_runs(problem: Problem, noise: ControlNoise, seeds: dict, max_iter: int, second_order_starts,
               codegen: bool = False) -> list:
    """The model merit's iLQG runs: (solver, tag, starts) from every seed, and with the
    second-order term from ``second_order_starts``."""
    runs = [(NoiseAwareILQG(problem, noise, max_iter=max_iter, codegen=codegen), "", seeds)]
    so = {k: v for k, v in seeds.items() if k in second_order_starts}
    if so:
        runs.append((NoiseAwareILQG(problem, noise, max_iter=max_iter, second_order=True, codegen=codegen), "_so", so))
    return runs


def _predicted_runs(problem: Problem, noise: ControlNoise, seeds: dict, max_iter: int, codegen: bool = False) -> list:
    """The predicted merit's iLQG runs (without and with the second-order term) from
    :data:`PREDICTED_STARTS`."""
    pe = {k: v for k, v in seeds.items() if k in PREDICTED_STARTS}
    if not pe:
        return []
    return [(NoiseAwareILQG(problem, noise, max_iter=max_iter, merit="predicted", tol=PREDICTED_TOL,
                            second_order=so_, codegen=codegen), tag, pe) for so_, tag in ((False, "_pe"), (True, "_sope"))]


class _Candidates:
    """The reference's candidates as they are built: controllers, the iLQG's predictions,
    iterations and statuses, what failed, and the Monte Carlo means on the training draws."""

    def __init__(self, problem: Problem, noise: ControlNoise, training_eps: np.ndarray, label: str, x_bounds=None):
        self.problem, self.noise, self.eps, self.label = problem, noise, training_eps, label
        self.x_bounds = None
        if x_bounds is not None:
            shape = (problem.steps + 1, problem.plant.n_x)
            lb, ub = (np.broadcast_to(np.asarray(b, float), shape) for b in x_bounds)
            if np.isfinite(lb).any() or np.isfinite(ub).any():
                self.x_bounds = (lb, ub)
        self.ctrls, self.predicted, self.iters, self.statuses, self.failed, self.means = {}, {}, {}, {}, {}, {}
        self.model_expected = {}

    def solve(self, runs: list, prune=None) -> None:
        for ilqg, tag, group in runs:
            for name, u0 in group.items():
                if u0 is not None:
                    self._one(ilqg, f"ilqg{tag}_{name}", u0, name, prune)

    def _one(self, ilqg: NoiseAwareILQG, key: str, u0: np.ndarray, name: str, prune=None) -> None:
        try:
            res = ilqg.solve(u0, start=name, prune=prune)
        except (HocpError, ValueError, ArithmeticError) as exc:     # LinAlgError is a ValueError
            self.failed[key] = f"{type(exc).__name__}: {exc}"
            return
        if not np.isfinite(res.expected_cost):
            self.failed[key] = "non-finite expected cost"
            return
        outside = self.outside(res.x)
        if outside:
            self.failed[key] = f"its mean trajectory {outside}, which the optimum is held to"
            return
        for gains in GAINS:
            self.ctrls[f"{key}/{gains}"] = ilqg.controller(res, self.label, gains)
            # the run's own E[J] (what the gate asks about) and each variant's (the full gains are
            # another policy)
            self.model_expected[f"{key}/{gains}"] = float(res.expected_cost)
            E = float(res.expected_cost) if gains == "clamped" else ilqg.expected_cost(res.x, res.u, res.K_full)
            if np.isfinite(E):
                self.predicted[f"{key}/{gains}"] = E
        self.iters[key], self.statuses[key] = res.iterations, res.status

    def outside(self, x: np.ndarray) -> str:
        """How a trajectory (N+1, n_x) leaves the state bounds beyond STATE_BOUND_TOL of max(1,
        |bound|) ('' if it does not, or if there are none; :func:`hocp.simulate.leaves_bounds`)."""
        if self.x_bounds is None:
            return ""
        lb, ub = self.x_bounds
        mag = np.maximum(np.abs(np.where(np.isfinite(lb), lb, 0.0)), np.abs(np.where(np.isfinite(ub), ub, 0.0)))
        return leaves_bounds(x, lb, ub, self.problem.plant.sym.states, STATE_BOUND_TOL * np.maximum(1.0, mag))

    def evaluate(self) -> None:
        """The Monte Carlo mean on the training draws of every candidate not yet evaluated."""
        for name, ctrl in self.ctrls.items():
            if name not in self.means:
                self.means[name] = float(np.mean(feedback_costs(self.problem, ctrl, self.noise, self.eps)))

    def misprediction(self) -> float | None:
        """max |model E[J] / training mean - 1| over the iLQG candidates evaluated so far (the
        optimiser's model, the run's ``expected_cost``: whether its line search follows the cost)."""
        errs = [abs(self.model_expected[k] / m - 1.0) for k, m in self.means.items()
                if k in self.model_expected and np.isfinite(m) and m > 0]
        return max(errs) if errs else None


def noise_aware_reference(problem: Problem, noise: ControlNoise, optimum: OptimalResult,
                          starts: dict | None = None, *, training_eps: np.ndarray,
                          label: str = "optimal", max_iter: int = 100,
                          second_order_starts=SECOND_ORDER_STARTS, x_bounds=None, codegen: bool = False):
    """(controller, :class:`NoisyReference`): the candidate with the lowest mean cost on
    ``training_eps`` (R, N, n_u) (module docstring). ``x_bounds``: the optimum's state bounds
    (lb, ub), each a scalar, (n_x,) or (N+1, n_x): an iLQG candidate whose mean trajectory
    leaves them solves another problem and is left out (named in ``failed``). ``codegen``: the
    iLQG's Functions compiled to C (:class:`~hocp.optimal.ilqg.NoiseAwareILQG`)."""
    if noise.sigma <= 0:
        raise DimensionError("noise_aware_reference: needs noise (sigma > 0)")
    t0 = time.perf_counter()
    c = _Candidates(problem, noise, training_eps, label, x_bounds)
    try:
        c.ctrls["tvlqr"] = optimal_feedback(problem, optimum, label=label)
    except (HocpError, np.linalg.LinAlgError) as exc:
        c.failed["tvlqr"] = f"{type(exc).__name__}: {exc}"
    seeds = {"optimum": optimum.u, "rest": np.tile(rest_controls(problem), (problem.steps, 1))}
    seeds.update({name: _controls(problem, s) for name, s in (starts or {}).items()})
    c.solve(_ilqg_runs(problem, noise, seeds, max_iter, second_order_starts, codegen))
    c.evaluate()
    error = c.misprediction()
    # none measured (every model-merit candidate failed or left the state bounds): the predicted
    # merit's runs, the same model from the same starts, are not tried either
    gated = noise.clipped and error is not None and error > PREDICTED_GATE
    if gated:
        low = min(c.model_expected.values())
        c.solve(_predicted_runs(problem, noise, seeds, max_iter, codegen), prune=(PRUNE_STEPS, PRUNE_RATIO * low))
        c.evaluate()
    if not c.ctrls:
        raise SolverError(f"noise_aware_reference: no candidate could be built ({c.failed})")
    chosen = min(c.means, key=c.means.get)
    rec = NoisyReference(chosen=chosen, training_mean=c.means, predicted=c.predicted, iterations=c.iters,
                         statuses=c.statuses, solve_time_s=time.perf_counter() - t0, failed=c.failed,
                         model_misprediction=error, predicted_merit=gated, model_expected=c.model_expected)
    ctrl = c.ctrls[chosen]
    ctrl.info["reference"] = rec.as_dict()
    return ctrl, rec
