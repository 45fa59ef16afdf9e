"""Closed-loop rollouts under control-multiplicative noise.

u_applied = u (1 + sigma eps), eps ~ N(0, I) per control and step, drawn from the generator
passed in (never a global one). With ``clip=True`` (default) the applied control is clipped
to the plant's bounds: an actuator cannot exceed its range. The cost is charged on the
commanded control u (the iLQG convention: noise corrupts the dynamics, not the command).
What the plant receives is :class:`hocp.noise.ControlNoise` (the one noise model the optimum
and the hierarchy design against). The draws of all rollouts are taken before the first one
(rollout by rollout, step by step), so rollout r meets the same eps in every controller's
simulation (common random numbers) even when another rollout diverged early.

Divergence: by default (``on_diverge="raise"``) a non-finite state or a failing controller
step raises :class:`~hocp.errors.SolverError`. With ``on_diverge="record"`` (what ``hocp run``
uses) the rollout instead stops at that step, its remaining samples are NaN, and the event is
kept in ``Rollouts.divergence`` (rollout, step, time, signal, value, reason); a rollout also
stops when a state, control or output exceeds :data:`BLOWUP` in magnitude. The other
rollouts go on; ``summary()`` then averages over the finite rollouts only and says how many
diverged (``diverged_rollouts``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from . import _interrupt
from ._fast import FastFunction
from .errors import DimensionError, SolverError
from .model import Problem
from .noise import ControlNoise

__all__ = ["simulate", "Rollouts", "best_under_noise", "BLOWUP"]

#: a state, control, output or cost beyond this magnitude is a blow-up (a diverged rollout);
#: far beyond any physical signal of a well-posed problem in SI units (docs/outputs.md)
BLOWUP = 1e10


@dataclass(frozen=True)
class Rollouts:
    """Result of :func:`simulate`: R rollouts of N steps, signals keep their declared names."""

    label: str
    t: np.ndarray              # (N+1,)
    x: np.ndarray              # (R, N+1, n_x)
    u: np.ndarray              # (R, N, n_u) commanded
    u_applied: np.ndarray      # (R, N, n_u)
    y: np.ndarray              # (R, N+1, n_y)
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    output_names: tuple[str, ...]
    cost_state: np.ndarray     # (R,)
    cost_control: np.ndarray
    cost_terminal: np.ndarray
    sigma: float
    diagnostics: dict = field(default_factory=dict)
    wall_time_s: float = 0.0
    #: with ``on_diverge="record"``: one dict per diverged rollout (rollout, step, t, signal,
    #: value, reason); its samples after ``step`` are NaN
    divergence: tuple = ()
    #: per rollout: low-level steps that used a documented fallback (a QP infeasible...)
    fallback_steps: np.ndarray | None = None

    @property
    def n_rollouts(self) -> int:
        return self.x.shape[0]

    @property
    def diverged(self) -> np.ndarray:
        """(R,) bool: the rollouts that diverged (recorded in ``divergence``)."""
        mask = np.zeros(self.n_rollouts, bool)
        for d in self.divergence:
            mask[d["rollout"]] = True
        return mask

    def finite(self) -> "Rollouts | None":
        """The rollouts that did not diverge (self when none did; None when all did)."""
        keep = ~self.diverged
        if keep.all():
            return self
        if not keep.any():
            return None
        fb = None if self.fallback_steps is None else self.fallback_steps[keep]
        return dataclasses.replace(self, x=self.x[keep], u=self.u[keep], u_applied=self.u_applied[keep],
                                   y=self.y[keep], cost_state=self.cost_state[keep],
                                   cost_control=self.cost_control[keep],
                                   cost_terminal=self.cost_terminal[keep], divergence=(),
                                   fallback_steps=fb)

    @property
    def cost_total(self) -> np.ndarray:
        return self.cost_state + self.cost_control + self.cost_terminal

    def signal(self, name: str) -> np.ndarray:
        """A named state, control or output, shape (R, N+1) or (R, N)."""
        for names, arr in ((self.state_names, self.x), (self.control_names, self.u),
                           (self.output_names, self.y)):
            if name in names:
                return arr[:, :, names.index(name)]
        raise KeyError(f"unknown signal {name!r}; have {self.state_names + self.control_names + self.output_names}")

    def summary(self) -> dict:
        """Mean costs and diagnostics as plain floats (summary.json entries). With diverged
        rollouts the means are over the finite ones (NaN when none is), and
        ``diverged_rollouts`` says how many were left out."""
        ok = ~self.diverged
        mean = (lambda a: float(a[ok].mean())) if ok.any() else (lambda a: float("nan"))  # noqa: E731
        out = {
            "cost_total": mean(self.cost_total),
            "cost_state": mean(self.cost_state),
            "cost_control": mean(self.cost_control),
            "cost_terminal": mean(self.cost_terminal),
            "cost_total_std": float(self.cost_total[ok].std()) if ok.any() else float("nan"),
            "rollouts": self.n_rollouts,
            "sigma": self.sigma,
            **self.diagnostics,
        }
        if self.divergence:
            out["diverged_rollouts"] = int((~ok).sum())
        return out


def _min_singular_ratio(matrices: list) -> float | None:
    """Smallest sigma_min / sigma_max of the low-level constraint matrices X (H B or H B~)
    over all steps: near 0 the step passes close to a singularity of the task (a stretched
    or folded arm), where u(v, x) is ill-conditioned. Rows of X that are exactly zero
    (y = [p; pd] without the predictive step, eq. 52) carry no constraint and are left out;
    None without low-level steps or when X is zero."""
    if not matrices:
        return None
    Xs = np.stack(matrices)
    s = np.linalg.svd(Xs, compute_uv=False)                       # descending per step
    rank_max = np.minimum(Xs.shape[1] - (np.abs(Xs).max(axis=2) == 0).sum(axis=1), Xs.shape[2])
    ok = (rank_max >= 1) & (s[:, 0] > 0)
    if not ok.any():
        return None
    idx = np.nonzero(ok)[0]
    return float(np.min(s[idx, rank_max[idx] - 1] / s[idx, 0]))


class _Record:
    """What the rollouts of one :func:`simulate` call fill in: the trajectories, the low
    level's step statistics, the divergences."""

    def __init__(self, rollouts: int, N: int, n_x: int, n_u: int):
        self.X = np.zeros((rollouts, N + 1, n_x))
        self.U = np.zeros((rollouts, N, n_u))
        self.UA = np.zeros((rollouts, N, n_u))
        self.statuses, self.fallbacks = Counter(), Counter()
        self.max_residual, self.step_time = 0.0, 0.0
        self.matrices: list = []           # X of every low-level step, for the conditioning
        self.divergence: list[dict] = []
        self.fb_steps = np.zeros(rollouts, int)

    def step_info(self, info, r: int) -> None:
        """One controller step's report (a LowLevelStep, or None for a plain controller)."""
        if info is None:
            return
        self.statuses[info.status] += 1
        if info.fallback:
            self.fallbacks[info.fallback] += 1
            self.fb_steps[r] += 1
        self.max_residual = max(self.max_residual, info.residual)
        self.step_time += info.time_s
        if getattr(info, "X", None) is not None:
            self.matrices.append(info.X)

    def diagnostics(self, n_steps: int) -> dict:
        n_run = sum(self.statuses.values())
        return {"controller_steps": n_steps, "mean_step_time_s": (self.step_time / n_run) if n_run else None,
                "statuses": dict(self.statuses), "fallbacks": dict(self.fallbacks),
                "max_constraint_residual": self.max_residual if self.statuses else None,
                "min_singular_ratio": _min_singular_ratio(self.matrices)}


