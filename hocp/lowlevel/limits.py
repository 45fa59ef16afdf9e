"""One-step-ahead state bounds as linear rows of the low-level QP (joint ranges, velocity limits).

The low level of eq. 7 knows the control bounds lb <= u <= ub; a plant from a model file also
declares state bounds x_lb <= x <= x_ub (:class:`hocp.plants.ModelPlant`: URDF joint ranges
and velocity limits). Like task-space QP controllers (TSID), the low level keeps the next
state inside them with linear rows on u. The plant is x' = a(x) + B(x) u, stepped by Euler
(``problem.F``, eq. 16): x+ = x + dt (a + B u). For a state i with a finite bound:

- **one step** (row i of B not identically zero: a velocity of x = [q; qd]):

      lb_i <= x_i + dt (a_i + B_i u) <= ub_i
      <=>  (lb_i - x_i) / dt - a_i  <=  B_i u  <=  (ub_i - x_i) / dt - a_i

- **two steps** (row i of B identically zero, so u_k cannot move x_i+; row i of A B not,
  A = da/dx: a position). x_i++ = x_i+ + dt a_i(x+), with a_i(x+) = a_i + dt A_i (a + B u)
  to first order (exactly when a_i is affine in x, as q' = qd is), gives

      lb_i <= x_i + 2 dt a_i + dt^2 A_i (a + B u) <= ub_i
      <=>  (lb_i - x_i - 2 dt a_i) / dt^2 - A_i a  <=  (A B)_i u  <=  (ub_i - ...) / dt^2 - A_i a

  For q' = qd (A_i the constant unit row e_k of a state k with a one-step row) this is
  q + 2 dt qd + dt^2 qdd(u), a bound on the same (A B)_i = B_k u as the velocity's row: the
  two are merged into one row of B_k u whose bounds are the tighter of each side (fmax of the
  lower, fmin of the upper bounds). The u_k of one step thus holds q_{k+2} and qd_{k+1}.

Not given rows: states whose bound no control reaches within two steps (rows of B and A B
identically zero: a joint of a muscle plant, three integrators from the excitation), and
first-order activation states a' = (u - a) / tau (:func:`hocp.derive.activation_states`)
whose control bounds lie inside their state bounds with dt <= tau, where x+ is a convex
combination of x and u and the row holds whenever the box does. Both are listed in
:attr:`StateLimits.skipped`.

With ``integrator: rk4`` the rows are the Euler prediction, O(dt^2) from RK4's step.
Each row's bounds have a fixed finite pattern (``fin_lo``, ``fin_hi``): an infinite side
makes no constraint. The rows are the CasADi Function ``(x, p) -> (E, l, h)`` (l, h zero
where the side is infinite), evaluated beside the low level's terms at every step.
"""
from __future__ import annotations

import functools

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..derive import activation_states
from ..errors import DimensionError

__all__ = ["StateLimits", "state_limits", "resolve_state_bounds"]


