"""Analysis of rollouts: variance in task vs redundant directions (uncontrolled manifold),
hierarchical-vs-optimal gaps, synergies (SVD of gains)."""
from __future__ import annotations

import numpy as np

from . import _interrupt
from .simulate import Rollouts

__all__ = ["ucm_variance", "gap", "paired_gap_se", "prediction_error", "gain_synergies", "cosine"]


def _row_and_null_bases(H: np.ndarray, rtol: float = 1e-10):
    _, s, Vt = np.linalg.svd(np.atleast_2d(H))
    r = int(np.sum(s > rtol * s[0])) if s.size and s[0] > 0 else 0
    return Vt[:r].T, Vt[r:].T


def ucm_variance(ro: Rollouts, H, *, states=None) -> dict[str, np.ndarray]:
    """Per-dimension state variance across rollouts along task (row space of H) and
    redundant (null space of H) directions, at every time step.

    ``H`` is a constant (n_y, n_x) matrix or a callable x_mean -> H(x_mean). ``states``
    restricts the analysis to some state indices (H's columns are restricted alike).
    Returns arrays ``task`` and ``redundant`` of shape (N+1,).
    """
    idx = np.arange(ro.x.shape[2]) if states is None else np.asarray(states)
    task_v, red_v = [], []
    for k in range(ro.x.shape[1]):
        _interrupt.check()
        xs = ro.x[:, k, :]
        Hk = H(xs.mean(axis=0)) if callable(H) else np.asarray(H, float)
        Hk = np.atleast_2d(Hk)[:, idx]
        Pt, Pn = _row_and_null_bases(Hk)
        C = np.atleast_2d(np.cov(xs[:, idx].T, bias=False)) if ro.n_rollouts > 1 else np.zeros((idx.size,) * 2)
        task_v.append(np.trace(Pt.T @ C @ Pt) / max(Pt.shape[1], 1))
        red_v.append(np.trace(Pn.T @ C @ Pn) / max(Pn.shape[1], 1) if Pn.shape[1] else 0.0)
    return {"task": np.array(task_v), "redundant": np.array(red_v)}


def gap(cost: float, cost_optimal: float) -> float:
    """cost / cost_optimal - 1 (the hierarchical-vs-optimal gap)."""
    if not np.isfinite(cost) or not np.isfinite(cost_optimal) or cost_optimal == 0:
        return float("nan")
    return float(cost / cost_optimal - 1.0)


def paired_gap_se(costs, ref_costs) -> float | None:
    """Standard error of the gap mean(c) / mean(c_ref) - 1 when c and c_ref are costs of two
    controllers on the same draws (common random numbers; entries not finite in either are
    left out): s.d.(c - ratio c_ref) / (sqrt(n) mean(c_ref)), ratio = mean(c) / mean(c_ref)
    (the delta method on the paired differences). None with fewer than two pairs."""
    a, b = np.asarray(costs, float).ravel(), np.asarray(ref_costs, float).ravel()
    if a.shape != b.shape:
        return None
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 2 or not b[ok].mean() > 0:
        return None
    a, b = a[ok], b[ok]
    ratio = a.mean() / b.mean()
    return float(np.std(a - ratio * b, ddof=1) / (np.sqrt(a.size) * b.mean()))


def prediction_error(predicted, costs) -> tuple[float | None, float | None]:
    """(predicted / mean(c) - 1, its standard error) of a model's expected cost ``predicted``
    against the Monte Carlo costs ``c`` of the rollouts (non-finite ones left out): the error
    of the prediction and how much of it the sampling alone explains (the delta method:
    s.e. = predicted / mean(c) * s.d.(c) / (sqrt(n) mean(c))). (None, None) without a finite
    prediction, with fewer than two finite costs or a mean that is not positive."""
    c = np.asarray(costs, float).ravel()
    c = c[np.isfinite(c)]
    if predicted is None or not np.isfinite(predicted) or c.size < 2 or not c.mean() > 0:
        return None, None
    ratio = float(predicted) / c.mean()
    return float(ratio - 1.0), float(ratio * np.std(c, ddof=1) / (np.sqrt(c.size) * c.mean()))


def gain_synergies(L: np.ndarray) -> dict[str, np.ndarray]:
    """SVD of a gain matrix L (n_u, n_x): singular values and the leading left / right
    singular vectors (K°, H° of eq. 63), each normalised to unit length."""
    U, s, Vt = np.linalg.svd(np.asarray(L, float))
    return {"singular_values": s, "K": U[:, 0], "H": Vt[0]}


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    """|cos| of the angle between two vectors (sign of singular vectors is arbitrary)."""
    a, b = np.ravel(a), np.ravel(b)
    return float(abs(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b)))