def _check_arguments(problem: Problem, sigma: float, rollouts: int, rng, eps, on_diverge: str) -> None:
    if on_diverge not in ("raise", "record"):
        raise ValueError(f"simulate: on_diverge must be 'raise' or 'record', got {on_diverge!r}")
    if sigma < 0 or not np.isfinite(sigma):
        raise DimensionError(f"sigma: must be a finite number >= 0, got {sigma}")
    if rollouts < 1:
        raise DimensionError(f"rollouts: must be >= 1, got {rollouts}")
    if sigma > 0 and rng is None and eps is None:
        raise ValueError("simulate: pass a numpy Generator (rng=np.random.default_rng(seed)) when sigma > 0")


def _rollout(rec: _Record, r: int, problem: Problem, controller, x0, eps_r, noise: ControlNoise, F,
             record: bool, name: str) -> None:
    """Rollout ``r`` into ``rec``: ``controller`` from ``x0``, the plant driven by the
    delivered control (draws ``eps_r``, None without noise); stopped at a recorded divergence."""
    plant, n_u, p = problem.plant, problem.plant.n_u, problem.p
    X, U, UA = rec.X, rec.U, rec.UA
    controller.reset()
    x = x0.copy()
    X[r, 0] = x
    for k in range(problem.steps):
        _interrupt.check()
        try:
            u, info = controller.step(x, k)
        except SolverError as exc:
            if not record:
                raise SolverError(f"simulation of {name!r}, rollout {r}, step {k} "
                                  f"(t = {k * problem.dt:g}, max |x| = {np.abs(x).max():.3g}): {exc}") from None
            state = describe_state(plant.sym.states, x)
            _stop(X, U, UA, r, k, rec.divergence, problem, None, None,
                  f"the controller failed at step {k} (t = {k * problem.dt:g}; {state}): "
                  f"{type(exc).__name__}: {exc}")
            return
        u = np.asarray(u, float).reshape(n_u)
        rec.step_info(info, r)
        ua = noise.deliver(u, None if eps_r is None else eps_r[k])
        x = F(x, ua, p)[0].ravel()
        bad = _bad_signal(x, u, plant) if record else None
        if not record and not np.isfinite(x).all():
            raise SolverError(f"simulation of {name!r} diverged at step {k} "
                              f"of rollout {r} (non-finite state)")
        U[r, k], UA[r, k], X[r, k + 1] = u, ua, x
        if bad is not None:
            _stop(X, U, UA, r, k, rec.divergence, problem, *bad)
            return


