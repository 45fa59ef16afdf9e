"""The reference optimum's NLP: the full optimal-control problem, solved by IPOPT or fatrop.

:class:`OptimalControl` transcribes a :class:`~hocp.model.Problem` by direct multiple
shooting over all states and all controls, stage by stage (:mod:`.transcription`),

    min   phi(x_N) + dt * sum_{k=0}^{N-1} [ q(t_k, x_k) + 1/2 u_k^T R(x_k) u_k ]
    s.t.  x_0 = x0,   x_{k+1} = F(x_k, u_k, p)             (k = 0 .. N-1)
          u_lb <= u_k <= u_ub,   x_lb <= x_k <= x_ub      (k = 0 .. N, optional)

with exactly ``problem.F`` (the Euler or RK4 step the simulator uses) and exactly the cost
convention of :mod:`hocp.model`, so the NLP objective and ``problem.evaluate_cost`` of the
returned trajectory agree to round-off. IPOPT (the default) or fatrop solves it through
``casadi.nlpsol`` with exact derivatives (:mod:`.solvers`: options, statuses, and why IPOPT
is the default). ``x_0`` is a variable tied to ``x0`` by an equality constraint (not by
fixing its bounds), so an ``x0`` outside the state bounds is reported as infeasible instead
of being a malformed bound.

With ``codegen=True`` the NLP's functions (constraints, objective gradient, constraint
Jacobian, Lagrangian Hessian) are compiled to C once per machine and problem structure
(:func:`hocp._codegen.compiled_nlpsol`); starts, targets (parameter values), x0, bounds and
the continuation weight are inputs of the compiled functions, so a multi-start or a study
over targets compiles nothing new. It is opt-in: benchmarks/RESULTS.md ("the NLP compiled")
has the measurements.

The feedback around the optimum lives in :mod:`hocp.optimal.feedback`.
"""
from __future__ import annotations

import copy
import time
import warnings
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .. import _interrupt
from ..errors import DimensionError, SolverError
from ..model import CostBreakdown, Problem
from ..simulate import Rollouts
from .solvers import (DEFAULT_FATROP, DEFAULT_IPOPT, DEFAULT_SOLVER, FATROP_STATUS, FEASIBLE_TOL,
                      INACCURATE_FEASIBLE, IPOPT_STATUS, OK_STATUSES, SOLVERS, build_solver, classify_fatrop,
                      classify_ipopt, fatrop_bounds, fatrop_objective_scale, ipopt_defaults, solver_options)
from .transcription import StageLayout, transcribe

__all__ = ["OptimalControl", "OptimalResult", "IPOPT_STATUS", "FATROP_STATUS", "DEFAULT_IPOPT", "DEFAULT_FATROP",
           "ipopt_defaults", "solve_optimal", "OK_STATUSES", "INACCURATE_FEASIBLE", "FEASIBLE_TOL",
           "classify_ipopt", "SOLVERS", "DEFAULT_SOLVER"]


@dataclass(frozen=True)
class OptimalResult:
    """One NLP solve: hocp status, the solver's message, the trajectory and its cost breakdown."""

    status: str                  # optimal | inaccurate | optimal_inaccurate | infeasible | max-iterations | error
    message: str                 # IPOPT's return_status, fatrop's (solvers.FATROP_MESSAGE) or casadi's exception text
    iterations: int
    solve_time_s: float
    t: np.ndarray                # (N+1,)
    x: np.ndarray                # (N+1, n_x)
    u: np.ndarray                # (N, n_u)
    cost: CostBreakdown          # problem.evaluate_cost(x, u)
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    objective: float             # the NLP objective the solver reports (equals cost.total)
    constraint_violation: float  # max violation of dynamics, x0 and bounds at the solution

    @property
    def success(self) -> bool:
        return self.status in OK_STATUSES

    def signal(self, name: str) -> np.ndarray:
        """A named state (N+1,) or control (N,)."""
        for names, arr in ((self.state_names, self.x), (self.control_names, self.u)):
            if name in names:
                return arr[:, names.index(name)]
        raise KeyError(f"unknown signal {name!r}; have {self.state_names + self.control_names}")

    def summary(self) -> dict:
        """Costs, status and solver statistics as plain Python values."""
        return {**{k: float(v) for k, v in self.cost.as_dict().items()},
                "status": self.status, "message": self.message,
                "iterations": int(self.iterations), "solve_time_s": float(self.solve_time_s)}

    def plot(self) -> Any:
        """States (top) and controls (bottom, zero-order hold) over time; returns the figure."""
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(2, 1, figsize=(6, 4), sharex=True)
        for i, name in enumerate(self.state_names):
            axes[0].plot(self.t, self.x[:, i], label=name)
        for i, name in enumerate(self.control_names):
            axes[1].step(self.t[:-1], self.u[:, i], where="post", label=name)
        axes[0].set_ylabel("state")
        axes[1].set_ylabel("control")
        axes[1].set_xlabel("t [s]")
        axes[0].set_title(f"optimal ({self.status}, J = {self.cost.total:.6g})", fontsize=9)
        for a in axes:
            a.legend(fontsize=7)
        fig.tight_layout()
        return fig


