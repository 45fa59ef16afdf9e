"""Fitted high-level models (Section 3.3, eq. 32-34 and 58) and the check of eq. 35-36.

From observation pairs (x, u) of some existing controller, the learning targets are the
right-hand sides of eq. 32-34:

    y'  = H(x) (a(x) + B(x) u)        ~  F y + f0 + G v~        (eq. 32 + 33 jointly, eq. 58)
    r   = 1/2 u^T R(x) u  (or given)  ~  1/2 v~^T R_v v~        (eq. 34)

or, with ``method="separate"``, eq. 32 and 33 one by one: H a ~ F y + f0 and H B u ~ G v~.

with v~(u, x) the user's meaning of the high-level control (a CasADi expression or Function
of (u, x, p): end-effector force (J J^T)^-1 J tau, acceleration H B u, ...). ``rows`` selects
the rows of y' that are fitted; the others are kept from a linear ``base`` model. For
y = [p; pd] of a second-order plant this is eq. 58: the kinematic rows p' = pd are kept from
:meth:`HighLevelModel.point_mass` and the acceleration rows pdd = F [p; pd] + f0 + G v~ are
fitted. All fits are ordinary least squares on standardised features; the fraction of
variance explained, 1 - SS_res / SS_tot, is reported per output and for the cost model (the
paper reports 87% for pdd and 95% for r in Section 5.1).

Cost convention: R_v is a Hessian, r~ = 1/2 v~^T R_v v~ (hocp's r = 1/2 u^T R u), so it can
be passed as ``R_v`` to :func:`~hocp.highlevel.lq.design_reduced_lq`; the paper's R of eq. 58
is R_v / 2.

:func:`iterate_fit` is the iterative design of Section 3.4: fit, redesign the two-level
controller, collect data with it, refit. :func:`passive_compatibility` checks condition 35
(36 for linear h) on sampled states.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np

from .. import _interrupt
from ..errors import DimensionError, HocpError
from ..model import Problem, _check_free
from ..simulate import Rollouts
from ..interface import HighLevelModel

__all__ = ["FitReport", "FitHistory", "fit_highlevel", "fit_rollouts", "iterate_fit",
           "passive_compatibility", "variance_explained"]


@dataclass(frozen=True)
class FitReport:
    """Coefficients and quality of one least-squares fit of eq. 32-34 / 58."""

    F: np.ndarray                  # (n_y, n_y)
    f0: np.ndarray                 # (n_y,)
    G: np.ndarray                  # (n_y, n_v)
    R_v: np.ndarray                # (n_v, n_v): r~ = 1/2 v^T R_v v
    variance_explained: np.ndarray  # (n_y,) per output of y' (kept rows: of the base model)
    variance_explained_cost: float
    variance_explained_pooled: float  # over the fitted rows together (the paper's 87%)
    fitted: np.ndarray             # (n_y,) bool: row fitted (False: kept from the base)
    output_names: tuple[str, ...]
    samples: int
    rank: int                      # rank of the dynamics regression's feature matrix
    n_features: int
    R_v_projected: bool            # the fitted R_v was not positive definite and was projected

    @property
    def identifiable(self) -> bool:
        return self.rank == self.n_features

    def as_dict(self) -> dict:
        """Plain-Python summary (JSON-ready)."""
        return {"variance_explained": {n: float(v) for n, v in
                                       zip(self.output_names, self.variance_explained)},
                "variance_explained_cost": float(self.variance_explained_cost),
                "variance_explained_pooled": float(self.variance_explained_pooled),
                "fitted_outputs": [n for n, f in zip(self.output_names, self.fitted) if f],
                "samples": int(self.samples), "identifiable": self.identifiable,
                "R_v_projected": self.R_v_projected,
                "F": self.F.tolist(), "f0": self.f0.tolist(), "G": self.G.tolist(),
                "R_v": self.R_v.tolist()}


def variance_explained(target: np.ndarray, prediction: np.ndarray) -> np.ndarray:
    """1 - SS_res / SS_tot per column; a constant target predicted exactly counts as 1."""
    target = np.atleast_2d(np.asarray(target, float).T).T
    prediction = np.atleast_2d(np.asarray(prediction, float).T).T
    ss_res = ((target - prediction) ** 2).sum(axis=0)
    ss_tot = ((target - target.mean(axis=0)) ** 2).sum(axis=0)
    scale = (target ** 2).sum(axis=0) + 1e-300
    out = np.empty(target.shape[1])
    for j in range(target.shape[1]):
        if ss_tot[j] > 1e-24 * scale[j]:
            out[j] = 1.0 - ss_res[j] / ss_tot[j]
        else:
            out[j] = 1.0 if ss_res[j] <= 1e-20 * scale[j] else 0.0
    return out


def _pooled(target: np.ndarray, prediction: np.ndarray) -> float:
    """1 - sum SS_res / sum SS_tot over columns (one number for a vector target)."""
    ss_tot = float(((target - target.mean(axis=0)) ** 2).sum())
    ss_res = float(((target - prediction) ** 2).sum())
    return 1.0 - ss_res / ss_tot if ss_tot > 1e-24 * float((target ** 2).sum() + 1e-300) else (
        1.0 if ss_res <= 1e-20 * float((target ** 2).sum() + 1e-300) else 0.0)


def _pairs(x, u, n_x: int, n_u: int) -> tuple[np.ndarray, np.ndarray]:
    """Flatten (R, N+1 or N, n_x) / (R, N, n_u) or (n, n_x) / (n, n_u) to matching rows."""
    x, u = np.asarray(x, float), np.asarray(u, float)
    if x.ndim == 2 and u.ndim == 2 and x.shape[0] == u.shape[0] + 1:
        x = x[:-1]
    if x.ndim == 3 and u.ndim == 3 and x.shape[1] == u.shape[1] + 1:
        x = x[:, :-1]
    if x.shape[:-1] != u.shape[:-1] or x.shape[-1] != n_x or u.shape[-1] != n_u:
        raise DimensionError(f"fit data: expected x (..., {n_x}) and u (..., {n_u}) with matching "
                             f"leading shapes (x may have one extra time step), got {x.shape} and {u.shape}")
    x, u = x.reshape(-1, n_x), u.reshape(-1, n_u)
    if not (np.isfinite(x).all() and np.isfinite(u).all()):
        raise DimensionError("fit data: non-finite entries in x or u")
    return x, u


def _meaning(problem: Problem, v_tilde) -> ca.Function:
    """v~(u, x, p) as a Function, from an SX expression in the plant's symbols or a Function."""
    sym = problem.plant.sym
    if isinstance(v_tilde, ca.Function):
        if v_tilde.n_in() != 3 or [v_tilde.numel_in(i) for i in range(3)] != [sym.n_u, sym.n_x, sym.p.numel()]:
            raise DimensionError(f"v_tilde Function: expected inputs (u[{sym.n_u}], x[{sym.n_x}], "
                                 f"p[{sym.p.numel()}]), got {v_tilde}")
        expr = v_tilde(sym.u, sym.x, sym.p)
    else:
        try:
            expr = ca.SX(v_tilde)
        except Exception as exc:
            raise DimensionError(f"v_tilde: not a CasADi expression ({exc})") from None
        _check_free(expr, [sym.u, sym.x, sym.p], "v_tilde(u, x)")
    expr = ca.vec(expr)
    if expr.numel() < 1:
        raise DimensionError("v_tilde: must have at least one entry")
    return ca.Function("v_tilde", [sym.u, sym.x, sym.p], [expr])


