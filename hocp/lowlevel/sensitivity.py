"""Derivatives du/dv and du/dx of the low-level solution u(v, x) (Section 3.1, eq. 7, 11, 37).

The low level solves, at each step,

    min_u 1/2 u^T W u + d^T u   s.t.  X u = c,  lb <= u <= ub             (eq. 7)

with X, c, W, d functions of (x, v) given by :attr:`LowLevelController.terms`. On the active
set (controls held at a bound) the solution is the masked linear solve of
:func:`hocp.lowlevel.active_set.masked_solve_sx`; with the set held fixed it is a smooth
function of (x, v), and CasADi differentiates it exactly (algorithmic differentiation
through the scaling, the Cholesky factors and the data X, c, W, d: no finite differences,
no hand-written KKT derivative). Rows du_i of active controls are exactly zero.

Forms: ``explicit`` (eq. 11/37: d is not used, bounds ignored), ``potential`` (eq. 13-14,
no bounds) and ``qp`` are exact (eq. 11 is the QP without bounds and d; a rank-deficient X
is regularised by 1e-12 of its scale, the minimum-norm solution of eq. 52). Steps that
used the eq. 15 problem (the QP's infeasible fallback, or the penalty form) are
differentiated as the eq. 15 problem with hard bounds (``mode`` 0); for the penalty form,
whose bounds are a quadratic penalty, that is the limit of a large weight, an
approximation the result flags.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .._fast import FastFunction
from ..errors import DimensionError
from .active_rows import masked_rows_sx
from .active_set import QPScaling, masked_solve_sx
from .controller import LowLevelController, LowLevelStep

__all__ = ["Sensitivity", "LowLevelSensitivity", "lowlevel_sensitivity", "sensitivity_expressions"]


@dataclass(frozen=True)
class Sensitivity:
    """u(v, x) and its derivatives at one point (du rows of active controls are zero)."""

    u: np.ndarray          # (n_u,)
    du_dv: np.ndarray      # (n_u, n_v)
    du_dx: np.ndarray      # (n_u, n_x)
    active: np.ndarray     # (n_u,) bool: control held at a bound
    multipliers: np.ndarray  # (n_rows,) nu of X u = c (stationarity W u + d + X^T nu + ... = 0)
    approximate: bool      # the step used the penalty form (eq. 15 with its bound penalty)
    step: LowLevelStep
    active_rows: np.ndarray | None = None   # (n_limits,) bool: state-limit rows held at a bound


def sensitivity_expressions(lowlevel: LowLevelController, x, v, p, lo, up, mode):
    """u(v, x) for a fixed active set (lo, up: 0/1 per control) and ``mode`` (1: eq. 7,
    0: eq. 15 with hard bounds) as SX, with the unscaled multipliers nu. With state-limit
    rows (``lowlevel.limits``) lo / up hold the controls' flags, then the rows' (the rows
    held at a bound are held fixed like active controls), and ``mode`` -1 is eq. 15 with the
    rows penalised (:mod:`hocp.lowlevel.active_rows`)."""
    X, c, W, d = lowlevel.terms(x, v, p)[:4]
    plant = lowlevel.problem.plant
    if lowlevel.limits is not None:
        return _limited_expressions(lowlevel, X, c, W, d, x, p, lo, up, mode)
    if lowlevel.form == "explicit":
        d = ca.SX.zeros(plant.n_u, 1)
    if lowlevel.form in ("explicit", "potential"):
        lo, up = ca.SX.zeros(plant.n_u, 1), ca.SX.zeros(plant.n_u, 1)
    lb = ca.DM(np.where(np.isfinite(plant.u_lb), plant.u_lb, 0.0))
    ub = ca.DM(np.where(np.isfinite(plant.u_ub), plant.u_ub, 0.0))
    u, nu, _, _ = masked_solve_sx(X, c, W, d, lb, ub, lo, up, mode)
    w, rs = QPScaling.scales(X, W, ca)
    return u, nu * rs * w


def _limited_expressions(lowlevel, X, c, W, d, x, p, lo, up, mode):
    plant, lim = lowlevel.problem.plant, lowlevel.limits
    n = plant.n_u
    lb = ca.DM(np.where(np.isfinite(plant.u_lb), plant.u_lb, 0.0))
    ub = ca.DM(np.where(np.isfinite(plant.u_ub), plant.u_ub, 0.0))
    E, l, h = lim.expressions(x, p)
    rows = (E, l, h, ca.DM(lim.fin_lo.astype(float)), ca.DM(lim.fin_hi.astype(float)))
    u, nu, _, _ = masked_rows_sx(X, c, W, d, lb, ub, lo[:n], up[:n], mode, rows, lo[n:], up[n:])
    return u, nu


class LowLevelSensitivity:
    """Exact derivatives of a :class:`LowLevelController`'s solution u(v, x).

    ``sens(v, x)`` returns a :class:`Sensitivity` at one point; :meth:`batch` differentiates
    a whole trajectory (one mapped CasADi call).
    """

    def __init__(self, lowlevel: LowLevelController):
        if not isinstance(lowlevel, LowLevelController):
            raise TypeError(f"LowLevelSensitivity: expected a LowLevelController, got "
                            f"{type(lowlevel).__name__}")
        self.lowlevel = lowlevel
        plant = lowlevel.problem.plant
        self.n_x, self.n_u = plant.n_x, plant.n_u
        self.n_y, self.n_v = lowlevel.n_rows, lowlevel.n_v
        self.n_l = lowlevel.n_limits
        self.use_bounds = lowlevel.form in ("qp", "penalty")
        self.jac = self._build()
        self._mapped: dict[int, FastFunction] = {}

    def _build(self) -> ca.Function:
        """(x, v, p, lo, up, mode) -> u, du/dv, du/dx, nu."""
        sym = self.lowlevel.problem.plant.sym
        x = ca.SX.sym("x", self.n_x)
        v = ca.SX.sym("v", self.n_v)
        p = ca.SX.sym("p", sym.p.numel())
        lo, up = ca.SX.sym("lo", self.n_u + self.n_l), ca.SX.sym("up", self.n_u + self.n_l)
        mode = ca.SX.sym("mode")
        u, nu = sensitivity_expressions(self.lowlevel, x, v, p, lo, up, mode)
        outs = [u, ca.jacobian(u, v), ca.jacobian(u, x), nu]
        return ca.Function("lowlevel_sensitivity", [x, v, p, lo, up, mode],
                           [ca.densify(o) for o in outs])

    def active_set(self, step: LowLevelStep) -> np.ndarray:
        """Controls held at a bound by this step (none for the forms that ignore bounds)."""
        if not (self.use_bounds or step.form == "penalty"):
            return np.zeros(self.n_u, dtype=bool)
        return np.asarray(step.active_lower, bool) | np.asarray(step.active_upper, bool)

    def _split(self, U, active):
        """(lo, up) 0/1 arrays from the active flags: the nearer bound of each held control."""
        ll = self.lowlevel
        lb = np.where(np.isfinite(ll.lb), ll.lb, -np.inf)
        ub = np.where(np.isfinite(ll.ub), ll.ub, np.inf)
        at_lo = active & (np.abs(U - lb) <= np.abs(U - ub))
        return at_lo.astype(float), (active & ~at_lo).astype(float)

    def batch(self, V, Xs, U, active, modes=None, rows=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """du/dv (N, n_u, n_v), du/dx (N, n_u, n_x) and nu (N, n_rows) at N points.

        ``V`` (N, n_v), ``Xs`` (N, n_x) the points, ``U`` (N, n_u) the low-level solutions
        there, ``active`` (N, n_u) bool the controls held at a bound, ``modes`` (N,) the
        problem each step solved (1: eq. 7, 0: eq. 15, -1: eq. 15 with the limit rows
        penalised; default 1), ``rows`` (rlo, rup), each (N, n_limits) bool, the state-limit
        rows held at their lower / upper bound (default none).
        """
        V, Xs, U = (np.atleast_2d(np.asarray(a, float)) for a in (V, Xs, U))
        active = np.atleast_2d(np.asarray(active, bool))
        N = Xs.shape[0]
        for name, arr, n in (("V", V, self.n_v), ("Xs", Xs, self.n_x), ("U", U, self.n_u),
                             ("active", active, self.n_u)):
            if arr.shape != (N, n):
                raise DimensionError(f"sensitivity batch: {name} must have shape {(N, n)}, "
                                     f"got {arr.shape}")
        modes = np.ones(N) if modes is None else np.asarray(modes, float).reshape(N)
        fn = self._mapped.get(N)
        if fn is None:
            fn = self._mapped[N] = FastFunction(self.jac.map(N))
        lo, up = self._split(U, active)
        if self.n_l:
            rlo, rup = ((np.zeros((N, self.n_l)),) * 2 if rows is None else
                        (np.atleast_2d(np.asarray(r, float)).reshape(N, self.n_l) for r in rows))
            lo, up = np.hstack([lo, rlo]), np.hstack([up, rup])
        P = np.repeat(self.lowlevel.p.reshape(-1, 1), N, axis=1)
        _, Sv, Sx, nu = fn(Xs.T, V.T, P, lo.T, up.T, modes.reshape(1, -1))
        blocks = lambda a, cols: a.reshape(a.shape[0], N, cols).transpose(1, 0, 2)  # noqa: E731
        return blocks(Sv, self.n_v), blocks(Sx, self.n_x), nu.T

    def __call__(self, v, x, step: LowLevelStep | None = None) -> Sensitivity:
        """u(v, x) (solved now unless ``step`` is given) and its derivatives."""
        v = np.atleast_1d(np.asarray(v, float))
        x = np.asarray(x, float).reshape(-1)
        step = self.lowlevel.step(v, x) if step is None else step
        active = self.active_set(step)
        rows = None if step.rows_lower is None else (step.rows_lower[None], step.rows_upper[None])
        du_dv, du_dx, lam = self.batch(v[None], x[None], step.u[None], active[None],
                                       np.array([step.mode]), rows)
        return Sensitivity(u=step.u, du_dv=du_dv[0], du_dx=du_dx[0], active=active,
                           multipliers=lam[0], approximate=step.form == "penalty",
                           step=step, active_rows=None if rows is None else rows[0][0] | rows[1][0])

    def __repr__(self) -> str:
        return f"LowLevelSensitivity({self.lowlevel!r})"


def lowlevel_sensitivity(lowlevel: LowLevelController, v, x) -> Sensitivity:
    """One-shot: u(v, x), du/dv and du/dx of ``lowlevel`` at one point."""
    return LowLevelSensitivity(lowlevel)(v, x)
