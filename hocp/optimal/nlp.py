"""The reference optimum's NLP: the full optimal-control problem, solved by IPOPT.

:class:`OptimalControl` transcribes a :class:`~hocp.model.Problem` by direct multiple
shooting over all states and all controls,

    min   phi(x_N) + dt * sum_{k=0}^{N-1} [ q(t_k, x_k) + 1/2 u_k^T R(x_k) u_k ]
    s.t.  x_0 = x0,   x_{k+1} = F(x_k, u_k, p)             (k = 0 .. N-1)
          u_lb <= u_k <= u_ub,   x_lb <= x_k <= x_ub      (k = 0 .. N, optional)

with exactly ``problem.F`` (the Euler or RK4 step the simulator uses) and exactly the cost
convention of :mod:`hocp.model`, so the NLP objective and ``problem.evaluate_cost`` of the
returned trajectory agree to round-off. IPOPT solves it through ``casadi.nlpsol`` with exact
derivatives. ``x_0`` is a variable tied to ``x0`` by an equality constraint (not by fixing
its bounds), so an ``x0`` outside the state bounds is reported by IPOPT as infeasible
instead of being a malformed bound.

IPOPT status -> hocp status (DESIGN.md, house style 3) is the explicit map
:data:`IPOPT_STATUS`. ``Restoration_Failed`` maps to ``infeasible``: the restoration phase
is entered when IPOPT cannot reduce the constraint violation, and for hocp's problems (smooth
dynamics, box bounds, exact derivatives) its failure means it found no feasible point; the
IPOPT name is kept in ``message`` for anyone who wants to tell the two apart. Any status not
in the map is ``error``, and so is any non-finite solution, whatever IPOPT said.

Inaccurate but feasible: IPOPT stops with ``Search_Direction_Becomes_Too_Small`` (or
``Feasible_Point_Found``, ``Error_In_Step_Computation``) when it cannot improve any more,
typically at the optimum within round-off. Such a stop is ``optimal_inaccurate`` (usable,
like ``optimal``; :data:`OK_STATUSES`) when the returned point is finite and feasible: its
max constraint violation (dynamics, x0, bounds) is at most :data:`FEASIBLE_TOL` x (1 + max
|w|). The message then says so and gives the violation and IPOPT's last dual infeasibility.
Otherwise it stays ``error``.

The feedback around the optimum lives in :mod:`hocp.optimal.feedback`.
"""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from typing import Any, Mapping

import casadi as ca
import numpy as np

from .. import _interrupt
from ..errors import DimensionError, SolverError
from ..model import CostBreakdown, Problem
from ..simulate import Rollouts

__all__ = ["OptimalControl", "OptimalResult", "IPOPT_STATUS", "DEFAULT_IPOPT", "ipopt_defaults",
           "solve_optimal", "OK_STATUSES", "INACCURATE_FEASIBLE", "classify_ipopt"]

#: IPOPT ``return_status`` -> hocp status. Anything not listed is ``error``.
IPOPT_STATUS: dict[str, str] = {
    "Solve_Succeeded": "optimal",
    "Solved_To_Acceptable_Level": "inaccurate",
    "Infeasible_Problem_Detected": "infeasible",
    "Restoration_Failed": "infeasible",
    "Maximum_Iterations_Exceeded": "max-iterations",
    "Maximum_CpuTime_Exceeded": "max-iterations",
    "Maximum_WallTime_Exceeded": "max-iterations",
    "Search_Direction_Becomes_Too_Small": "error",
    "Diverging_Iterates": "error",
    "User_Requested_Stop": "error",
    "Feasible_Point_Found": "error",
    "Error_In_Step_Computation": "error",
    "Not_Enough_Degrees_Of_Freedom": "error",
    "Invalid_Problem_Definition": "error",
    "Invalid_Option": "error",
    "Invalid_Number_Detected": "error",
    "Unrecoverable_Exception": "error",
    "NonIpopt_Exception_Thrown": "error",
    "Insufficient_Memory": "error",
    "Internal_Error": "error",
}