@dataclass(frozen=True)
class StateLimits:
    """The limit rows l(x) <= E(x) u <= h(x) of one plant, dt and bounds (module doc)."""

    x_lb: np.ndarray            # (n_x,) the state bounds (+-inf: none)
    x_ub: np.ndarray
    rows: tuple[tuple[int, ...], ...]   # per row: the states whose bounds it holds
    kinds: tuple[str, ...]      # per row: "one-step", "two-step" or (merged) "one- and two-step"
    fin_lo: np.ndarray          # (n_l,) bool: the row has a lower bound
    fin_hi: np.ndarray
    function: ca.Function       # (x, p) -> (E, l, h)
    skipped: tuple[tuple[int, str], ...]   # (state, why no row)
    dt: float

    @property
    def n(self) -> int:
        return len(self.rows)

    def expressions(self, x, p):
        """E, l, h at symbolic (or numeric) x, p."""
        return self.function(x, p)

    def evaluate(self, x, p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """E, l, h as numpy arrays, with -inf / +inf on the sides without a bound."""
        E, lo, hi = (np.array(v, float) for v in self.function(x, p))
        return E, np.where(self.fin_lo, lo.ravel(), -np.inf), np.where(self.fin_hi, hi.ravel(), np.inf)


def resolve_state_bounds(plant, state_bounds) -> tuple[np.ndarray, np.ndarray] | None:
    """``state_bounds`` of :class:`~hocp.lowlevel.LowLevelController` as (x_lb, x_ub) or None:
    ``"auto"`` the plant's ``x_lb`` / ``x_ub`` when it has them (a ModelPlant) and one is
    finite, None / False / ``"none"`` off, or a pair of arrays (+-inf: no bound)."""
    if state_bounds is None or state_bounds is False or (isinstance(state_bounds, str) and state_bounds == "none"):
        return None
    n = plant.n_x
    if isinstance(state_bounds, str):
        if state_bounds != "auto":
            raise ValueError(f"state_bounds: expected 'auto', 'none', None or (x_lb, x_ub), got {state_bounds!r}")
        lb, ub = getattr(plant, "x_lb", None), getattr(plant, "x_ub", None)
        if lb is None or ub is None:
            return None
    else:
        try:
            lb, ub = state_bounds
        except (TypeError, ValueError):
            raise ValueError("state_bounds: expected 'auto', 'none', None or a pair (x_lb, x_ub), got "
                             f"{type(state_bounds).__name__}") from None
    lb, ub = _side(lb, -np.inf), _side(ub, np.inf)
    lb = np.broadcast_to(lb.reshape(-1), (n,)).copy() if lb.size in (1, n) else None
    ub = np.broadcast_to(ub.reshape(-1), (n,)).copy() if ub.size in (1, n) else None
    if lb is None or ub is None:
        raise DimensionError(f"state_bounds: x_lb and x_ub must have {n} entries (one per state) or one")
    if np.isnan(lb).any() or np.isnan(ub).any() or (lb > ub).any():
        i = int(np.nonzero(np.isnan(lb) | np.isnan(ub) | (lb > ub))[0][0])
        raise ValueError(f"state_bounds: state {plant.sym.states[i]!r} has bounds [{lb[i]}, {ub[i]}]")
    if not (np.isfinite(lb).any() or np.isfinite(ub).any()):
        return None
    return lb, ub


def _side(v, missing: float) -> np.ndarray:
    """One side of the bounds as floats, None entries (the settings' JSON form) as +-inf."""
    if isinstance(v, (list, tuple)):
        v = [missing if e is None else e for e in v]
    return np.asarray(missing if v is None else v, float)


def _zero_row(M: ca.SX, i: int) -> bool:
    return all(M[i, j].is_zero() for j in range(M.shape[1]))


def _unit_row(A: ca.SX, i: int, x: ca.SX, p: ca.SX) -> int | None:
    """k when row i of A is the constant unit row e_k (a_i = x_k + const), else None."""
    row = A[i, :]
    if ca.depends_on(row, ca.vertcat(x, p)):
        return None
    vals = np.array(ca.DM(ca.evalf(row)), float).ravel()
    nz = np.nonzero(vals)[0]
    return int(nz[0]) if nz.size == 1 and vals[nz[0]] == 1.0 else None


def _implied_activations(plant, lb, ub, dt, x_ref, p) -> set[int]:
    """Activation states whose bounds the control box keeps (module doc)."""
    out = set()
    for j, i, tau in activation_states(plant, x_ref, p):
        if dt <= tau and plant.u_lb[i] >= lb[j] and plant.u_ub[i] <= ub[j]:
            out.add(j)
    return out


def state_limits(plant, dt: float, bounds, x_ref, p) -> StateLimits | None:
    """The limit rows of ``plant`` stepped by ``dt`` for ``bounds`` = (x_lb, x_ub) (from
    :func:`resolve_state_bounds`); None when no state gets a row."""
    if bounds is None:
        return None
    lb, ub = bounds
    sym = plant.sym
    x, p_sym = sym.x, sym.p
    a, B = plant.a_expr, plant.B_expr
    A = ca.jacobian(a, x)
    AB, Aa = ca.mtimes(A, B), ca.mtimes(A, a)
    implied = _implied_activations(plant, lb, ub, dt, x_ref, p)
    one: dict[int, list] = {}       # row state k -> [(state, lower expr or None, upper or None)]
    two: list[tuple[int, ca.SX, ca.SX | None, ca.SX | None]] = []
    skipped = []
    for i in range(sym.n_x):
        fl, fh = np.isfinite(lb[i]), np.isfinite(ub[i])
        if not (fl or fh):
            continue
        if i in implied:
            skipped.append((i, "activation state kept in range by the control bounds"))
            continue
        if not _zero_row(B, i):
            lo = (lb[i] - x[i]) / dt - a[i] if fl else None
            hi = (ub[i] - x[i]) / dt - a[i] if fh else None
            one.setdefault(i, []).append((i, lo, hi))
            continue
        if _zero_row(AB, i):
            skipped.append((i, "no control reaches it within two steps"))
            continue
        off = x[i] + 2 * dt * a[i]
        lo = (lb[i] - off) / dt ** 2 - Aa[i] if fl else None
        hi = (ub[i] - off) / dt ** 2 - Aa[i] if fh else None
        k = _unit_row(A, i, x, p_sym)
        if k is not None and not _zero_row(B, k):
            # (A B)_i = B_k, (A a)_i = a_k: a bound on B_k u as the one-step row of k
            one.setdefault(k, []).append((i, lo, hi))
        else:
            two.append((i, AB[i, :], lo, hi))
    if not one and not two:
        return None
    E, L, U, rows, kinds, fin_lo, fin_hi = [], [], [], [], [], [], []
    for k in sorted(one):
        parts = one[k]
        lows = [lo for _, lo, _ in parts if lo is not None]
        highs = [hi for _, _, hi in parts if hi is not None]
        E.append(B[k, :])
        L.append(functools.reduce(ca.fmax, lows) if lows else ca.SX(0))
        U.append(functools.reduce(ca.fmin, highs) if highs else ca.SX(0))
        rows.append(tuple(sorted(s for s, _, _ in parts)))
        own, other = any(s == k for s, _, _ in parts), any(s != k for s, _, _ in parts)
        kinds.append("one- and two-step" if own and other else "one-step" if own else "two-step")
        fin_lo.append(bool(lows))
        fin_hi.append(bool(highs))
    for i, row, lo, hi in two:
        E.append(row)
        L.append(lo if lo is not None else ca.SX(0))
        U.append(hi if hi is not None else ca.SX(0))
        rows.append((i,))
        kinds.append("two-step")
        fin_lo.append(lo is not None)
        fin_hi.append(hi is not None)
    fn = ca.Function("state_limits", [x, p_sym], [ca.densify(ca.vertcat(*E)), ca.densify(ca.vertcat(*L)),
                                                  ca.densify(ca.vertcat(*U))], ["x", "p"], ["E", "l", "h"])
    return StateLimits(x_lb=np.asarray(lb, float), x_ub=np.asarray(ub, float), rows=tuple(rows),
                       kinds=tuple(kinds), fin_lo=np.array(fin_lo), fin_hi=np.array(fin_hi), function=fn,
                       skipped=tuple(skipped), dt=float(dt))
