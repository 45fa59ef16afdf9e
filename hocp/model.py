"""Declaring a problem: control-affine plant, task map, costs, horizon (paper Section 3.1).

The user declares, with CasADi SX symbols,

    x' = a(x) + B(x) u            (eq. 1)
    y  = h(x)                      (eq. 3)
    l(t, x, u) = q(t, x) + 1/2 u^T R(x) u        (eq. 2, 8)

Every dimension is checked once, at construction; the objects are then frozen and hold
cached ``casadi.Function`` objects of ``(x, p)`` where ``p`` is the parameter vector.

Cost convention (documented in docs/outputs.md): the total cost of a trajectory is

    J = phi(x_N) + dt * sum_{k=0}^{N-1} [ q(t_k, x_k) + 1/2 u_k^T R(x_k) u_k ],  t_k = k dt.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from .errors import DimensionError, HocpError, ModelError

__all__ = [
    "Symbols", "symbols", "Plant", "Task", "Cost", "Problem", "CostBreakdown",
    "discretize", "INTEGRATORS", "DEFAULT_INTEGRATOR",
]

INTEGRATORS = ("euler", "rk4")
#: Euler, as in the paper's eq. 16, so hocp's numbers are the paper's discrete-time model.
DEFAULT_INTEGRATOR = "euler"


def _names(kind: str, names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(str(n) for n in names)
    if not names and kind != "params":
        raise DimensionError(f"{kind}: at least one name is required")
    seen = set()
    for n in names:
        if not n.isidentifier():
            raise DimensionError(f"{kind}: {n!r} is not a valid identifier")
        if n in seen:
            raise DimensionError(f"{kind}: name {n!r} declared twice")
        seen.add(n)
    return names


@dataclass(frozen=True)
class Symbols:
    """Named CasADi symbols of one plant: states x, controls u, scalar parameters p, time t."""

    states: tuple[str, ...]
    controls: tuple[str, ...]
    params: tuple[str, ...]
    defaults: tuple[float, ...]
    x: ca.SX = field(repr=False)
    u: ca.SX = field(repr=False)
    p: ca.SX = field(repr=False)
    t: ca.SX = field(repr=False)

    @property
    def n_x(self) -> int:
        return len(self.states)

    @property
    def n_u(self) -> int:
        return len(self.controls)

    def __getitem__(self, name: str) -> ca.SX:
        for names, vec in ((self.states, self.x), (self.controls, self.u), (self.params, self.p)):
            if name in names:
                return vec[names.index(name)]
        if name == "t":
            return self.t
        raise KeyError(f"unknown symbol {name!r}; declared: {', '.join(self.all_names())}")

    def all_names(self) -> tuple[str, ...]:
        return self.states + self.controls + self.params + ("t",)

    def param_vector(self, overrides: Mapping[str, float] | None = None) -> np.ndarray:
        """Numeric parameter vector: the defaults with ``overrides`` applied (names checked)."""
        values = dict(zip(self.params, self.defaults))
        for k, v in (overrides or {}).items():
            if k not in values:
                raise KeyError(f"unknown parameter {k!r}; declared: {', '.join(self.params) or '(none)'}")
            values[k] = float(v)
        return np.array([values[k] for k in self.params], dtype=float)


def symbols(states: Sequence[str], controls: Sequence[str],
            params: Mapping[str, float] | None = None) -> Symbols:
    """Create the named symbols of a plant. ``params`` maps parameter names to defaults."""
    states = _names("states", states)
    controls = _names("controls", controls)
    params = dict(params or {})
    pnames = _names("params", list(params))
    clash = (set(states) & set(controls)) | ((set(states) | set(controls)) & set(pnames))
    if clash or "t" in set(states) | set(controls) | set(pnames):
        raise DimensionError(f"names used twice (or 't' reserved): {sorted(clash | {'t'} & (set(states) | set(controls) | set(pnames)))}")
    x = ca.vertcat(*[ca.SX.sym(n) for n in states])
    u = ca.vertcat(*[ca.SX.sym(n) for n in controls])
    p = ca.vertcat(*[ca.SX.sym(n) for n in pnames]) if pnames else ca.SX(0, 1)
    defaults = tuple(float(params[n]) for n in pnames)
    return Symbols(states, controls, pnames, defaults, x, u, p, ca.SX.sym("t"))


def _as_sx(obj, what: str) -> ca.SX:
    try:
        return ca.SX(obj) if not isinstance(obj, ca.SX) else obj
    except Exception as exc:  # pragma: no cover - casadi's own message is kept
        raise DimensionError(f"{what}: cannot be converted to a CasADi expression ({exc})") from None


def _check_shape(expr: ca.SX, shape: tuple[int, int], what: str) -> ca.SX:
    if expr.shape == (shape[1], shape[0]) and 1 in shape:
        expr = expr.T
    if expr.shape != shape:
        raise DimensionError(f"{what}: expected shape {shape}, got {expr.shape}")
    return expr


def _check_free(expr: ca.SX, allowed: Sequence[ca.SX], what: str) -> None:
    allowed_names = {s.name() for v in allowed for s in ca.symvar(v)} if allowed else set()
    extra = [s.name() for s in ca.symvar(expr) if s.name() not in allowed_names]
    if extra:
        raise DimensionError(f"{what}: depends on symbols not allowed here: {', '.join(extra)}")


def _bounds(vals, n: int, default: float, what: str) -> np.ndarray:
    if vals is None:
        return np.full(n, default)
    arr = np.asarray(vals, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, arr.item())
    if arr.size != n:
        raise DimensionError(f"{what}: expected {n} entries, got {arr.size}")
    if np.isnan(arr).any():
        raise DimensionError(f"{what}: NaN in bounds")
    return arr


class Plant:
    """Control-affine plant x' = a(x) + B(x) u (eq. 1) with optional box bounds on u."""

    def __init__(self, sym: Symbols, a, B, *, u_lb=None, u_ub=None, name: str = "plant",
                 signals: Mapping[str, ca.SX] | None = None):
        self.sym = sym
        self.name = name
        #: named expressions in (x, p) a plant offers to tasks and costs (e.g. hand position)
        self.signals = {}
        for key, expr in (signals or {}).items():
            e = _as_sx(expr, f"signal {key}")
            _check_free(e, [sym.x, sym.p], f"plant signal {key!r}")
            if key in sym.all_names():
                raise DimensionError(f"plant signal {key!r}: the name is already a symbol")
            self.signals[key] = e
        a = _check_shape(_as_sx(a, "a"), (sym.n_x, 1), "plant a(x)")
        B = _check_shape(_as_sx(B, "B"), (sym.n_x, sym.n_u), "plant B(x)")
        _check_free(a, [sym.x, sym.p], "plant a(x)")
        _check_free(B, [sym.x, sym.p], "plant B(x)")
        self.a_expr, self.B_expr = a, B
        self.u_lb = _bounds(u_lb, sym.n_u, -np.inf, "plant u_lb")
        self.u_ub = _bounds(u_ub, sym.n_u, np.inf, "plant u_ub")
        bad = np.nonzero(self.u_lb > self.u_ub)[0]
        if bad.size:
            i = int(bad[0])
            raise DimensionError(f"plant bounds: u_lb > u_ub for control {sym.controls[i]!r} "
                                 f"({self.u_lb[i]} > {self.u_ub[i]})")
        x, u, p = sym.x, sym.u, sym.p
        self.a = ca.Function("a", [x, p], [a], ["x", "p"], ["a"])
        self.B = ca.Function("B", [x, p], [B], ["x", "p"], ["B"])
        self.f = ca.Function("f", [x, u, p], [a + ca.mtimes(B, u)], ["x", "u", "p"], ["xdot"])

    @property
    def n_x(self) -> int:
        return self.sym.n_x

    @property
    def n_u(self) -> int:
        return self.sym.n_u

    @property
    def bounded(self) -> bool:
        return bool(np.isfinite(self.u_lb).any() or np.isfinite(self.u_ub).any())

    def __repr__(self) -> str:
        return f"Plant({self.name!r}, n_x={self.n_x}, n_u={self.n_u}, bounded={self.bounded})"