#: IPOPT stops that are usable when the point is feasible (``optimal_inaccurate``)
INACCURATE_FEASIBLE = ("Search_Direction_Becomes_Too_Small", "Feasible_Point_Found", "Error_In_Step_Computation")
#: the relative constraint violation up to which such a point counts as feasible
FEASIBLE_TOL = 1e-6
#: statuses of a usable solve (``OptimalResult.success``; best-of selections keep them)
OK_STATUSES = ("optimal", "inaccurate", "optimal_inaccurate")

#: hocp's IPOPT defaults; each is overridden by the same key in ``ipopt=``. A reference
#: optimum should be tighter than the controllers it judges: ``tol`` 1e-10 (IPOPT: 1e-8).
#: With ``bound_relax_factor`` 0 the iterates never leave the bounds, so the returned optimum
#: respects them exactly and no final projection separates IPOPT's objective from the cost
#: of the returned trajectory. See also :func:`ipopt_defaults` (objective scaling 1/dt).
DEFAULT_IPOPT = {"print_level": 0, "sb": "yes", "tol": 1e-10, "bound_relax_factor": 0.0}


def ipopt_defaults(problem: Problem) -> dict:
    """:data:`DEFAULT_IPOPT` plus ``obj_scaling_factor`` = 1 / dt.

    Every running-cost term carries a factor dt, so gradients and bound multipliers are
    O(dt); an interior point then stops ~mu / multiplier away from an active bound, which at
    dt = 0.01 costs ~1e-7 relative accuracy. Scaling the objective by 1/dt (IPOPT unscales
    f and the multipliers it returns) gives O(1) multipliers per step.
    """
    return {**DEFAULT_IPOPT, "obj_scaling_factor": 1.0 / problem.dt}


@dataclass(frozen=True)
class OptimalResult:
    """One NLP solve: hocp status, IPOPT's message, the trajectory and its cost breakdown."""

    status: str                  # optimal | inaccurate | optimal_inaccurate | infeasible | max-iterations | error
    message: str                 # IPOPT's return_status (or casadi's exception text)
    iterations: int
    solve_time_s: float
    t: np.ndarray                # (N+1,)
    x: np.ndarray                # (N+1, n_x)
    u: np.ndarray                # (N, n_u)
    cost: CostBreakdown          # problem.evaluate_cost(x, u)
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    objective: float             # the NLP objective IPOPT reports (equals cost.total)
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


def _solver_options(expand: bool, ipopt: Mapping[str, Any] | None, defaults: dict) -> dict:
    if ipopt is not None and not isinstance(ipopt, Mapping):
        raise TypeError(f"ipopt: expected a dict of IPOPT options, got {type(ipopt).__name__}")
    user = dict(ipopt or {})
    # 'print_time' is casadi's option, not IPOPT's (IPOPT would reject it): hand it to casadi.
    opts = {"expand": bool(expand), "error_on_fail": False,
            "print_time": bool(user.pop("print_time", False))}
    for key, value in {**defaults, **user}.items():
        opts[f"ipopt.{key}"] = value
    return opts


