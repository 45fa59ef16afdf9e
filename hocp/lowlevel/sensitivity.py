"""Derivatives du/dv and du/dx of the low-level solution u(v, x) (Section 3.1, eq. 7, 11, 37).

The low level solves, at each step,

    min_u 1/2 u^T W u + d^T u   s.t.  X u = c,  lb <= u <= ub             (eq. 7)

with X, c, W, d functions of (x, v) given by :attr:`LowLevelController.terms`. On the active
set A (bound rows E_A u = b_A, u_i held at its bound) the KKT conditions

    W u + d + X^T lam + E_A^T mu = 0,   X u = c,   E_A u = b_A

hold with equality; differentiating them with respect to a parameter theta (an entry of v or
of x) gives one linear system per parameter, all with the same matrix:

    [W    X^T  E_A^T] [du  ]     [ -(dW u + dd + dX^T lam) ]
    [X    0    0    ] [dlam]  =  [  dc - dX u              ]
    [E_A  0    0    ] [dmu ]     [  0                      ]

dX, dc, dW, dd are CasADi Jacobians of the low-level terms (exact, no finite differences).
Eliminating the active controls keeps one matrix size for every step,

    [D_f W D_f + D_a   D_f X^T] [du  ]   [D_f r_s]
    [X D_f            -eps I  ] [dlam] = [r_e    ],   D_f = diag(free), D_a = diag(active),

so the rows du_i of active controls are exactly zero, and every step of a trajectory is
solved in one batched ``numpy.linalg.solve``. ``eps`` (1e-12 relative to |X|^2 / |W|,
at least 1e-30) only matters for rows of X that vanish identically (y = [p; pd], eq. 52),
whose right-hand sides are zero, and for an all-zero X (H B~ = 0, where the low level falls
back to the penalty form).

The multipliers lam are recovered from stationarity on the free controls (least squares),
so the computation does not depend on a solver's sign conventions. Forms: ``explicit``
(eq. 11/37: d is not used, bounds ignored), ``potential`` (eq. 13-14, no bounds) and ``qp``
are exact. When a step fell back to the penalty form (eq. 15, an infeasible QP or a rank
deficient X) the same system is the derivative of the penalty solution in the limit of a
large weight, an approximation that the result flags.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .._fast import FastFunction
from ..errors import DimensionError
from .controller import LowLevelController, LowLevelStep

__all__ = ["Sensitivity", "LowLevelSensitivity", "lowlevel_sensitivity"]

_EPS_DUAL = 1e-12
_EPS_FLOOR = 1e-30    # X = 0 (no compatible direction): finite, never inf * 0


@dataclass(frozen=True)
class Sensitivity:
    """u(v, x) and its derivatives at one point (du rows of active controls are zero)."""

    u: np.ndarray          # (n_u,)
    du_dv: np.ndarray      # (n_u, n_v)
    du_dx: np.ndarray      # (n_u, n_x)
    active: np.ndarray     # (n_u,) bool: control held at a bound
    multipliers: np.ndarray  # (n_y,) lam of X u = c (stationarity W u + d + X^T lam + ... = 0)
    approximate: bool      # the step used the penalty fallback
    step: LowLevelStep


class LowLevelSensitivity:
    """Exact derivatives of a :class:`LowLevelController`'s solution u(v, x).

    ``sens(v, x)`` returns a :class:`Sensitivity` at one point; :meth:`batch` differentiates
    a whole trajectory (one CasADi call, one batched linear solve).
    """

    def __init__(self, lowlevel: LowLevelController):
        if not isinstance(lowlevel, LowLevelController):
            raise TypeError(f"LowLevelSensitivity: expected a LowLevelController, got "
                            f"{type(lowlevel).__name__}")
        self.lowlevel = lowlevel
        plant = lowlevel.problem.plant
        self.n_x, self.n_u = plant.n_x, plant.n_u
        self.n_y, self.n_v = lowlevel.problem.task.n_y, lowlevel.n_v
        self.use_d = lowlevel.form != "explicit"
        self.use_bounds = lowlevel.form in ("qp", "penalty")
        self.jac = self._build()
        self._mapped: dict[int, FastFunction] = {}

    def _build(self) -> ca.Function:
        """(x, v, p) -> X, c, W, d and their Jacobians (vec column-major) in x and v."""
        sym = self.lowlevel.problem.plant.sym
        x = ca.SX.sym("x", self.n_x)
        v = ca.SX.sym("v", self.n_v)
        p = ca.SX.sym("p", sym.p.numel())
        X, c, W, d = self.lowlevel.terms(x, v, p)[:4]
        if not self.use_d:
            d = ca.SX.zeros(self.n_u, 1)
        outs = [X, c, W, d, ca.jacobian(ca.vec(X), x), ca.jacobian(c, x),
                ca.jacobian(ca.vec(W), x), ca.jacobian(d, x), ca.jacobian(c, v)]
        outs = [ca.densify(o) for o in outs]
        return ca.Function("lowlevel_sensitivity_terms", [x, v, p], outs)

    def _terms(self, V: np.ndarray, Xs: np.ndarray) -> list[np.ndarray]:
        """All terms for N points, reshaped to (N, ...) arrays."""
        N = Xs.shape[0]
        fn = self._mapped.get(N)
        if fn is None:
            fn = self._mapped[N] = FastFunction(self.jac.map(N))
        P = np.repeat(self.lowlevel.p.reshape(-1, 1), N, axis=1)
        out = fn(Xs.T, V.T, P)
        n_x, n_u, n_y, n_v = self.n_x, self.n_u, self.n_y, self.n_v
        blocks = lambda a, cols: a.reshape(a.shape[0], N, cols).transpose(1, 0, 2)  # noqa: E731
        X, c, W, d = blocks(out[0], n_u), out[1].T, blocks(out[2], n_u), out[3].T
        dX = blocks(out[4], n_x).reshape(N, n_u, n_y, n_x).transpose(0, 2, 1, 3)
        dW = blocks(out[6], n_x).reshape(N, n_u, n_u, n_x).transpose(0, 2, 1, 3)
        return [X, c, W, d, dX, blocks(out[5], n_x), dW, blocks(out[7], n_x), blocks(out[8], n_v)]

    def active_set(self, step: LowLevelStep) -> np.ndarray:
        """Controls held at a bound by this step (none for the forms that ignore bounds).

        The step's flags (u within 1e-7 of a bound) or, for a QP step, a bound multiplier
        larger than the bound's slack: an interior-point solution stops ~1e-7 inside an
        active bound, which the flags alone can miss.
        """
        if not (self.use_bounds or step.form == "penalty"):
            return np.zeros(self.n_u, dtype=bool)
        active = np.asarray(step.active_lower, bool) | np.asarray(step.active_upper, bool)
        if step.form == "qp" and step.duals is not None:
            ll = self.lowlevel
            iu, il = np.isfinite(ll.ub), np.isfinite(ll.lb)
            z = np.asarray(step.duals, float)[self.n_y:]
            n_ub = int(iu.sum())
            up = np.zeros(self.n_u, bool)
            lo = np.zeros(self.n_u, bool)
            up[iu] = z[:n_ub] > ll.ub[iu] - step.u[iu]
            lo[il] = z[n_ub:] > step.u[il] - ll.lb[il]
            active |= up | lo
        return active

    def batch(self, V, Xs, U, active) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """du/dv (N, n_u, n_v), du/dx (N, n_u, n_x) and lam (N, n_y) at N points.

        ``V`` (N, n_v), ``Xs`` (N, n_x) the points, ``U`` (N, n_u) the low-level solutions
        there, ``active`` (N, n_u) bool the controls held at a bound.
        """
        V, Xs, U = (np.atleast_2d(np.asarray(a, float)) for a in (V, Xs, U))
        active = np.atleast_2d(np.asarray(active, bool))
        N = Xs.shape[0]
        for name, arr, n in (("V", V, self.n_v), ("Xs", Xs, self.n_x), ("U", U, self.n_u),
                             ("active", active, self.n_u)):
            if arr.shape != (N, n):
                raise DimensionError(f"sensitivity batch: {name} must have shape {(N, n)}, "
                                     f"got {arr.shape}")
        X, c, W, d, dX, dcx, dW, ddx, dcv = self._terms(V, Xs)
        free = (~active).astype(float)
        lam = self._multipliers(X, W, d, U, free)
        # right-hand sides for theta = x: stationarity and equality rows
        rs_x = -(np.einsum("nijk,nj->nik", dW, U) + ddx + np.einsum("nijk,ni->njk", dX, lam))
        re_x = dcx - np.einsum("nijk,nj->nik", dX, U)
        re_v = dcv
        rs_v = np.zeros((N, self.n_u, self.n_v))
        M = self._kkt_matrix(X, W, free)
        rhs = np.concatenate([np.concatenate([free[:, :, None] * rs_x, re_x], axis=1),
                              np.concatenate([rs_v, re_v], axis=1)], axis=2)
        sol = np.linalg.solve(M, rhs)[:, :self.n_u]
        return sol[:, :, self.n_x:], sol[:, :, :self.n_x], lam

    def _multipliers(self, X, W, d, U, free) -> np.ndarray:
        """lam from D_f (W u + d + X^T lam) = 0 in the least-squares sense."""
        g = np.einsum("nij,nj->ni", W, U) + d
        XF = X * free[:, None, :]
        S = XF @ X.transpose(0, 2, 1)
        reg = np.maximum(_EPS_DUAL * np.einsum("nij,nij->n", X, X), _EPS_FLOOR)
        S = S + reg[:, None, None] * np.eye(self.n_y)
        return -np.linalg.solve(S, np.einsum("nij,nj->ni", XF, g)[:, :, None])[:, :, 0]

    def _kkt_matrix(self, X, W, free) -> np.ndarray:
        """The fixed-size KKT matrix with active controls eliminated (module docstring)."""
        N, n_u, n_y = X.shape[0], self.n_u, self.n_y
        M = np.zeros((N, n_u + n_y, n_u + n_y))
        M[:, :n_u, :n_u] = W * (free[:, :, None] * free[:, None, :]) + \
            np.einsum("ni,ij->nij", 1.0 - free, np.eye(n_u))
        XF = X * free[:, None, :]
        M[:, n_u:, :n_u] = XF
        M[:, :n_u, n_u:] = XF.transpose(0, 2, 1)
        # eps relative to the scale of X W^-1 X^T
        w_scale = np.maximum(np.trace(W, axis1=1, axis2=2) / n_u, 1e-300)
        eps = np.maximum(_EPS_DUAL * np.einsum("nij,nij->n", X, X) / w_scale, _EPS_FLOOR)
        M[:, n_u:, n_u:] = -eps[:, None, None] * np.eye(n_y)
        return M

    def __call__(self, v, x, step: LowLevelStep | None = None) -> Sensitivity:
        """u(v, x) (solved now unless ``step`` is given) and its derivatives."""
        v = np.atleast_1d(np.asarray(v, float))
        x = np.asarray(x, float).reshape(-1)
        step = self.lowlevel.step(v, x) if step is None else step
        active = self.active_set(step)
        du_dv, du_dx, lam = self.batch(v[None], x[None], step.u[None], active[None])
        return Sensitivity(u=step.u, du_dv=du_dv[0], du_dx=du_dx[0], active=active,
                           multipliers=lam[0], approximate=step.form == "penalty", step=step)

    def __repr__(self) -> str:
        return f"LowLevelSensitivity({self.lowlevel!r})"


def lowlevel_sensitivity(lowlevel: LowLevelController, v, x) -> Sensitivity:
    """One-shot: u(v, x), du/dv and du/dx of ``lowlevel`` at one point."""
    return LowLevelSensitivity(lowlevel)(v, x)