class Task:
    """Task map y = h(x) (eq. 3), optional potential g(x) for the null space (eq. 12)."""

    def __init__(self, plant: Plant, h, *, outputs: Sequence[str] | None = None, g=None,
                 name: str = "task"):
        sym = plant.sym
        h = _as_sx(h, "h")
        if h.numel() == 0:
            raise DimensionError("task h(x): must have at least one output")
        h = ca.vec(h)
        _check_free(h, [sym.x, sym.p], "task h(x)")
        self.plant, self.name, self.h_expr = plant, name, h
        n_y = h.shape[0]
        outputs = tuple(outputs) if outputs is not None else tuple(f"y{i}" for i in range(n_y))
        if len(outputs) != n_y:
            raise DimensionError(f"task outputs: expected {n_y} names, got {len(outputs)}")
        self.outputs = _names("outputs", outputs)
        self.y = ca.vertcat(*[ca.SX.sym(n) for n in self.outputs])
        self.h = ca.Function("h", [sym.x, sym.p], [h], ["x", "p"], ["y"])
        if g is not None:
            g = _check_shape(_as_sx(g, "g"), (1, 1), "task potential g(x)")
            _check_free(g, [sym.x, sym.p], "task potential g(x)")
        self.g_expr = g
        self.grad_g = (ca.Function("grad_g", [sym.x, sym.p], [ca.gradient(g, sym.x)])
                       if g is not None else None)

    @property
    def n_y(self) -> int:
        return len(self.outputs)

    def __repr__(self) -> str:
        return f"Task({self.name!r}, outputs={self.outputs})"