def _state_bounds(vals, default: float, N: int, n_x: int, what: str) -> np.ndarray:
    """Scalar, (n_x,) or (N+1, n_x) state bound -> (N+1, n_x) array."""
    if vals is None:
        return np.full((N + 1, n_x), default)
    arr = np.asarray(vals, dtype=float)
    if arr.size == 1:
        arr = np.full(n_x, arr.item())
    if arr.shape == (n_x,):
        arr = np.broadcast_to(arr, (N + 1, n_x))
    if arr.shape != (N + 1, n_x):
        raise DimensionError(f"{what}: expected a scalar, {n_x} entries or shape {(N + 1, n_x)}, "
                             f"got shape {np.shape(vals)}")
    if np.isnan(arr).any():
        raise DimensionError(f"{what}: NaN in bounds")
    return np.array(arr, dtype=float)


class OptimalControl:
    """The full optimal-control NLP of a problem (stage-wise multiple shooting, exact derivatives).

    ``solver`` is ``"ipopt"`` (default, :data:`DEFAULT_SOLVER`) or ``"fatrop"``; ``ipopt`` /
    ``fatrop`` is a dict of that solver's options, passed through (IPOPT's under casadi's
    ``ipopt.`` prefix), each overriding hocp's defaults (:func:`ipopt_defaults`,
    :data:`DEFAULT_FATROP`; the one exception: ``print_time``, casadi's own timing printout,
    default False, goes to casadi); ``expand`` expands the MX graph into SX before solving
    (faster evaluation in the CasADi VM); ``codegen`` compiles the NLP's functions to C
    (module docstring; the compiled functions come from the MX graph, so ``expand`` then
    only concerns the VM fallback); ``x_lb`` / ``x_ub`` are optional state bounds: a scalar,
    one value per state, or one row per step (N+1, n_x), applied at every k = 0 .. N.
    Unknown keywords raise TypeError (Python's, naming them); options casadi or the solver
    reject raise :class:`~hocp.errors.SolverError` here. Should fatrop's structure detection
    reject the NLP (it accepts every stage-wise transcription hocp builds), IPOPT solves it,
    with a warning, and ``solver_name`` says so.
    """

    def __init__(self, problem: Problem, *, solver: str = DEFAULT_SOLVER, expand: bool = True,
                 ipopt: Mapping[str, Any] | None = None, fatrop: Mapping[str, Any] | None = None,
                 codegen: bool = False, x_lb=None, x_ub=None):
        if not isinstance(problem, Problem):
            raise TypeError(f"OptimalControl: expected a hocp Problem, "
                            f"got {type(problem).__name__}")
        self.problem, self.expand, self.codegen = problem, bool(expand), bool(codegen)
        N, n_x = problem.steps, problem.plant.n_x
        self.layout = StageLayout(N, n_x, problem.plant.n_u)
        self.x_lb = _state_bounds(x_lb, -np.inf, N, n_x, "x_lb")
        self.x_ub = _state_bounds(x_ub, np.inf, N, n_x, "x_ub")
        bad = np.argwhere(self.x_lb > self.x_ub)
        if bad.size:
            k, i = (int(v) for v in bad[0])
            raise DimensionError(f"state bounds: x_lb > x_ub for state "
                                 f"{problem.plant.sym.states[i]!r} at step {k} "
                                 f"({self.x_lb[k, i]} > {self.x_ub[k, i]})")
        self.options = solver_options(solver, problem, self.layout.n_g, expand=self.expand,
                                      ipopt=ipopt, fatrop=fatrop)
        self.solver_name = solver
        self._obj_scale = fatrop_objective_scale(problem, fatrop) if solver == "fatrop" else 1.0
        self.solver = self._build()
        self._bounds = self._bound_vectors()

    def _build(self):
        nlp = transcribe(self.problem, self._obj_scale)
        if self.solver_name != "fatrop":
            return build_solver(nlp, self.solver_name, self.options, codegen=self.codegen)
        try:
            return build_solver(nlp, "fatrop", self.options, codegen=self.codegen)
        except SolverError as exc:
            if "structure" not in str(exc).lower():
                raise
            warnings.warn(f"OptimalControl: fatrop's structure detection rejected the NLP; solving with "
                          f"IPOPT ({exc!s:.200})", stacklevel=3)
        self.solver_name, self._obj_scale = "ipopt", 1.0
        self.options = solver_options("ipopt", self.problem, self.layout.n_g, expand=self.expand)
        return build_solver(transcribe(self.problem), "ipopt", self.options, codegen=self.codegen)

    def bind(self, problem: Problem) -> "OptimalControl":
        """The same NLP for another problem of the same plant, task, cost and horizon (another
        target: its parameter values and x0 are NLP parameters): the solver is shared,
        nothing is rebuilt or recompiled (build once, solve many)."""
        from ..lowlevel.controller import _check_same_structure
        _check_same_structure(self.problem, problem, "OptimalControl.bind")
        other = copy.copy(self)
        other.problem = problem
        other._bounds = other._bound_vectors()
        return other

    def _bound_vectors(self) -> dict:
        """The solver's bounds and parameters; the declared bounds (the ones the result is checked
        against) are kept apart when the solver's differ (fatrop's, :func:`~.solvers.fatrop_bounds`)."""
        pr, lay = self.problem, self.layout
        N = pr.steps
        lbu, ubu = np.tile(pr.plant.u_lb, (N, 1)), np.tile(pr.plant.u_ub, (N, 1))
        lbx, ubx = lay.pack(self.x_lb, lbu), lay.pack(self.x_ub, ubu)
        self._declared = (lbx, ubx)
        if self.solver_name == "fatrop":
            lbx, ubx = fatrop_bounds(lbx, ubx)
        return {"lbx": lbx, "ubx": ubx, "lbg": np.zeros(lay.n_g), "ubg": np.zeros(lay.n_g),
                "p": np.concatenate([pr.p, pr.x0, [1.0]])}

    def initial_guess(self, init=None) -> tuple[np.ndarray, np.ndarray]:
        """(x_traj, u_traj) from None / "zero", an (x, u) pair or a Rollouts (rollout 0)."""
        pr = self.problem
        N, n_x, n_u = pr.steps, pr.plant.n_x, pr.plant.n_u
        if init is None or (isinstance(init, str) and init == "zero"):
            u0 = np.clip(np.zeros(n_u), pr.plant.u_lb, pr.plant.u_ub)
            return np.tile(pr.x0, (N + 1, 1)), np.tile(u0, (N, 1))
        if isinstance(init, Rollouts):
            xs, us = init.x[0], init.u[0]
        elif isinstance(init, (tuple, list)) and len(init) == 2:
            xs, us = init
        else:
            raise TypeError(f"solve(init=...): expected None, 'zero', an (x_traj, u_traj) pair or "
                            f"a Rollouts, got {init!r:.60}")
        xs, us = np.asarray(xs, float), np.asarray(us, float)
        if xs.shape != (N + 1, n_x) or us.shape != (N, n_u):
            raise DimensionError(f"solve(init=...): expected x {(N + 1, n_x)} and u {(N, n_u)}, "
                                 f"got {xs.shape} and {us.shape}")
        if not (np.isfinite(xs).all() and np.isfinite(us).all()):
            raise DimensionError("solve(init=...): the initial guess has non-finite entries")
        return xs, us

    def solve(self, init=None, *, r_scale: float = 1.0) -> OptimalResult:
        """Solve the NLP from ``init``; a failed solve is returned with its status, not raised.
        ``r_scale`` weights the control cost (a continuation stage; the result's ``cost`` is
        always the problem's own cost of the returned trajectory)."""
        if not (np.isfinite(r_scale) and r_scale > 0):
            raise DimensionError(f"solve(r_scale=...): must be a finite number > 0, got {r_scale}")
        xs, us = self.initial_guess(init)
        w0 = self.layout.pack(xs, us)
        t0 = time.perf_counter()
        self._inf_du = None
        bounds = dict(self._bounds)
        bounds["p"] = np.concatenate([bounds["p"][:-1], [float(r_scale)]])
        if self.solver_name == "fatrop" and not self._finite_at(w0, bounds["p"]):
            nan = np.full(self._bounds["lbg"].shape, np.nan)
            return self._result(w0, np.nan, nan, "Fatrop_Not_Started: the NLP or its derivatives are not finite "
                                "at the initial guess", 0, time.perf_counter() - t0)
        try:
            with _interrupt.guard():    # Ctrl-C during the solve is raised, not reported as a failure
                sol = self.solver(x0=w0, **bounds)
            stats = self.solver.stats()
            inf_du = (stats.get("iterations") or {}).get("inf_du") or []
            self._inf_du = float(inf_du[-1]) if len(inf_du) else None
            message = stats.get("return_status", "unknown")
            w = np.array(sol["x"], float).reshape(-1)
            f, g = float(sol["f"]) / self._obj_scale, np.array(sol["g"], float).reshape(-1)
        except RuntimeError as exc:  # casadi errors during the solve become status "error"
            stats, message = {}, f"casadi: {exc}"
            w, f, g = np.full(w0.shape, np.nan), np.nan, np.full(self._bounds["lbg"].shape, np.nan)
        elapsed = time.perf_counter() - t0
        iterations = int(stats.get("iter_count", 0))
        if self.solver_name == "fatrop" and isinstance(message, int):
            return self._result(w, f, g, message, iterations, elapsed, fatrop_code=message)
        return self._result(w, f, g, str(message), iterations, elapsed)

    def _finite_at(self, w0: np.ndarray, p: np.ndarray) -> bool:
        """Whether the objective, the constraints and the objective's gradient are finite at w0:
        fatrop does not stop on an infinite value at its first iterate (it ran on, for minutes,
        on tests/optimal/test_optimal.py's NaN problem), where IPOPT stops with Invalid_Number_Detected.
        (The two cheapest evaluations, ~0.1 ms: the Jacobian and Hessian are not checked.)"""
        with np.errstate(all="ignore"):
            outs = self.solver.oracle().call([w0, p]) + self.solver.get_function("nlp_grad_f").call([w0, p])
        return all(np.isfinite(o.nonzeros()).all() for o in outs)

    def _result(self, w, f, g, message, iterations, elapsed, fatrop_code: int | None = None) -> OptimalResult:
        pr = self.problem
        x, u = self.layout.unpack(w)
        cost = (pr.evaluate_cost(x, u) if np.isfinite(w).all()
                else CostBreakdown(np.nan, np.nan, np.nan))
        lbx, ubx = self._declared
        viol = np.concatenate([np.abs(g), np.maximum(lbx - w, 0), np.maximum(w - ubx, 0)])
        if fatrop_code is not None:
            max_iter = int(self.options["fatrop"].get("max_iter", 1000))
            status, message = classify_fatrop(fatrop_code, iterations, max_iter, w, viol)
        else:
            status = IPOPT_STATUS.get(message, "error")
        if not (np.isfinite(f) and np.isfinite(g).all() and np.isfinite(cost.total)):
            status, message = "error", f"{message} (non-finite solution)"
        if status == "error" and message in INACCURATE_FEASIBLE:
            status, message = classify_ipopt(message, w, viol, getattr(self, "_inf_du", None))
        return OptimalResult(status=status, message=message, iterations=iterations,
                             solve_time_s=elapsed, t=pr.times, x=x, u=u, cost=cost,
                             state_names=pr.plant.sym.states,
                             control_names=pr.plant.sym.controls,
                             objective=float(f), constraint_violation=float(np.max(viol)))

    def __repr__(self) -> str:
        bounded = bool(np.isfinite(self.x_lb).any() or np.isfinite(self.x_ub).any())
        return (f"OptimalControl({self.problem.name!r}, steps={self.problem.steps}, solver={self.solver_name!r}, "
                f"expand={self.expand}, codegen={self.codegen}, state_bounds={bounded})")


def solve_optimal(problem: Problem, *, init=None, solver: str = DEFAULT_SOLVER, expand: bool = True,
                  ipopt: Mapping[str, Any] | None = None, fatrop: Mapping[str, Any] | None = None,
                  codegen: bool = False, x_lb=None, x_ub=None) -> OptimalResult:
    """One-shot: ``OptimalControl(problem, ...).solve(init)``."""
    return OptimalControl(problem, solver=solver, expand=expand, ipopt=ipopt, fatrop=fatrop, codegen=codegen,
                          x_lb=x_lb, x_ub=x_ub).solve(init)