def simulate(problem: Problem, controller, *, sigma: float = 0.0, rollouts: int = 1,
             rng: np.random.Generator | None = None, clip: bool = True,
             label: str | None = None, x0=None, progress=None, on_diverge: str = "raise",
             eps: np.ndarray | None = None) -> Rollouts:
    """Run ``rollouts`` closed-loop rollouts of ``controller`` on ``problem``.

    ``rng`` is required when sigma > 0 (or give the draws ``eps`` (rollouts, N, n_u)
    directly). ``progress`` is an optional callable called once per finished rollout (the
    CLI passes a progress bar's ``update``). ``on_diverge``: ``"raise"`` (a SolverError) or
    ``"record"`` (the module docstring).
    """
    _check_arguments(problem, sigma, rollouts, rng, eps, on_diverge)
    record = on_diverge == "record"
    plant, task = problem.plant, problem.task
    N, n_x, n_u, n_y = problem.steps, plant.n_x, plant.n_u, task.n_y
    noise = ControlNoise.for_plant(plant, sigma, clip)
    if sigma > 0:
        eps = noise.draws(rng, rollouts, N) if eps is None else np.asarray(eps, float)
        if eps.shape != (rollouts, N, n_u):
            raise DimensionError(f"simulate: eps must have shape {(rollouts, N, n_u)}, got {eps.shape}")
    x0 = problem.x0 if x0 is None else np.asarray(x0, float)
    p = problem.p
    rec = _Record(rollouts, N, n_x, n_u)
    F = FastFunction(problem.F)
    t_start = time.perf_counter()
    name = label or getattr(controller, "label", "controller")
    # a recorded divergence is reported once, in the result, not as numpy warnings on the way
    with np.errstate(over="ignore", invalid="ignore") if record else contextlib.nullcontext():
        for r in range(rollouts):
            _rollout(rec, r, problem, controller, x0, eps[r] if sigma > 0 else None, noise, F, record, name)
            if progress is not None:
                progress(1)
    wall = time.perf_counter() - t_start
    X, U = rec.X, rec.U
    Y = np.array(task.h.map(rollouts * (N + 1))(X.reshape(-1, n_x).T, np.repeat(
        p.reshape(-1, 1), rollouts * (N + 1), axis=1)), float).T.reshape(rollouts, N + 1, n_y)
    costs = [problem.evaluate_cost(X[r], U[r]) for r in range(rollouts)]
    cs = np.array([c.state for c in costs])
    cc = np.array([c.control for c in costs])
    ct = np.array([c.terminal for c in costs])
    if record:
        with np.errstate(all="ignore"):
            _check_outputs_and_costs(problem, X, U, Y, (cs, cc, ct), rec.divergence)
    return Rollouts(label=name, t=problem.times,
                    x=X, u=U, u_applied=rec.UA, y=Y, state_names=plant.sym.states,
                    control_names=plant.sym.controls, output_names=task.outputs,
                    cost_state=cs, cost_control=cc, cost_terminal=ct, sigma=float(sigma),
                    diagnostics=rec.diagnostics(rollouts * N), wall_time_s=wall, divergence=tuple(rec.divergence),
                    fallback_steps=rec.fb_steps)


def leaves_bounds(x: np.ndarray, lb, ub, names, tol=0.0) -> str:
    """How a trajectory x (N+1, n_x) leaves the state bounds [lb, ub] by more than ``tol`` (a
    number or one per state): the worst state, by how much and at which step; '' if it does not."""
    with np.errstate(invalid="ignore"):
        over = np.maximum(x - ub, 0) + np.maximum(lb - x, 0)
        bad = over > tol
    if not bad.any():
        return ""
    k, i = np.unravel_index(np.argmax(np.where(bad, over, 0.0)), over.shape)
    return f"leaves the state bounds (state {names[i]!r} by {over[k, i]:.3g} at step {k})"