def _control_weight(R, sym: Symbols) -> ca.SX:
    n_u = sym.n_u
    if isinstance(R, (int, float, np.floating, np.integer)):
        return ca.SX(float(R) * np.eye(n_u))
    if isinstance(R, (list, tuple, np.ndarray)):
        arr = np.asarray(R, dtype=float)
        if arr.ndim == 1:
            if arr.size != n_u:
                raise DimensionError(f"cost R: diagonal needs {n_u} entries, got {arr.size}")
            return ca.SX(np.diag(arr))
        if arr.shape != (n_u, n_u):
            raise DimensionError(f"cost R: expected shape ({n_u}, {n_u}), got {arr.shape}")
        return ca.SX(arr)
    Rx = _as_sx(R, "R")
    if Rx.shape == (1, 1):
        return Rx * ca.SX.eye(n_u)
    return _check_shape(Rx, (n_u, n_u), "cost R(x)")


class Cost:
    """Running cost q(t, x) + 1/2 u^T R(x) u and terminal cost phi(x).

    ``q`` may be given on the plant state (``q``: expression in t, x, p) or on the task
    output (``q_y``: expression in t, y, p with ``task.y`` symbols; eq. 4). ``R`` is a scalar,
    a diagonal list, a full matrix, or an SX expression in x.
    """

    def __init__(self, sym: Symbols, *, q=None, q_y=None, task: Task | None = None, R=1.0,
                 terminal=None, terminal_y=None):
        if (q_y is not None or terminal_y is not None) and task is None:
            raise DimensionError("cost q_y / terminal_y: need the task whose outputs they use")
        self.sym, self.task = sym, task
        x, p, t = sym.x, sym.p, sym.t
        zero = ca.SX(0)

        def on_x(expr_x, expr_y, what, time_ok):
            if expr_x is not None and expr_y is not None:
                raise DimensionError(f"cost {what}: give it on x or on y, not both")
            if expr_y is not None:
                e = _check_shape(_as_sx(expr_y, what), (1, 1), f"cost {what}")
                _check_free(e, [task.y, p] + ([t] if time_ok else []), f"cost {what}")
                return e, ca.substitute(e, task.y, task.h_expr)
            e = zero if expr_x is None else _check_shape(_as_sx(expr_x, what), (1, 1), f"cost {what}")
            _check_free(e, [x, p] + ([t] if time_ok else []), f"cost {what}")
            return None, e

        self.q_y_expr, self.q_expr = on_x(q, q_y, "q", True)
        self.terminal_y_expr, self.terminal_expr = on_x(terminal, terminal_y, "terminal", False)
        self.R_expr = _control_weight(R, sym)
        _check_free(self.R_expr, [x, p], "cost R(x)")
        self.q = ca.Function("q", [t, x, p], [self.q_expr], ["t", "x", "p"], ["q"])
        self.R = ca.Function("R", [x, p], [self.R_expr], ["x", "p"], ["R"])
        self.terminal = ca.Function("phi", [x, p], [self.terminal_expr], ["x", "p"], ["phi"])
        self.R_constant = not ca.depends_on(self.R_expr, x)

    def check_R(self, x: np.ndarray, p: np.ndarray) -> np.ndarray:
        """R at a state; raises if it is not symmetric positive definite."""
        Rn = np.array(self.R(x, p), dtype=float)
        if not np.allclose(Rn, Rn.T, atol=1e-12 * max(1.0, np.abs(Rn).max())):
            raise DimensionError("cost R: not symmetric")
        ev = np.linalg.eigvalsh(Rn)
        if ev.min() <= 0:
            raise DimensionError(f"cost R: not positive definite (smallest eigenvalue {ev.min():.3g})")
        return Rn


