"""The low-level controller u(v, x) of Section 3.1, in the paper's four forms.

At each step the controller evaluates, in one CasADi call, the constraint of eq. 7

    X u = c,   X = H B (or H B~),   c = f(y) + G(y) v - H a (or - H a~)

(implicit method, eq. 37: c = G(y) v), the weight W = R(x) and the potential term
d = B^T grad g(x) (eq. 12; B~ in the predictive form), then solves

- ``explicit``   u = X_W^dagger c                                   (eq. 11, 37)
- ``potential``  [X; N^T W] u = [c; -N^T d], one linear solve       (eq. 13-14)
- ``penalty``    min l1 |c - X u|^2 + l2 c(u) + 1/2 u^T W u + d^T u (eq. 15)
- ``qp``         min 1/2 u^T W u + d^T u  s.t. X u = c, lb <= u <= ub (eq. 7), Clarabel.

Documented fallback: when X is rank deficient (explicit / potential) or the bounded QP is
infeasible or fails, the step returns the penalty-form solution (with the bound penalty
when bounds exist) and says so in ``LowLevelStep.fallback``. No step returns NaN: a
non-finite result raises :class:`~hocp.errors.SolverError` naming the state.

State limits (``state_bounds``, the ``qp`` form): with state bounds x_lb <= x <= x_ub (by
default a model-file plant's joint ranges and velocity limits) the QP also keeps the next
state inside them, l(x) <= E(x) u <= h(x) (:mod:`hocp.lowlevel.limits`: one Euler step for a
velocity, two for a position), solved exactly by :mod:`hocp.lowlevel.active_rows`. The
fallbacks then are, in order: eq. 15 (the task X u = c a penalty) with the limit rows as
hard constraints, ``fallback = "qp <status>; eq. 15, state limits hard"`` (mode 0), when
the task cannot be met within the limits and the control bounds; and, when even that is
infeasible (the limits cannot be kept with the control bounds alone), eq. 15 with the limit
rows penalised too, ``"...; eq. 15, state limits penalised"`` (mode -1). Without state
bounds every step is the same, to the bit, as without this option.
"""
from __future__ import annotations

import copy
import time

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from .._fast import FastFunction
from ..derive import Derivation, activation_states
from ..errors import DimensionError
from ..model import Cost, Problem
from .limits import StateLimits, resolve_state_bounds, state_limits
from .step import LowLevelStep, StepSolver

if TYPE_CHECKING:
    from ..interface import HighLevelModel

__all__ = ["LowLevelController", "LowLevelStep", "FORMS"]

FORMS = ("explicit", "potential", "penalty", "qp")