class OptimalControl:
    """The full optimal-control NLP of a problem (multiple shooting, IPOPT, exact derivatives).

    ``expand`` expands the MX graph into SX before solving (faster evaluation); ``ipopt`` is a
    dict of IPOPT options passed through under casadi's ``ipopt.`` prefix, each overriding
    :func:`ipopt_defaults` (the one exception: ``print_time``, casadi's own timing printout,
    default False, goes to casadi since IPOPT has no such option); ``x_lb`` / ``x_ub`` are
    optional state bounds: a scalar, one value per state, or one row per step (N+1, n_x),
    applied at every k = 0 .. N. Unknown keywords raise TypeError (Python's, naming them);
    options casadi or IPOPT reject raise :class:`~hocp.errors.SolverError` here.
    """

    def __init__(self, problem: Problem, *, expand: bool = True,
                 ipopt: Mapping[str, Any] | None = None, x_lb=None, x_ub=None):
        if not isinstance(problem, Problem):
            raise TypeError(f"OptimalControl: expected a hocp Problem, "
                            f"got {type(problem).__name__}")
        self.problem, self.expand = problem, bool(expand)
        N, n_x = problem.steps, problem.plant.n_x
        self.x_lb = _state_bounds(x_lb, -np.inf, N, n_x, "x_lb")
        self.x_ub = _state_bounds(x_ub, np.inf, N, n_x, "x_ub")
        bad = np.argwhere(self.x_lb > self.x_ub)
        if bad.size:
            k, i = (int(v) for v in bad[0])
            raise DimensionError(f"state bounds: x_lb > x_ub for state "
                                 f"{problem.plant.sym.states[i]!r} at step {k} "
                                 f"({self.x_lb[k, i]} > {self.x_ub[k, i]})")
        self.options = _solver_options(self.expand, ipopt, ipopt_defaults(problem))
        nlp = self._transcribe()
        try:
            self.solver = ca.nlpsol("hocp_optimal", "ipopt", nlp, self.options)
        except RuntimeError as exc:
            raise SolverError(f"OptimalControl: casadi rejected the NLP or its options "
                              f"(check the ipopt= dict): {exc}") from None
        self._bounds = self._bound_vectors()

    def bind(self, problem: Problem) -> "OptimalControl":
        """The same NLP for another problem of the same plant, task, cost and horizon (another
        target: its parameter values and x0 are NLP parameters): the IPOPT solver is shared,
        nothing is rebuilt (build once, solve many)."""
        from ..lowlevel.controller import _check_same_structure
        _check_same_structure(self.problem, problem, "OptimalControl.bind")
        other = copy.copy(self)
        other.problem = problem
        other._bounds = other._bound_vectors()
        return other

    def _transcribe(self) -> dict:
        """The multiple-shooting NLP: w = [vec(X); vec(U)], parameters [p; x0; r_scale]
        (r_scale weights the control cost: 1 is the problem's own, larger values are the
        stages of a continuation on R, :func:`hocp.optimal.search.search_optimum`)."""
        pr = self.problem
        sym, N, dt = pr.plant.sym, pr.steps, pr.dt
        n_x, n_u, n_p = sym.n_x, sym.n_u, sym.p.numel()
        X = ca.MX.sym("X", n_x, N + 1)
        U = ca.MX.sym("U", n_u, N)
        par = ca.MX.sym("par", n_p + n_x + 1)
        p, x0, r_scale = par[:n_p], par[n_p:n_p + n_x], par[n_p + n_x]
        P = ca.repmat(p, 1, N)
        x, u, t, s = sym.x, sym.u, sym.t, ca.SX.sym("r_scale")
        running = dt * pr.cost.q_expr + s * dt * 0.5 * ca.bilin(pr.cost.R_expr, u, u)
        L = ca.Function("l_dt", [t, x, u, sym.p, s], [running]).map(N)
        T = ca.DM(pr.times[:-1].reshape(1, -1))
        J = ca.sum2(L(T, X[:, :-1], U, P, r_scale)) + pr.cost.terminal(X[:, N], p)
        defects = X[:, 1:] - pr.F.map(N)(X[:, :-1], U, P)
        g = ca.vertcat(X[:, 0] - x0, ca.vec(defects))
        return {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "p": par, "f": J, "g": g}

    def _bound_vectors(self) -> dict:
        pr = self.problem
        N = pr.steps
        lbu = np.tile(pr.plant.u_lb, N)
        ubu = np.tile(pr.plant.u_ub, N)
        n_g = pr.plant.n_x * (N + 1)
        return {"lbx": np.concatenate([self.x_lb.reshape(-1), lbu]),
                "ubx": np.concatenate([self.x_ub.reshape(-1), ubu]),
                "lbg": np.zeros(n_g), "ubg": np.zeros(n_g),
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
        w0 = np.concatenate([xs.reshape(-1), us.reshape(-1)])
        t0 = time.perf_counter()
        self._inf_du = None
        bounds = dict(self._bounds)
        bounds["p"] = np.concatenate([bounds["p"][:-1], [float(r_scale)]])
        try:
            with _interrupt.guard():    # Ctrl-C during IPOPT is raised, not reported as a failure
                sol = self.solver(x0=w0, **bounds)
            stats = self.solver.stats()
            inf_du = (stats.get("iterations") or {}).get("inf_du") or []
            self._inf_du = float(inf_du[-1]) if len(inf_du) else None
            message = str(stats.get("return_status", "unknown"))
            w = np.array(sol["x"], float).reshape(-1)
            f, g = float(sol["f"]), np.array(sol["g"], float).reshape(-1)
        except RuntimeError as exc:  # casadi errors during the solve become status "error"
            stats, message = {}, f"casadi: {exc}"
            w, f, g = np.full(w0.shape, np.nan), np.nan, np.full(self._bounds["lbg"].shape, np.nan)
        elapsed = time.perf_counter() - t0
        return self._result(w, f, g, message, int(stats.get("iter_count", 0)), elapsed)

    def _result(self, w, f, g, message, iterations, elapsed) -> OptimalResult:
        pr = self.problem
        N, n_x, n_u = pr.steps, pr.plant.n_x, pr.plant.n_u
        status = IPOPT_STATUS.get(message, "error")
        x = w[:n_x * (N + 1)].reshape(N + 1, n_x)
        u = w[n_x * (N + 1):].reshape(N, n_u)
        cost = (pr.evaluate_cost(x, u) if np.isfinite(w).all()
                else CostBreakdown(np.nan, np.nan, np.nan))
        if not (np.isfinite(f) and np.isfinite(g).all() and np.isfinite(cost.total)):
            status, message = "error", f"{message} (non-finite solution)"
        b = self._bounds
        viol = np.concatenate([np.abs(g), np.maximum(b["lbx"] - w, 0),
                               np.maximum(w - b["ubx"], 0)])
        if status == "error" and message in INACCURATE_FEASIBLE:
            status, message = classify_ipopt(message, w, viol, getattr(self, "_inf_du", None))
        return OptimalResult(status=status, message=message, iterations=iterations,
                             solve_time_s=elapsed, t=pr.times, x=x, u=u, cost=cost,
                             state_names=pr.plant.sym.states,
                             control_names=pr.plant.sym.controls,
                             objective=float(f), constraint_violation=float(np.max(viol)))

    def __repr__(self) -> str:
        bounded = bool(np.isfinite(self.x_lb).any() or np.isfinite(self.x_ub).any())
        return (f"OptimalControl({self.problem.name!r}, steps={self.problem.steps}, "
                f"expand={self.expand}, state_bounds={bounded})")


def classify_ipopt(message: str, w: np.ndarray, viol: np.ndarray, inf_du: float | None = None) -> tuple[str, str]:
    """(status, message) of an IPOPT stop in :data:`INACCURATE_FEASIBLE`: ``optimal_inaccurate``
    at a finite, feasible point (module docstring), else ``error``; the message says which."""
    v = float(np.max(viol)) if np.size(viol) else 0.0
    tol = FEASIBLE_TOL * (1.0 + (float(np.max(np.abs(w))) if np.size(w) else 0.0))
    du = "" if inf_du is None else f", last dual infeasibility {inf_du:.3g}"
    if np.isfinite(w).all() and np.isfinite(v) and v <= tol:
        return "optimal_inaccurate", (f"{message}: IPOPT stopped short of its tolerance at a feasible point "
                                      f"(max constraint violation {v:.3g}{du}); kept as optimal_inaccurate")
    return "error", f"{message} at an infeasible point (max constraint violation {v:.3g}{du})"


def solve_optimal(problem: Problem, *, init=None, expand: bool = True,
                  ipopt: Mapping[str, Any] | None = None, x_lb=None, x_ub=None) -> OptimalResult:
    """One-shot: ``OptimalControl(problem, ...).solve(init)``."""
    return OptimalControl(problem, expand=expand, ipopt=ipopt, x_lb=x_lb, x_ub=x_ub).solve(init)