@dataclass(frozen=True)
class CostBreakdown:
    """Total cost and its parts (see the module docstring for the convention)."""

    state: float
    control: float
    terminal: float

    @property
    def total(self) -> float:
        return self.state + self.control + self.terminal

    def as_dict(self) -> dict:
        return {"cost_total": self.total, "cost_state": self.state,
                "cost_control": self.control, "cost_terminal": self.terminal}


def discretize(plant: Plant, dt: float, method: str = DEFAULT_INTEGRATOR) -> ca.Function:
    """One step x_{k+1} = F(x_k, u_k, p) with zero-order-hold u: Euler (eq. 16) or RK4."""
    if method not in INTEGRATORS:
        raise ValueError(f"integrator: expected one of {INTEGRATORS}, got {method!r}")
    if not dt > 0:
        raise ValueError(f"dt: must be > 0, got {dt}")
    sym = plant.sym
    x, u, p = sym.x, sym.u, sym.p
    f = lambda xx: plant.f(xx, u, p)  # noqa: E731
    if method == "euler":
        xn = x + dt * f(x)
    else:
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        xn = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(f"F_{method}", [x, u, p], [xn], ["x", "u", "p"], ["x_next"])


@lru_cache(maxsize=64)
def _finite_check_function(plant: Plant, task: Task, cost: Cost) -> tuple[tuple[str, ...], ca.Function]:
    """(part names, Function (t, x, p) -> the parts) for Problem's finiteness check, built once
    per plant, task and cost (a Problem per target or parameter value reuses it)."""
    sym = plant.sym
    parts = {"plant a": plant.a_expr, "plant B": plant.B_expr,
             "plant A = da/dx": ca.jacobian(plant.a_expr, sym.x),
             "task h": task.h_expr, "task H = dh/dx": ca.jacobian(task.h_expr, sym.x),
             "cost q": cost.q_expr, "cost terminal": cost.terminal_expr, "cost R": cost.R_expr}
    f = ca.Function("finite_at_x0", [sym.t, sym.x, sym.p], [ca.densify(e) for e in parts.values()])
    return tuple(parts), f