def describe_state(names, x) -> str:
    """``"q1 = 0.3, q2 = 1.2, ..."``: a state named in a message (divergence, failed steps)."""
    return ", ".join(f"{n} = {v:.3g}" for n, v in zip(names, x))


def _bad_signal(x: np.ndarray, u: np.ndarray, plant) -> tuple[str, float] | None:
    """(name, value) of the first non-finite or blown-up (|.| > BLOWUP) control or state."""
    for names, vals in ((plant.sym.controls, u), (plant.sym.states, x)):    # the cause first
        i = first_bad(vals)
        if i is not None:
            return names[i], float(vals[i])
    return None


def _stop(X, U, UA, r: int, k: int, divergence: list, problem: Problem, signal, value, reason=None) -> None:
    """Record that rollout r diverged at step k; its later samples become NaN."""
    if reason is None:
        what = "non-finite" if not np.isfinite(value) else f"|{signal}| > {BLOWUP:g} (blow-up)"
        reason = f"{signal} = {value:.3g} after step {k} ({what})"
        X[r, k + 2:] = np.nan
        U[r, k + 1:] = UA[r, k + 1:] = np.nan
    else:
        X[r, k + 1:] = np.nan
        U[r, k:] = UA[r, k:] = np.nan
    kind = "error" if signal is None else "non_finite" if not np.isfinite(value) else "blow_up"
    divergence.append({"rollout": r, "step": k, "t": k * problem.dt, "signal": signal,
                       "value": value, "reason": reason, "kind": kind})


def first_bad(vals: np.ndarray) -> int | None:
    """Index (along the first axis) of the first non-finite or blown-up entry, or None. The
    common all-good case is one max (a NaN fails the comparison): this runs at every step."""
    if np.abs(vals).max(initial=0.0) <= BLOWUP:
        return None
    bad = ~(np.abs(vals) <= BLOWUP)            # NaN and +-inf included
    return int(np.argwhere(bad)[0][0])


def _check_outputs_and_costs(problem: Problem, X, U, Y, costs, divergence: list) -> None:
    """Record rollouts (not yet diverged) whose outputs or costs are non-finite or blown up,
    naming the signal and the first step where it happens (q and r per step)."""
    done = {d["rollout"] for d in divergence}
    N, dt = problem.steps, problem.dt
    qm, rm = problem._cost_fns
    P = np.repeat(problem.p.reshape(-1, 1), N, axis=1)
    outs = problem.task.outputs
    for r in range(X.shape[0]):
        if r in done:
            continue
        found = None
        k = first_bad(Y[r])
        if k is not None:
            j = first_bad(Y[r, k])
            found = (k, outs[j], float(Y[r, k, j]), "output")
        elif not all(np.isfinite(c[r]) and abs(c[r]) <= BLOWUP for c in costs):
            q = np.array(qm(problem.times[:-1].reshape(1, -1), X[r, :-1].T, P), float).ravel()
            rr = np.array(rm(X[r, :-1].T, U[r].T, P), float).ravel()
            kq, kr = first_bad(q), first_bad(rr)
            if kq is not None and (kr is None or kq <= kr):
                found = (kq, "running cost q", float(q[kq] / dt), "cost")
            elif kr is not None:
                found = (kr, "control cost 1/2 u'R(x)u", float(rr[kr] / dt), "cost")
            else:
                found = (N, "terminal cost", float(costs[2][r]), "cost")
        if found is None:
            continue
        k, sig, val, what = found
        state = describe_state(problem.plant.sym.states, X[r, min(k, N)])
        kind = "non_finite" if not np.isfinite(val) else "blow_up"
        desc = "not finite" if kind == "non_finite" else f"beyond {BLOWUP:g} in magnitude (blow-up)"
        divergence.append({"rollout": r, "step": k, "t": k * dt, "signal": sig, "value": val, "kind": kind,
                           "reason": f"{what} {sig} = {val:.3g} is {desc} at step {k} (t = {k * dt:g}; {state})"})


def best_under_noise(problem: Problem, candidates: dict, sigma: float, *, rollouts: int,
                     seed: int) -> tuple[str, dict[str, float]]:
    """The candidate controller (name -> controller) with the lowest mean cost under noise
    ``sigma`` on ``rollouts`` training rollouts, all candidates on the same random draws
    (common random numbers, generator seeded with ``seed``); (name, mean cost per name).
    Studies draw ``seed`` apart from their evaluation seeds, so the choice is not fitted to
    the rollouts it is judged on."""
    means = {}
    for name, ctrl in candidates.items():
        ro = simulate(problem, ctrl, sigma=sigma, rollouts=rollouts, rng=np.random.default_rng(seed))
        means[name] = float(ro.cost_total.mean())
    return min(means, key=means.get), means