def _targets(problem: Problem, meaning: ca.Function, x: np.ndarray, u: np.ndarray):
    """y, H a, H B u, v~ and 1/2 u^T R u at every sample (one mapped CasADi call)."""
    sym, task, plant = problem.plant.sym, problem.task, problem.plant
    H = ca.jacobian(task.h_expr, sym.x)
    r = 0.5 * ca.bilin(problem.cost.R_expr, sym.u, sym.u)
    fn = ca.Function("fit_targets", [sym.x, sym.u, sym.p],
                     [task.h_expr, ca.mtimes(H, plant.a_expr), ca.mtimes(ca.mtimes(H, plant.B_expr), sym.u),
                      meaning(sym.u, sym.x, sym.p), r]).map(x.shape[0])
    P = np.repeat(problem.p.reshape(-1, 1), x.shape[0], axis=1)
    return [np.array(o, float).T for o in fn(x.T, u.T, P)]


def _lstsq(Phi: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, int]:
    """Least squares on column-scaled features; (coefficients, rank)."""
    scale = np.sqrt((Phi ** 2).mean(axis=0))
    scale[scale == 0] = 1.0
    coef, _, rank, _ = np.linalg.lstsq(Phi / scale, T, rcond=1e-12)
    return coef / scale[:, None], int(rank)