class Problem:
    """Plant + task + cost + horizon + initial state + parameter values: one study."""

    def __init__(self, plant: Plant, task: Task, cost: Cost, *, dt: float, steps: int, x0,
                 params: Mapping[str, float] | None = None, integrator: str = DEFAULT_INTEGRATOR,
                 name: str = "problem"):
        if task.plant is not plant:
            raise HocpError("task was declared on a different plant")
        if not (isinstance(steps, (int, np.integer)) and steps >= 1):
            raise DimensionError(f"steps: must be an integer >= 1, got {steps!r}")
        if not (np.isfinite(dt) and dt > 0):
            raise DimensionError(f"dt: must be > 0, got {dt!r}")
        self.plant, self.task, self.cost, self.name = plant, task, cost, name
        self.dt, self.steps, self.integrator = float(dt), int(steps), integrator
        self.x0 = _bounds(x0, plant.n_x, np.nan, "x0")
        if not np.isfinite(self.x0).all():
            raise DimensionError("x0: must be finite")
        self.params = dict(params or {})
        self.p = plant.sym.param_vector(self.params)
        self.F = discretize(plant, self.dt, integrator)
        self._check_finite()
        cost.check_R(self.x0, self.p)
        self._cost_fns = self._build_cost_functions()

    def _check_finite(self) -> None:
        """a, B, A, h, H, q and the terminal cost are finite at x0: a zero mass or length (or
        sqrt(p) at p = 0) would otherwise surface later as a NaN deep inside a solver."""
        sym = self.plant.sym
        parts, f = _finite_check_function(self.plant, self.task, self.cost)
        with np.errstate(all="ignore"):
            values = f(0.0, self.x0, self.p)
        for part, v in zip(parts, values):
            bad = ~np.isfinite(np.array(v, float))
            if bad.any():
                where = tuple(int(i) for i in np.argwhere(bad)[0])
                given = ", ".join(f"{n} = {val:g}" for n, val in zip(sym.params, self.p))
                raise ModelError(part, f"not finite at x0 = {self.x0.tolist()} (entry {where}) with "
                                       f"parameters {given or 'none'}; check the parameter values "
                                       "(a zero mass or length?) and x0")

    def _build_cost_functions(self):
        sym, c = self.plant.sym, self.cost
        x, u, p, t = sym.x, sym.u, sym.p, sym.t
        run_u = 0.5 * ca.bilin(c.R_expr, u, u)
        N = self.steps
        return (ca.Function("q_dt", [t, x, p], [self.dt * c.q_expr]).map(N),
                ca.Function("r_dt", [x, u, p], [self.dt * run_u]).map(N))

    @property
    def times(self) -> np.ndarray:
        return self.dt * np.arange(self.steps + 1)

    def with_params(self, **overrides: float) -> "Problem":
        """The same problem with some parameter values changed (e.g. the target)."""
        params = {**self.params, **overrides}
        return Problem(self.plant, self.task, self.cost, dt=self.dt, steps=self.steps,
                       x0=self.x0, params=params, integrator=self.integrator, name=self.name)

    def evaluate_cost(self, x_traj: np.ndarray, u_traj: np.ndarray) -> CostBreakdown:
        """Cost of one trajectory: x_traj (N+1, n_x), u_traj (N, n_u)."""
        x_traj = np.asarray(x_traj, float)
        u_traj = np.asarray(u_traj, float)
        N = self.steps
        if x_traj.shape != (N + 1, self.plant.n_x) or u_traj.shape != (N, self.plant.n_u):
            raise DimensionError(f"evaluate_cost: expected x {(N + 1, self.plant.n_x)} and u "
                                 f"{(N, self.plant.n_u)}, got {x_traj.shape} and {u_traj.shape}")
        qm, rm = self._cost_fns
        P = np.repeat(self.p.reshape(-1, 1), N, axis=1)
        state = float(np.array(qm(self.times[:-1].reshape(1, -1), x_traj[:-1].T, P)).sum())
        control = float(np.array(rm(x_traj[:-1].T, u_traj.T, P)).sum())
        term = float(self.cost.terminal(x_traj[-1], self.p))
        return CostBreakdown(state, control, term)

    def __repr__(self) -> str:
        return (f"Problem({self.name!r}, plant={self.plant.name!r}, n_x={self.plant.n_x}, "
                f"n_u={self.plant.n_u}, n_y={self.task.n_y}, steps={self.steps}, dt={self.dt}, "
                f"integrator={self.integrator!r})")
