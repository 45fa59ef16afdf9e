"""What the paper derives from a declaration (Sections 3.1-3.2).

H(x) = dh/dx, A(x) = da/dx, H a, H B, and the predictive dynamics of eq. 25-27:

    T(X) = (exp(X) - I) X^{-1} = sum_k X^k / (k+1)!      (the phi_1 matrix function)
    a~ = T(dt A) a,   B~ = T(dt A) B

T is computed without inverting X, by scaling and squaring on the pair (exp, phi_1):

    phi_1(2Y) = 1/2 (exp(Y) + I) phi_1(Y),   exp(2Y) = exp(Y)^2,

with a Taylor series at the scaled matrix. The symbolic (CasADi) version is differentiable;
its number of squarings is fixed when the expression is built.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import casadi as ca
import numpy as np

from .errors import ModelError
from .model import Task

__all__ = ["phi1", "phi1_sx", "phi1_apply_sx", "squarings_for", "taylor_order_for", "Derivation",
           "CompatibilityReport", "PREDICTIVE_MODES", "numeric_rank", "activation_states"]

PREDICTIVE_MODES = ("auto", "always", "never")
_TAYLOR_ORDER = 14      # |Y| <= 1/2: truncation error < 0.5**15 / 15! ~ 2e-17
_SCALED_NORM = 0.5


def squarings_for(norm: float) -> int:
    """Number of halvings that bring a matrix of 1-norm ``norm`` below 1/2."""
    if not np.isfinite(norm):
        raise ValueError(f"matrix norm is not finite ({norm})")
    return max(0, int(math.ceil(math.log2(max(norm, 1e-300) / _SCALED_NORM))))


def _taylor_pair(Y, eye, matmul, order: int):
    """exp(Y) and phi_1(Y) from one Horner pass of phi_1: exp(Y) = I + Y phi_1(Y)."""
    P = eye
    for k in range(order, 0, -1):
        P = eye + matmul(Y, P) * (1.0 / (k + 1))
    return eye + matmul(Y, P), P


def phi1(X: np.ndarray) -> np.ndarray:
    """T(X) = (exp(X) - I) X^{-1}, numerically, for any square X (singular included)."""
    X = np.asarray(X, dtype=float)
    n = X.shape[0]
    if X.shape != (n, n):
        raise ValueError(f"phi1: expected a square matrix, got shape {X.shape}")
    s = squarings_for(np.abs(X).sum(axis=0).max() if n else 0.0)
    eye = np.eye(n)
    E, P = _taylor_pair(X / 2.0**s, eye, np.matmul, _TAYLOR_ORDER)
    for _ in range(s):
        P = 0.5 * (E + eye) @ P
        E = E @ E
    return P


def phi1_sx(X: ca.SX, squarings: int, order: int = _TAYLOR_ORDER) -> ca.SX:
    """Symbolic T(X) with a fixed number of squarings (choose with :func:`squarings_for`)."""
    n = X.shape[0]
    eye = ca.SX.eye(n)
    E, P = _taylor_pair(X / 2.0**squarings, eye, ca.mtimes, order)
    for _ in range(squarings):
        P = 0.5 * ca.mtimes(E + eye, P)
        E = ca.mtimes(E, E)
    return P


def taylor_order_for(norm: float, rtol: float = 1e-16) -> int:
    """Smallest K with norm^(K+1) / (K+1)! <= rtol: the Taylor order at which the truncated
    series sum_{k<=K} Y^k / (k+1)! of phi_1(Y) is exact to ``rtol`` for |Y| <= ``norm``."""
    if not np.isfinite(norm):
        raise ValueError(f"matrix norm is not finite ({norm})")
    term, K = max(norm, 0.0), 0
    while term > rtol and K < 400:
        K += 1
        term *= norm / (K + 1)
    return max(K, 1)


def phi1_apply_sx(Y: ca.SX, M: ca.SX, order: int) -> ca.SX:
    """phi_1(Y) M = sum_{k<=order} Y^k M / (k+1)! by Horner's rule on the columns of M:
    matrix-times-block products only, so a sparse Y (a plant's A) stays cheap and the
    derivatives of the result are far cheaper than those of the full T (scaling and squaring
    needs dense matrix products)."""
    P = M
    for j in range(order + 1, 1, -1):
        P = M + ca.mtimes(Y, P) / j
    return P


def numeric_rank(M: np.ndarray, rtol: float = 1e-9) -> int:
    """Rank by singular values relative to the largest (0 for an all-zero matrix)."""
    if M.size == 0:
        return 0
    s = np.linalg.svd(np.atleast_2d(M), compute_uv=False)
    if s[0] == 0.0:
        return 0
    return int(np.sum(s > rtol * s[0]))


@dataclass(frozen=True)
class CompatibilityReport:
    """Dynamic compatibility at a state (Section 3.2).

    ``rank_HB``, ``rank_HB_tilde``: ranks of all n_y rows. The low level constrains only the
    *effective* rows (``rows``): an output whose derivative is another output and that no
    command enters (p' = pd of y = [p; pd], eq. 47 and 52) is implied by the dynamics, its
    row of H B is zero and it is dropped (``implied``: {row: the output it is the integral
    of}). ``compatible``: the effective rows of the form used (H B, or H B~ when
    ``predictive``) have full row rank, i.e. the low level can meet every command exactly."""

    n_y: int
    rank_HB: int
    rank_HB_tilde: int
    mode: str
    predictive: bool
    rows: tuple = ()
    implied: dict = field(default_factory=dict)
    rank_effective: int = -1

    @property
    def compatible(self) -> bool:
        if self.rank_effective < 0:        # built without the effective rows: all rows count
            return (self.rank_HB_tilde if self.predictive else self.rank_HB) == self.n_y
        return self.rank_effective == len(self.rows)

    def as_dict(self) -> dict:
        return {"n_y": self.n_y, "rank_HB": self.rank_HB, "rank_HB_tilde": self.rank_HB_tilde,
                "mode": self.mode, "predictive": self.predictive, "effective_rows": list(self.rows),
                "implied_rows": {str(k): v for k, v in self.implied.items()},
                "rank_effective": self.rank_effective, "compatible": self.compatible}


class Derivation:
    """Symbolic derived quantities of a task on its plant, with a time step ``dt``.

    H, A, H a, H B are built at construction; the predictive T(dt A), a~, B~, H a~, H B~ are
    built on first use (their symbolic scaling-and-squaring is the expensive part), and the
    compatibility report evaluates T numerically. ``squarings`` fixes the scaling of the
    symbolic T; by default it is chosen from ||dt A(x_ref)||_1 at ``x_ref`` with a safety
    factor of 16 (4 extra squarings).
    """

    def __init__(self, task: Task, dt: float, *, x_ref=None, p_ref=None,
                 squarings: int | None = None):
        plant = task.plant
        sym = plant.sym
        x, p = sym.x, sym.p
        self.task, self.plant, self.dt = task, plant, float(dt)
        self.H_expr = ca.jacobian(task.h_expr, x)
        self.A_expr = ca.jacobian(plant.a_expr, x)
        self.Ha_expr = ca.mtimes(self.H_expr, plant.a_expr)
        self.HB_expr = ca.mtimes(self.H_expr, plant.B_expr)
        self.H = ca.Function("H", [x, p], [self.H_expr])
        self.A = ca.Function("A", [x, p], [self.A_expr])
        self._basic = ca.Function("basic", [x, p], [self.H_expr, self.A_expr, plant.a_expr, plant.B_expr])
        if squarings is None:
            xr = np.zeros(plant.n_x) if x_ref is None else np.asarray(x_ref, float)
            pr = sym.param_vector() if p_ref is None else np.asarray(p_ref, float)
            An = np.array(self.A(xr, pr), dtype=float)
            squarings = squarings_for(16.0 * self.dt * np.abs(An).sum(axis=0).max())
            norm = self.dt * np.abs(An).sum(axis=0).max()
        else:
            norm = 0.5 * 2.0 ** int(squarings) / 16.0
        self.squarings = int(squarings)
        #: Taylor order of the Horner series a~, B~ (exact to 1e-16 for |dt A| <= 4 |dt A(x_ref)| + 1)
        self.taylor_order = taylor_order_for(4.0 * norm + 1.0)

    @cached_property
    def T_expr(self) -> ca.SX:
        return phi1_sx(self.dt * self.A_expr, self.squarings)

    @cached_property
    def _tilde_pair(self) -> ca.SX:
        """[a~, B~] = T(dt A) [a, B]: the Horner series applied to the columns when its order
        stays moderate (at most 40 for 4 |dt A(x_ref)|_1 + 1), else T itself."""
        cols = ca.horzcat(self.plant.a_expr, self.plant.B_expr)
        if self.taylor_order <= 40:
            return phi1_apply_sx(self.dt * self.A_expr, cols, self.taylor_order)
        return ca.mtimes(self.T_expr, cols)

    @cached_property
    def a_tilde_expr(self) -> ca.SX:
        return self._tilde_pair[:, 0]

    @cached_property
    def B_tilde_expr(self) -> ca.SX:
        return self._tilde_pair[:, 1:]

    @cached_property
    def Ha_tilde_expr(self) -> ca.SX:
        return ca.mtimes(self.H_expr, self.a_tilde_expr)

    @cached_property
    def HB_tilde_expr(self) -> ca.SX:
        return ca.mtimes(self.H_expr, self.B_tilde_expr)

    @cached_property
    def T(self) -> ca.Function:
        sym = self.plant.sym
        return ca.Function("T", [sym.x, sym.p], [self.T_expr])

    def numeric(self, x, p=None) -> dict[str, np.ndarray]:
        """All derived quantities at a state, T by the numeric :func:`phi1` (no symbolic T)."""
        p = self.plant.sym.param_vector() if p is None else np.asarray(p, float)
        H, A, a, B = (np.array(v, float) for v in self._basic(np.asarray(x, float), p))
        for part, v in (("task H = dh/dx", H), ("plant A = da/dx", A), ("plant a", a), ("plant B", B)):
            if not np.isfinite(v).all():
                raise ModelError(part, f"not finite at x = {np.asarray(x, float).tolist()}")
        T = phi1(self.dt * A)
        at, Bt = T @ a, T @ B
        return {"H": H, "A": A, "Ha": H @ a, "HB": H @ B, "T": T, "a_tilde": at, "B_tilde": Bt,
                "Ha_tilde": H @ at, "HB_tilde": H @ Bt}

    def at(self, x, p=None) -> dict[str, np.ndarray]:
        """All derived quantities at a state from the symbolic (differentiable) expressions."""
        p = self.plant.sym.param_vector() if p is None else p
        out = self._all(x=np.asarray(x, float), p=np.asarray(p, float))
        return {k: np.array(v, dtype=float) for k, v in out.items()}

    @cached_property
    def _all(self) -> ca.Function:
        sym = self.plant.sym
        names = ["H", "A", "Ha", "HB", "T", "a_tilde", "B_tilde", "Ha_tilde", "HB_tilde"]
        exprs = [self.H_expr, self.A_expr, self.Ha_expr, self.HB_expr, self.T_expr,
                 self.a_tilde_expr, self.B_tilde_expr, self.Ha_tilde_expr, self.HB_tilde_expr]
        return ca.Function("derived", [sym.x, sym.p], exprs, ["x", "p"], names)

    def implied_outputs(self, x_ref, p=None, samples: int = 4) -> dict[int, int]:
        """{i: j} for outputs whose time derivative is another output (y_i' = y_j, as p' = pd
        for y = [p; pd], eq. 47): H_i B = 0 and H_i a = h_j at x_ref and ``samples`` perturbed
        states (to 1e-9 relative). The low level treats the constraint rows of such outputs as
        implied by the others when no command enters them (eq. 52)."""
        sym = self.plant.sym
        p = sym.param_vector() if p is None else np.asarray(p, float)
        f = ca.Function("implied", [sym.x, sym.p], [self.Ha_expr, self.HB_expr, self.task.h_expr])
        vals = []
        for x in _sample_states(np.asarray(x_ref, float), samples):
            Ha, HB, h = (np.array(v, float) for v in f(x, p))
            if np.isfinite(Ha).all() and np.isfinite(HB).all() and np.isfinite(h).all():
                vals.append((Ha.ravel(), HB, h.ravel()))
        out = {}
        for i in range(self.task.n_y):
            for j in range(self.task.n_y):
                if i != j and vals and all(
                        np.abs(HB[i]).max() <= 1e-12 * (1 + np.abs(HB).max())
                        and abs(Ha[i] - h[j]) <= 1e-9 * (1 + abs(h[j])) for Ha, HB, h in vals):
                    out[i] = j
                    break
        return out

    def compatibility(self, x, p=None, mode: str = "auto", rows=None) -> CompatibilityReport:
        """Ranks of H B and H B~ at ``x``, whether the predictive form is used, and whether
        the effective rows have full rank (:class:`CompatibilityReport`).

        ``auto`` uses a~, B~ when H B is rank deficient at ``x`` (Section 3.2) and H B~ has
        a higher rank; when prediction does not raise the rank (y = [p; pd] of a second-order
        plant, where the rows of H B that vanish are satisfied identically, eq. 52) the
        instantaneous a, B are kept. ``rows``: the effective rows (the low level passes the
        rows it keeps); by default all but :meth:`implied_outputs` at ``x``.
        """
        if mode not in PREDICTIVE_MODES:
            raise ValueError(f"predictive: expected one of {PREDICTIVE_MODES}, got {mode!r}")
        d = self.numeric(x, p)
        n_y = self.task.n_y
        r, rt = numeric_rank(d["HB"]), numeric_rank(d["HB_tilde"])
        use = mode == "always" or (mode == "auto" and r < n_y and rt > r)
        implied = self.implied_outputs(x, p)
        if rows is None:
            rows = tuple(i for i in range(n_y) if i not in implied)
        rows = tuple(int(i) for i in rows)
        M = d["HB_tilde"] if use else d["HB"]
        r_eff = numeric_rank(M[list(rows), :]) if rows else 0
        return CompatibilityReport(n_y, r, rt, mode, use, rows,
                                   {i: j for i, j in implied.items() if i not in rows}, r_eff)


def _sample_states(x_ref: np.ndarray, samples: int) -> list[np.ndarray]:
    """x_ref and deterministic perturbations of it (scale 0.1 (1 + |x_ref|), seed 0)."""
    rng = np.random.default_rng(0)
    return [x_ref] + [x_ref + 0.1 * (1 + np.abs(x_ref)) * rng.standard_normal(x_ref.size)
                      for _ in range(samples)]


def activation_states(plant, x_ref, p, samples: int = 4) -> list[tuple[int, int, float]]:
    """First-order activation states of the Section 5.2 kind: (state j, control i, tau) for
    every state whose dynamics are x_j' = (u_i - x_j) / tau with a nonnegative control u_i
    (lower bound >= 0): row j of B is the constant e_i / tau and a_j(x) = -x_j / tau, checked
    at x_ref and ``samples`` perturbed states to 1e-12."""
    sym = plant.sym
    x_ref = np.asarray(x_ref, float)
    fa = ca.Function("a_B", [sym.x, sym.p], [plant.a_expr, plant.B_expr])
    pts = [(np.array(a, float).ravel(), np.array(B, float)) for a, B in
           (fa(x, p) for x in _sample_states(x_ref, samples))]
    xs = _sample_states(x_ref, samples)
    out = []
    for j in range(sym.n_x):
        if ca.depends_on(plant.B_expr[j, :], ca.vertcat(sym.x)):
            continue
        row = pts[0][1][j]
        nz = np.nonzero(row)[0]
        if nz.size != 1 or row[nz[0]] <= 0 or not plant.u_lb[nz[0]] >= 0:
            continue
        i, b = int(nz[0]), float(row[nz[0]])
        if all(abs(a[j] + b * x[j]) <= 1e-12 * (1 + b * abs(x[j])) for (a, _), x in zip(pts, xs)):
            out.append((j, i, 1.0 / b))
    return out