def _rows_mask(rows, task) -> np.ndarray:
    n_y = task.n_y
    if rows is None:
        return np.ones(n_y, dtype=bool)
    idx = range(n_y)[rows] if isinstance(rows, slice) else rows
    mask = np.zeros(n_y, dtype=bool)
    for r in idx:
        if isinstance(r, str):
            if r not in task.outputs:
                raise DimensionError(f"fit rows: unknown output {r!r}; outputs are {task.outputs}")
            r = task.outputs.index(r)
        if not (isinstance(r, (int, np.integer)) and 0 <= r < n_y):
            raise DimensionError(f"fit rows: expected output names or indices in [0, {n_y}), got {r!r}")
        mask[int(r)] = True
    if not mask.any():
        raise DimensionError("fit rows: select at least one output to fit")
    return mask


def _kept_rows(problem: Problem, base: HighLevelModel | None, fitted: np.ndarray, n_v: int):
    """F, f0, G of a linear base model (the rows not fitted), G resized to n_v columns."""
    n_y = problem.task.n_y
    if fitted.all():
        return np.zeros((n_y, n_y)), np.zeros(n_y), np.zeros((n_y, n_v))
    if base is None:
        raise DimensionError("fit rows: some outputs are not fitted; give base= a linear "
                             "HighLevelModel to keep them from (e.g. HighLevelModel.point_mass)")
    if base.task is not problem.task or base.implicit or not base.linear:
        raise DimensionError("fit base: must be an explicit, linear HighLevelModel on the problem's task")
    F, f0, G = base.linearization(np.zeros(n_y), problem.p)
    if G.shape[1] != n_v:
        if np.any(G[~fitted] != 0):
            raise DimensionError(f"fit base: its G has {G.shape[1]} columns but v~ has {n_v} entries, "
                                 "and the kept rows of G are not zero")
        G = np.zeros((n_y, n_v))
    return F, f0, G


