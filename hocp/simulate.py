"""Closed-loop rollouts under control-multiplicative noise.

u_applied = u (1 + sigma eps), eps ~ N(0, I) per control and step, drawn from the generator
passed in (never a global one). With ``clip=True`` (default) the applied control is clipped
to the plant's bounds: an actuator cannot exceed its range. The cost is charged on the
commanded control u (the iLQG convention: noise corrupts the dynamics, not the command).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from . import _interrupt
from ._fast import FastFunction
from .errors import DimensionError, SolverError
from .model import Problem

__all__ = ["simulate", "Rollouts", "best_under_noise"]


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

    @property
    def n_rollouts(self) -> int:
        return self.x.shape[0]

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
        """Mean costs and diagnostics as plain floats (summary.json entries)."""
        return {
            "cost_total": float(self.cost_total.mean()),
            "cost_state": float(self.cost_state.mean()),
            "cost_control": float(self.cost_control.mean()),
            "cost_terminal": float(self.cost_terminal.mean()),
            "cost_total_std": float(self.cost_total.std()),
            "rollouts": self.n_rollouts,
            "sigma": self.sigma,
            **self.diagnostics,
        }

    def plot(self, signals=None, ax=None):
        """Mean and +-1 sd band of named signals over time; returns the figure."""
        from .plotting import plot_rollouts
        return plot_rollouts(self, signals=signals, ax=ax)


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


def simulate(problem: Problem, controller, *, sigma: float = 0.0, rollouts: int = 1,
             rng: np.random.Generator | None = None, clip: bool = True,
             label: str | None = None, x0=None, progress=None) -> Rollouts:
    """Run ``rollouts`` closed-loop rollouts of ``controller`` on ``problem``.

    ``rng`` is required when sigma > 0. ``progress`` is an optional callable called once per
    finished rollout (the CLI passes a progress bar's ``update``).
    """
    if sigma < 0 or not np.isfinite(sigma):
        raise DimensionError(f"sigma: must be a finite number >= 0, got {sigma}")
    if rollouts < 1:
        raise DimensionError(f"rollouts: must be >= 1, got {rollouts}")
    if sigma > 0 and rng is None:
        raise ValueError("simulate: pass a numpy Generator (rng=np.random.default_rng(seed)) when sigma > 0")
    plant, task = problem.plant, problem.task
    N, n_x, n_u, n_y = problem.steps, plant.n_x, plant.n_u, task.n_y
    x0 = problem.x0 if x0 is None else np.asarray(x0, float)
    p = problem.p
    X = np.zeros((rollouts, N + 1, n_x))
    U = np.zeros((rollouts, N, n_u))
    UA = np.zeros((rollouts, N, n_u))
    statuses, fallbacks = Counter(), Counter()
    max_residual, step_time = 0.0, 0.0
    constraint_matrices = []           # X of every low-level step, for the conditioning
    F = FastFunction(problem.F)
    t_start = time.perf_counter()
    for r in range(rollouts):
        controller.reset()
        x = x0.copy()
        X[r, 0] = x
        for k in range(N):
            _interrupt.check()
            try:
                u, info = controller.step(x, k)
            except SolverError as exc:
                raise SolverError(f"simulation of {label or controller.label!r}, rollout {r}, step {k} "
                                  f"(t = {k * problem.dt:g}, max |x| = {np.abs(x).max():.3g}): {exc}") from None
            u = np.asarray(u, float).reshape(n_u)
            if info is not None:
                statuses[info.status] += 1
                if info.fallback:
                    fallbacks[info.fallback] += 1
                max_residual = max(max_residual, info.residual)
                step_time += info.time_s
                if getattr(info, "X", None) is not None:
                    constraint_matrices.append(info.X)
            ua = u * (1.0 + sigma * rng.standard_normal(n_u)) if sigma > 0 else u
            if clip:
                ua = np.clip(ua, plant.u_lb, plant.u_ub)
            x = F(x, ua, p)[0].ravel()
            if not np.isfinite(x).all():
                raise SolverError(f"simulation of {label or controller.label!r} diverged at step {k} "
                                  f"of rollout {r} (non-finite state)")
            U[r, k], UA[r, k], X[r, k + 1] = u, ua, x
        if progress is not None:
            progress(1)
    wall = time.perf_counter() - t_start
    Y = np.array(task.h.map(rollouts * (N + 1))(X.reshape(-1, n_x).T, np.repeat(
        p.reshape(-1, 1), rollouts * (N + 1), axis=1)), float).T.reshape(rollouts, N + 1, n_y)
    costs = [problem.evaluate_cost(X[r], U[r]) for r in range(rollouts)]
    cs = np.array([c.state for c in costs])
    cc = np.array([c.control for c in costs])
    ct = np.array([c.terminal for c in costs])
    n_steps = rollouts * N
    diag = {"controller_steps": n_steps, "mean_step_time_s": (step_time / n_steps) if statuses else None,
            "statuses": dict(statuses), "fallbacks": dict(fallbacks),
            "max_constraint_residual": max_residual if statuses else None,
            "min_singular_ratio": _min_singular_ratio(constraint_matrices)}
    return Rollouts(label=label or getattr(controller, "label", "controller"), t=problem.times,
                    x=X, u=U, u_applied=UA, y=Y, state_names=plant.sym.states,
                    control_names=plant.sym.controls, output_names=task.outputs,
                    cost_state=cs, cost_control=cc, cost_terminal=ct, sigma=float(sigma),
                    diagnostics=diag, wall_time_s=wall)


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
