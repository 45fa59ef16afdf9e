"""A small box-constrained QP, min 1/2 z^T H z + g^T z s.t. lo <= z <= hi, for the backward
passes of the box-constrained iLQG (Tassa, Mansard & Todorov 2014, "Control-limited
differential dynamic programming", Algorithm 3): projected Newton on the free variables with
an Armijo line search along the projected arc. The free set is where the bound does not hold
the gradient back; the clamped set's rows get zero feedback gains.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

__all__ = ["BoxQPResult", "box_qp"]


@dataclass(frozen=True)
class BoxQPResult:
    z: np.ndarray
    free: np.ndarray          # bool: not held at a bound
    chol_free: np.ndarray | None   # Cholesky factor (lower) of H on the free set, or None
    ok: bool                  # H positive definite on the free set and the iteration converged


def _chol(H: np.ndarray) -> np.ndarray | None:
    """Lower Cholesky factor (LAPACK directly: these are small matrices on a hot path)."""
    L, info = dpotrf(H, lower=1, clean=1)
    return L if info == 0 else None


def _solve(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    return dpotrs(L, b, lower=1)[0]


def box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, z0: np.ndarray | None = None,
           *, max_iter: int = 100, tol: float = 1e-10) -> BoxQPResult:
    """Projected Newton (module docstring); ``z0`` a warm start (projected onto the box)."""
    n = g.size
    L = _chol(0.5 * (H + H.T))
    if L is None:
        return BoxQPResult(np.zeros(n), np.ones(n, bool), None, False)
    z = -_solve(L, g)                       # the unconstrained minimiser: done if inside the box
    if (z >= lo).all() and (z <= hi).all():
        return BoxQPResult(z, np.ones(n, bool), L, True)
    z = np.clip(np.zeros(n) if z0 is None else np.asarray(z0, float), lo, hi)
    val = 0.5 * z @ H @ z + g @ z
    free, L = np.ones(n, bool), None
    for _ in range(max_iter):
        grad = g + H @ z
        clamped = ((z <= lo) & (grad > 0)) | ((z >= hi) & (grad < 0))
        free = ~clamped
        if not free.any():
            return BoxQPResult(z, free, None, True)
        Hf = H[np.ix_(free, free)]
        L = _chol(0.5 * (Hf + Hf.T))
        if L is None:
            return BoxQPResult(z, free, None, False)
        if np.linalg.norm(grad[free]) <= tol * (1.0 + np.abs(g).max()):
            return BoxQPResult(z, free, L, True)
        step = np.zeros(n)
        step[free] = -_solve(L, grad[free])     # Newton step on the free set (clamped fixed)
        decrease = grad @ step
        if decrease >= -tol * (1.0 + abs(val)) * 1e-6:
            return BoxQPResult(z, free, L, True)
        alpha = 1.0
        while alpha > 1e-12:
            zn = np.clip(z + alpha * step, lo, hi)
            vn = 0.5 * zn @ H @ zn + g @ zn
            if vn - val <= 0.1 * grad @ (zn - z):
                break
            alpha *= 0.5
        else:
            return BoxQPResult(z, free, L, True)
        if val - vn <= tol * (1.0 + abs(val)):
            z, val = zn, vn
            grad = g + H @ z
            clamped = ((z <= lo) & (grad > 0)) | ((z >= hi) & (grad < 0))
            free = ~clamped
            Hf = H[np.ix_(free, free)]
            return BoxQPResult(z, free, _chol(0.5 * (Hf + Hf.T)) if free.any() else None, True)
        z, val = zn, vn
    return BoxQPResult(z, free, L, False)