def _fit_cost(vt: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """r ~ 1/2 v~^T R_v v~ (eq. 34, 58): linear in the entries of R_v; projected to PD."""
    n_v = vt.shape[1]
    iu, ju = np.triu_indices(n_v)
    Phi = vt[:, iu] * vt[:, ju] * np.where(iu == ju, 0.5, 1.0)
    coef, _ = _lstsq(Phi, r[:, None])
    R_v = np.zeros((n_v, n_v))
    R_v[iu, ju] = coef[:, 0]
    R_v[ju, iu] = coef[:, 0]
    w, V = np.linalg.eigh(R_v)
    projected = bool(w.min() <= 1e-12 * max(abs(w).max(), 1e-300))
    if projected:
        R_v = (V * np.maximum(w, 1e-9 * max(abs(w).max(), 1e-12))) @ V.T
    pred = 0.5 * np.einsum("ni,ij,nj->n", vt, R_v, vt)
    return R_v, float(variance_explained(r, pred)[0]), projected


def fit_highlevel(problem: Problem, x, u, v_tilde, *, rows=None, base: HighLevelModel | None = None,
                  r=None, affine: bool = True, method: str = "joint",
                  name: str = "fitted") -> tuple[HighLevelModel, FitReport]:
    """Least-squares high-level model y' = F y + f0 + G v~ and cost 1/2 v~^T R_v v~ (eq. 32-34, 58).

    ``x`` (..., n_x) and ``u`` (..., n_u) are paired samples (rollout arrays (R, N+1, n_x) and
    (R, N, n_u) are accepted; the last state is dropped). ``v_tilde`` is the meaning of v, an
    SX expression in the plant's symbols (u, x, p) or a Function of (u, x, p). ``rows``
    (output names or indices; default all) are fitted, the others kept from the linear
    ``base``. ``r`` overrides the cost targets 1/2 u^T R(x) u (one value per sample).
    ``affine=False`` fixes f0 = 0 on the fitted rows. ``method`` ``joint`` regresses
    y' on [y, 1, v~] (eq. 58); ``separate`` fits eq. 32 (H a on [y, 1]) and eq. 33 (H B u on
    v~) one by one. Variance explained is of y' in both cases. Returns the prescribed model
    (named ``name``) and a :class:`FitReport`.
    """
    if method not in ("joint", "separate"):
        raise ValueError(f"fit method: expected 'joint' or 'separate', got {method!r}")
    task, plant = problem.task, problem.plant
    xs, us = _pairs(x, u, plant.n_x, plant.n_u)
    y, Ha, HBu, vt, r_default = _targets(problem, _meaning(problem, v_tilde), xs, us)
    ydot = Ha + HBu
    n, n_y, n_v = xs.shape[0], task.n_y, vt.shape[1]
    n_features = n_y + int(affine) + n_v
    if n < n_features:
        raise DimensionError(f"fit data: {n} samples for {n_features} unknowns per output; collect more")
    fitted = _rows_mask(rows, task)
    F, f0, G = _kept_rows(problem, base, fitted, n_v)
    Phi_f = np.hstack([y] + ([np.ones((n, 1))] if affine else []))
    if method == "joint":
        coef, rank = _lstsq(np.hstack([Phi_f, vt]), ydot[:, fitted])
        coef_f, coef_g = coef[:n_y + int(affine)], coef[n_y + int(affine):]
    else:
        coef_f, rank_f = _lstsq(Phi_f, Ha[:, fitted])
        coef_g, rank_g = _lstsq(vt, HBu[:, fitted])
        rank = rank_f + rank_g
    F[fitted] = coef_f[:n_y].T
    f0[fitted] = coef_f[n_y] if affine else 0.0
    G[fitted] = coef_g.T
    pred = y @ F.T + f0 + vt @ G.T
    ve = variance_explained(ydot, pred)
    ve_pool = _pooled(ydot[:, fitted], pred[:, fitted])
    r_t = r_default.reshape(-1) if r is None else np.asarray(r, float).reshape(-1)
    if r_t.shape != (n,) or not np.isfinite(r_t).all():
        raise DimensionError(f"fit r: expected {n} finite values (one per sample), got shape {np.shape(r)}")
    R_v, ve_r, projected = _fit_cost(vt, r_t)
    model = HighLevelModel(task, ca.mtimes(ca.DM(F), task.y) + ca.DM(f0), ca.DM(G), name=name)
    report = FitReport(F=F, f0=f0, G=G, R_v=R_v, variance_explained=ve, variance_explained_cost=ve_r,
                       variance_explained_pooled=ve_pool, fitted=fitted, output_names=task.outputs, samples=n, rank=rank,
                       n_features=n_features, R_v_projected=projected)
    return model, report


def fit_rollouts(problem: Problem, rollouts: Rollouts, v_tilde, *, controls: str = "applied",
                 **options) -> tuple[HighLevelModel, FitReport]:
    """:func:`fit_highlevel` on every step of every rollout. ``controls`` = ``applied`` (the
    noisy controls that drove the plant: the dynamics targets are then exact) or
    ``commanded``."""
    if controls not in ("applied", "commanded"):
        raise ValueError(f"fit_rollouts controls: expected 'applied' or 'commanded', got {controls!r}")
    u = rollouts.u_applied if controls == "applied" else rollouts.u
    return fit_highlevel(problem, rollouts.x, u, v_tilde, **options)


@dataclass(frozen=True)
class FitHistory:
    """The iterative design of Section 3.4: models[i] was used to collect rollouts[i]."""

    models: tuple[HighLevelModel, ...]       # initial model, then one per fit
    reports: tuple[FitReport | None, ...]    # None for the initial model
    rollouts: tuple[Rollouts, ...]
    costs: np.ndarray                        # mean total cost of each rollout set
    stopped: str | None = None               # why the loop ended before ``iterations`` (else None)

    @property
    def best(self) -> int:
        """Index of the model whose rollouts had the lowest mean cost."""
        return int(np.argmin(self.costs))

    def as_dict(self) -> dict:
        return {"costs": self.costs.tolist(), "best": self.best, "stopped": self.stopped,
                "variance_explained": [None if r is None else r.as_dict()["variance_explained"]
                                       for r in self.reports]}


def iterate_fit(problem: Problem, model: HighLevelModel,
                design_and_simulate: Callable[[HighLevelModel, FitReport | None], Rollouts],
                v_tilde, *, iterations: int = 3, controls: str = "applied",
                **fit_options) -> FitHistory:
    """Fit -> redesign -> collect -> refit, ``iterations`` times (Section 3.4).

    ``design_and_simulate(model, report)`` designs the two-level controller for ``model``
    (``report`` is None for the initial model, else the fit's :class:`FitReport`, whose
    ``R_v`` is the fitted cost model) and returns the :class:`Rollouts` it produces. The
    initial model is evaluated too, so there are ``iterations + 1`` rollout sets.

    A refitted model whose design or rollouts fail (:class:`~hocp.errors.HocpError`, e.g. a
    closed loop that diverges) ends the loop: the history keeps the rounds before it and says
    why in ``stopped``. A failure of the initial model is raised.
    """
    if not (isinstance(iterations, (int, np.integer)) and iterations >= 1):
        raise ValueError(f"iterate_fit iterations: must be an integer >= 1, got {iterations!r}")
    models, reports, rolls = [model], [None], []
    stopped = None
    for i in range(iterations + 1):
        _interrupt.check()
        try:
            ro = design_and_simulate(models[-1], reports[-1])
        except HocpError as exc:
            if i == 0:
                raise
            stopped = f"round {i} ({models[-1].name}) failed: {exc}"
            models.pop()
            reports.pop()
            break
        if not isinstance(ro, Rollouts):
            raise TypeError(f"iterate_fit: design_and_simulate must return Rollouts, got {type(ro).__name__}")
        rolls.append(ro)
        if i == iterations:
            break
        m, rep = fit_rollouts(problem, ro, v_tilde, controls=controls,
                              name=f"fitted-{i + 1}", **fit_options)
        models.append(m)
        reports.append(rep)
    costs = np.array([float(ro.cost_total.mean()) for ro in rolls])
    return FitHistory(tuple(models), tuple(reports), tuple(rolls), costs, stopped)


def _null_basis(H: np.ndarray) -> np.ndarray:
    _, s, Vt = np.linalg.svd(H)
    r = int(np.sum(s > 1e-10 * s[0])) if s.size and s[0] > 0 else 0
    return Vt[r:].T


def _sample_states(problem: Problem, states, samples: int, radius: float, rng) -> np.ndarray:
    n_x = problem.plant.n_x
    if states is not None:
        xs = np.atleast_2d(np.asarray(states, float)).reshape(-1, n_x)
        if not np.isfinite(xs).all():
            raise DimensionError("passive_compatibility states: non-finite entries")
        return xs
    if not (samples >= 1 and radius > 0):
        raise ValueError(f"passive_compatibility: need samples >= 1 and radius > 0, got {samples}, {radius}")
    return problem.x0 + radius * rng.uniform(-1.0, 1.0, (int(samples), n_x))


def passive_compatibility(problem: Problem, *, states=None, samples: int = 200, radius: float = 1.0,
                          rng: np.random.Generator | None = None, tol: float = 1e-8) -> dict:
    """Check condition 35 (can f(y) = H a exist?) on sampled states; a small dict for ``hocp show``.

    Linear h (H constant), eq. 36: pairs x1, x2 = x1 + N_H z with z ~ radius N(0, I), N_H a
    basis of null(H); violation |H (a(x1) - a(x2))|, relative to |H| |a(x1) - a(x2)|.
    Nonlinear h: the derivative of H a along the redundant directions, |d(H a)/dx N_H(x)| at
    each state (the infinitesimal form of eq. 35 on the manifold h = const), relative to
    |d(H a)/dx|. States: ``states`` (m, n_x), or ``samples`` uniform in x0 +- ``radius``
    (``rng``: a numpy Generator; default seed 0). ``holds`` is relative_violation <= tol.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    plant, task = problem.plant, problem.task
    x, p = plant.sym.x, plant.sym.p
    H_expr = ca.jacobian(task.h_expr, x)
    Ha = ca.mtimes(H_expr, plant.a_expr)
    fn = ca.Function("cond35", [x, p], [H_expr, Ha, ca.jacobian(Ha, x), plant.a_expr])
    xs = _sample_states(problem, states, samples, radius, rng)
    linear = not ca.depends_on(H_expr, x)
    worst = rel = 0.0
    for x1 in xs:
        H, _, J, a1 = (np.array(o, float) for o in fn(x1, problem.p))
        N = _null_basis(H)
        if N.shape[1] == 0:
            continue
        if linear:
            x2 = x1 + N @ (radius * rng.standard_normal(N.shape[1]))
            da = a1.ravel() - np.array(fn(x2, problem.p)[3], float).ravel()
            viol = float(np.linalg.norm(H @ da))
            denom = np.linalg.norm(H, 2) * np.linalg.norm(da)
        else:
            viol = float(np.linalg.norm(J @ N, 2))
            denom = np.linalg.norm(J, 2)
        worst = max(worst, viol)
        rel = max(rel, viol / denom if denom > 1e-300 else 0.0)
    return {"condition": "36" if linear else "35", "h": "linear" if linear else "nonlinear",
            "method": "null-space pairs" if linear else "derivative along null(H)",
            "samples": int(xs.shape[0]), "max_violation": worst, "relative_violation": rel,
            "holds": bool(rel <= tol), "tol": float(tol)}