class LowLevelController:
    """u(v, x) for one task, high-level model and cost; ``step(v, x)`` returns a LowLevelStep.

    Parameters: ``form`` one of FORMS (default ``qp`` when the plant has bounds, else
    ``explicit``); ``predictive`` auto | always | never (Section 3.2, decided once at
    ``x_ref``, by default the problem's x0); ``lambda1``, ``lambda2`` for the penalty form
    (None: 1e8 and 1e8 times the scale ratio tr(W) / tr(X^T X) at each step);
    ``clarabel`` a dict of Clarabel settings passed through; ``recruitment`` the a_min of
    the recruitment potential (below), ``"auto"`` (default) 0.01 on plants with activation
    states and none elsewhere, a number, or None; ``state_bounds`` the state bounds the ``qp``
    form keeps one step ahead (module doc): ``"auto"`` (default) the plant's ``x_lb`` /
    ``x_ub`` when it has them (:class:`~hocp.plants.ModelPlant`; ignored by the other forms),
    ``None`` / ``"none"`` off, or a pair (x_lb, x_ub) of arrays (+-inf: no bound; ``qp`` only).
    ``limits`` holds the rows (None without), ``n_limits`` their number.

    Implied rows (eq. 52): the constraint rows of outputs whose derivative is another output
    (p' = pd for y = [p; pd], eq. 47) are left out when no command enters them (a zero row
    of G, and for an explicit model f_i = y_j). Without prediction such rows vanish
    identically; with the predictive a~, B~ of a higher-order plant (the muscle arm) they
    are implied by the velocity rows to O(dt), and demanding them exactly (H_p B~ u = 0
    with H_pd B~ u = v) made the QP infeasible at every step. ``rows`` lists the kept rows.

    Recruitment potential (eq. 12): on plants with first-order activation states
    a_j' = (u_j - a_j) / tau_j (:func:`hocp.derive.activation_states`, Section 5.2), the
    low level adds g(x) = -sum_j a_min^2 tau_j W_jj log a_j to the task's potential. Its term
    d_j = -a_min^2 W_jj / a_j holds an unused muscle near a_min in the null space of the
    constraint, where its slope dT/da (and so its column of H B~) stays nonzero: without
    it a muscle that decays to zero can no longer be recruited gradually, and the high
    level's optimiser learns one-step "kicks" (u = 1 for one step) instead. The cost of
    holding a_min = 0.01 is ~0.5% of the Figure 6 optimum's cost.
    """

    def __init__(self, problem: Problem, model: HighLevelModel, *, form: str | None = None,
                 predictive: str = "auto", lambda1: float | None = None,
                 lambda2: float | None = None, clarabel: dict | None = None, x_ref=None,
                 recruitment: float | str | None = "auto", state_bounds="auto", nullspace: bool = False):
        plant, task = problem.plant, problem.task
        if model.task is not task:
            raise DimensionError("high-level model was declared on a different task")
        form = form or ("qp" if plant.bounded else "explicit")
        if nullspace and form == "explicit":
            form = "potential"          # the null-space commands act through d (eq. 13-14)
        if form not in FORMS:
            raise ValueError(f"low-level form: expected one of {FORMS}, got {form!r}")
        bounds = resolve_state_bounds(plant, state_bounds)
        if bounds is not None and form != "qp" and not isinstance(state_bounds, str):
            raise ValueError(f"state_bounds: the state-limit rows are constraints of the bounded QP; "
                             f"form {form!r} cannot keep them (use form='qp')")
        self.problem, self.model, self.form = problem, model, form
        #: the constructor's keyword settings (form resolved): enough, with the problem and the
        #: model, to build the same low level again (saving and reloading a controller)
        self.settings = {"form": form, "predictive": predictive, "lambda1": lambda1,
                         "lambda2": lambda2, "clarabel": dict(clarabel or {}),
                         "x_ref": None if x_ref is None else np.asarray(x_ref, float).tolist(),
                         "recruitment": recruitment, "state_bounds": _settings_bounds(state_bounds, bounds),
                         "nullspace": bool(nullspace)}
        self.lb, self.ub = plant.u_lb, plant.u_ub
        self.p = problem.p
        x_ref = problem.x0 if x_ref is None else np.asarray(x_ref, float)
        self.derivation = Derivation(task, problem.dt, x_ref=x_ref, p_ref=self.p)
        self.rows = self._kept_rows(x_ref)
        self.report = self.derivation.compatibility(x_ref, self.p, predictive, rows=self.rows)
        self.recruitment, self.activations = self._recruitment(recruitment, x_ref)
        self.N0 = self._null_basis(x_ref) if nullspace else np.zeros((plant.n_u, 0))
        if form == "potential" and task.g_expr is None and not self.activations and not nullspace:
            raise DimensionError("low-level form 'potential' needs a task potential g(x)")
        self.terms = self._build_terms(problem.cost, self.report.predictive)
        self._terms_fast = FastFunction(self.terms)
        #: the state-limit rows l(x) <= E(x) u <= h(x) (:mod:`hocp.lowlevel.limits`), or None
        self.limits: StateLimits | None = (state_limits(plant, problem.dt, bounds, x_ref, self.p)
                                           if form == "qp" else None)
        self._limits_fast = FastFunction(self.limits.function) if self.limits is not None else None
        W_inv = (np.linalg.inv(np.array(problem.cost.R(x_ref, self.p), float))
                 if problem.cost.R_constant else None)
        self._solver = StepSolver(form, self.lb, self.ub, len(self.rows), self.limits, W_inv=W_inv,
                                  lambdas=(lambda1, lambda2), clarabel=clarabel)
        if form != "qp" and clarabel:
            raise TypeError("clarabel settings given but the low-level form is not 'qp'")

    def _kept_rows(self, x_ref) -> tuple[int, ...]:
        """Constraint rows kept: all but the implied ones that no command enters (class doc)."""
        model, task = self.model, self.problem.task
        implied = self.derivation.implied_outputs(x_ref, self.p)
        drop = []
        for i, j in implied.items():
            if not model.G_expr[i, :].is_zero():
                continue
            if model.implicit or ca.is_equal(ca.simplify(model.f_expr[i] - task.y[j]), ca.SX(0), 2):
                drop.append(i)
        return tuple(i for i in range(task.n_y) if i not in drop)

    def _null_basis(self, x_ref) -> np.ndarray:
        """N0: an orthonormal basis (n_u, n_w) of the null space of the kept rows of X = H B
        (or H B~) at ``x_ref``: the directions of the null-space commands w."""
        from scipy.linalg import null_space
        d_ = self.derivation
        X = d_.HB_tilde_expr if self.report.predictive else d_.HB_expr
        sym = self.problem.plant.sym
        Xr = np.array(ca.Function("X_ref", [sym.x, sym.p], [X[list(self.rows), :]])(x_ref, self.p), float)
        return null_space(Xr)

    def _recruitment(self, a_min, x_ref) -> tuple[float | None, tuple]:
        if a_min is None or (isinstance(a_min, str) and a_min == "auto") or a_min == 0:
            acts = tuple(activation_states(self.problem.plant, x_ref, self.p))
            if a_min is None or a_min == 0 or not acts or self.form in ("explicit",):
                return None, acts
            return 0.01, acts
        if isinstance(a_min, str) or not 0 < float(a_min) < 1:
            raise ValueError(f"recruitment: expected 'auto', None or an a_min in (0, 1), got {a_min!r}")
        acts = tuple(activation_states(self.problem.plant, x_ref, self.p))
        if not acts:
            raise DimensionError("recruitment: the plant has no first-order activation states "
                                 "(x_j' = (u_i - x_j) / tau with u_i >= 0)")
        return float(a_min), acts

    def _potential(self) -> ca.SX | None:
        """The task's g(x) plus the recruitment potential (class docstring)."""
        task, sym = self.problem.task, self.problem.plant.sym
        g = task.g_expr
        if self.recruitment is not None:
            R = np.array(self.problem.cost.R(self.problem.x0, self.p), float)
            a2 = self.recruitment ** 2
            rec = -sum(a2 * tau * R[i, i] * ca.log(ca.fmax(sym.x[j], 1e-300)) for j, i, tau in self.activations)
            g = rec if g is None else g + rec
        return g

    def _build_terms(self, cost: Cost, predictive: bool) -> ca.Function:
        """One Function (x, v, p) -> (X, c, W, d, y, Ha): everything a step needs (X and c
        on the kept rows)."""
        d_, task, model = self.derivation, self.problem.task, self.model
        sym = task.plant.sym
        x, p = sym.x, sym.p
        n_w = self.N0.shape[1]
        vw = ca.SX.sym("v", model.n_v + n_w)
        v, w = vw[:model.n_v], vw[model.n_v:]
        X = d_.HB_tilde_expr if predictive else d_.HB_expr
        Ha = d_.Ha_tilde_expr if predictive else d_.Ha_expr
        Bn = d_.B_tilde_expr if predictive else task.plant.B_expr
        f, G = model.fG(task.h_expr, p)
        c = ca.mtimes(G, v) if model.implicit else f + ca.mtimes(G, v) - Ha
        g = self._potential()
        d = ca.mtimes(Bn.T, ca.gradient(g, x)) if g is not None else ca.SX.zeros(sym.n_u, 1)
        if n_w:     # null-space commands: d - R N0 w, so that at x_ref u gains N0 w (eq. 13)
            d = d - ca.mtimes(cost.R_expr, ca.mtimes(ca.DM(self.N0), w))
        v = vw
        rows = list(self.rows)
        return ca.Function("lowlevel_terms", [x, v, p], [X[rows, :], c[rows], cost.R_expr, d,
                                                        task.h_expr, Ha],
                           ["x", "v", "p"], ["X", "c", "W", "d", "y", "Ha"])

    def bind(self, problem: Problem) -> "LowLevelController":
        """The same low level for another problem of the same plant, task, cost and horizon
        (another target or parameter value): the CasADi Functions are shared, only the
        parameter vector and the solvers' warm starts are new (build once, solve many)."""
        _check_same_structure(self.problem, problem, "LowLevelController.bind")
        other = copy.copy(self)
        other.problem, other.p = problem, problem.p
        other._solver = self._solver.fresh()
        return other

    @property
    def n_v(self) -> int:
        """Entries of the command: the model's v and, with ``nullspace``, the null-space w."""
        return self.model.n_v + self.N0.shape[1]

    @property
    def n_w(self) -> int:
        """Null-space commands (``nullspace=True``): n_u minus the rank of X at x_ref."""
        return self.N0.shape[1]

    @property
    def n_rows(self) -> int:
        """Rows of the low-level constraint X u = c (the task's outputs less implied rows)."""
        return len(self.rows)

    @property
    def n_limits(self) -> int:
        """Rows of the state limits l <= E u <= h (0 without state bounds)."""
        return 0 if self.limits is None else self.limits.n

    def limit_rows(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """E, l, h of the state-limit rows at x (+-inf on sides without a bound), or None."""
        if self.limits is None:
            return None
        E, lo, hi = self._limits_fast(x, self.p)
        lim = self.limits
        return E, np.where(lim.fin_lo, lo.ravel(), -np.inf), np.where(lim.fin_hi, hi.ravel(), np.inf)

    def evaluate(self, v, x) -> tuple[np.ndarray, ...]:
        """X, c, W, d, y, Ha at (v, x) as numpy arrays."""
        X, c, W, d, y, Ha = self._terms_fast(x, v, self.p)
        return X, c.ravel(), W, d.ravel(), y.ravel(), Ha.ravel()

    def step(self, v, x) -> LowLevelStep:
        t0 = time.perf_counter()
        v = np.atleast_1d(np.asarray(v, float))
        if v.shape != (self.n_v,):
            raise DimensionError(f"low-level step: v must have {self.n_v} entries, got shape {v.shape}")
        X, c, W, d, _, _ = self.evaluate(v, x)
        if self.limits is not None:
            return self.solve(X, c, W, d, t0, limits=self.limit_rows(x))
        return self.solve(X, c, W, d, t0)

    def commands_reproducing(self, U) -> np.ndarray:
        """v_k = G_r^+ X(x_k) U_k along this low level's own rollout from x0: the commands whose
        kept constraint rows the controls U (N, n_u; the last row repeated past its end) satisfy,
        a start for the high level from another controller's controls. Needs a constant G."""
        from .. import _interrupt
        try:
            G = np.array(ca.DM(ca.evalf(self.model.G_expr)), float)[list(self.rows)]
        except RuntimeError:
            raise DimensionError("commands_reproducing: the high-level model's G depends on the state or "
                                 "parameters; only a constant G has one pseudo-inverse") from None
        problem = self.problem
        F, x, Gp, U = FastFunction(problem.F), problem.x0.copy(), np.linalg.pinv(G), np.asarray(U, float)
        vs = np.zeros((problem.steps, self.n_v))
        for k in range(problem.steps):
            _interrupt.check()
            X = self.evaluate(np.zeros(self.n_v), x)[0]
            vs[k] = Gp @ (X @ U[min(k, len(U) - 1)])
            x = F(x, self.step(vs[k], x).u, problem.p)[0].ravel()
        return vs

    def solve(self, X, c, W, d, t0: float | None = None, *, limits=None) -> LowLevelStep:
        """Solve the low-level problem for given data (used by ``step`` and by tests);
        ``limits`` the state-limit rows (E, l, h) at the step's state (:meth:`limit_rows`),
        required when the controller has them (:class:`hocp.lowlevel.step.StepSolver`)."""
        return self._solver.solve(X, c, W, d, t0, limits=limits)

    @property
    def _qp(self):
        return self._solver.qp

    def __repr__(self) -> str:
        return (f"LowLevelController(form={self.form!r}, predictive={self.report.predictive}, "
                f"implicit={self.model.implicit}, n_v={self.n_v}, rows={list(self.rows)})")


def _settings_bounds(given, bounds):
    """``state_bounds`` as the settings keep it (JSON: +-inf as None)."""
    if given is None or isinstance(given, (str, bool)) or bounds is None:
        return given if isinstance(given, (str, bool)) or given is None else None
    return [[None if not np.isfinite(v) else float(v) for v in b] for b in bounds]


def _check_same_structure(a: Problem, b: Problem, what: str) -> None:
    """``b`` differs from ``a`` at most in its parameter values and x0."""
    same = (a.plant is b.plant and a.task is b.task and a.cost is b.cost and a.dt == b.dt
            and a.steps == b.steps and a.integrator == b.integrator)
    if not same:
        raise DimensionError(f"{what}: the problem must share the plant, task, cost, dt, steps and "
                             "integrator (only parameter values and x0 may differ)")
