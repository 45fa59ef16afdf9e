"""The exact active-set QP of :mod:`.active_set` with general inequality rows l <= E u <= h
(the state-limit rows of :mod:`.limits`), in numpy and in CasADi SX.

The problem is eq. 7 with the rows added,

    min 1/2 u^T W u + d^T u   s.t.  X u = c,  lb <= u <= ub,  l <= E u <= h,

scaled as before (W by its mean diagonal, each row of X and of E to unit norm). An active row
(``rlo``: E_j u = l_j, ``rup``: E_j u = h_j) is treated as one more equality: the KKT solve of
a fixed active set has the equality block [X; E_active] (the rows' dual block regularised by
_EPS kappa_j, relative to their scale), and its multipliers give the row multiplier
rho_j = -nu_j: stationarity W u + d + X^T nu - E^T rho = 0 on the free controls, rho >= 0 at
a lower and <= 0 at an upper bound, the sign convention of the controls' reduced gradient g.

The active set is found by an active-set iteration that changes one element per step: drop
the active bound or row whose multiplier has the most wrong sign (g_i / H_ii, rho_j kappa_j
with kappa_j = sum_i E_ji^2 / H_ii, below -_TOL); else add the most violated bound or row
(beyond the tolerance of the check); else stop. The primal-dual update of :mod:`.active_set`
(everything at once) cycled on such problems: from a cold start it settled on 58 of 300
random QPs of the arm's shape (7 controls, 3 task rows, 7 limit rows); one change per step
settled on 300 of 300 within 40 steps, 266 within 6, and in one step from the right set.
Converged means the set repeated; the result is checked as before (bounds, X u = c, signs)
plus every row within its bounds.

Three problems (``mode``):

- 1: eq. 7 with the rows (X u = c and the rows hard);
- 0: the eq. 15 fallback with the rows hard (X u = c a penalty of weight PENALTY_WEIGHT,
  the limits kept): when the task cannot be met within the limits and the control bounds;
- -1: the eq. 15 fallback with the rows as penalties too, LIMIT_PENALTY_WEIGHT times the
  squared violations (the "active" rows are the violated ones; their rho is the penalty's
  gradient, of the same sign convention): when the limits cannot be kept even alone with
  the control bounds (a velocity beyond its limit that the torques cannot bring back in one
  step, a joint too fast to stop before its range ends).

The controller (numpy, :class:`~hocp.lowlevel.LowLevelController`) chooses by Clarabel's
status: 1 when eq. 7 solves, 0 when it is infeasible and the eq. 15 problem with hard rows is
not, -1 else. The compiled solve (:func:`qp_solve_rows_sx`) tries 1 (warm, then cold) and 0
(taken only when its solution misses X u = c clearly, as in :mod:`.active_set`); a step of
mode -1 does not check out there and is solved stepwise.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .active_set import (_EPS, _TOL, INFEASIBLE_MISS, PENALTY_WEIGHT, ActiveSetResult, QPScaling,
                         _check, _chol_apply_sx, _chol_factor_sx, _chol_solve_sx, _masked_np)

__all__ = ["LIMIT_PENALTY_WEIGHT", "scaled_rows", "qp_solve_rows", "masked_rows_sx", "qp_solve_rows_sx"]

#: the weight of the squared row violations in the mode -1 fallback, relative to the scaled
#: problem: 100 x the task's PENALTY_WEIGHT, so the limits come before the task
LIMIT_PENALTY_WEIGHT = 1e2 * PENALTY_WEIGHT
#: active-set iterations of the compiled solve with limit rows, from a warm and from a cold
#: start (one change of the set per iteration in the hard modes)
ROW_ITERATIONS = (6, 8)
_BIG = 1e300
#: the dual block's regularisation of a hard limit row: far below _EPS (the X rows'), because
#: with eq. 15's penalty on X the rows' multipliers reach ~1e8 (scaled) and E u - t = reg nu;
#: it only keeps the solve defined when an active row vanishes on the free controls
_EPS_ROW = 1e-18
#: refinements of a KKT solve with hard rows: solved again with the hard rows' targets shifted
#: by reg nu, which removes the regularisation's residual where the rows are consistent (the
#: X rows of eq. 7 with five or more active limit rows on a 7-joint arm are linearly
#: dependent on them: X = J B_qd, each row of B_qd a limit row)
REFINEMENTS = 2


def scaled_rows(E, l, h):
    """Rows scaled to unit norm: (E_s, l_s, h_s, re) (numpy; +-inf sides stay infinite)."""
    re = QPScaling.scales(E, np.eye(1), np)[1]
    return E * re[:, None], l * re, h * re, re


def _regs(mode: int, m: int, act):
    """The dual block's regularisation (numpy): X rows _EPS (mode 1) or 1 / (2 PENALTY_WEIGHT)
    (their penalty, modes 0 and -1); active limit rows _EPS_ROW (hard) or
    1 / (2 LIMIT_PENALTY_WEIGHT) (mode -1: the penalty of the violated rows)."""
    xr = _EPS if mode == 1 else 0.5 / PENALTY_WEIGHT
    rr = np.full(int(act.sum()), _EPS_ROW if mode >= 0 else 0.5 / LIMIT_PENALTY_WEIGHT)
    return np.concatenate([np.full(m, xr), rr])


def _masked_rows_np(H, h, Xs, cs, Es, ls, hs, lb, ub, lo, up, rlo, rup, mode: int):
    """u, nu (of X), g and rho for one active set (numpy): one KKT solve with the equality
    block [X; E_active] (module doc: a penalty is an equality row whose dual block is
    1 / (2 weight), so every mode solves with H = W, well conditioned)."""
    act = rlo | rup
    t = np.where(rlo, ls, 0.0) + np.where(rup, hs, 0.0)
    rho = np.zeros(Es.shape[0])
    m = Xs.shape[0]
    Eall = np.vstack([Xs, Es[act]])
    eall = np.concatenate([cs, t[act]])
    reg = _regs(mode, m, act)
    hard = np.r_[np.full(m, mode == 1), np.full(int(act.sum()), mode >= 0)]
    shift = np.zeros_like(eall)
    if not (~(lo | up)).any():       # every control at a bound: E u - reg nu = e alone, as in SX
        u = np.where(lo, lb, 0.0) + np.where(up, ub, 0.0)
        nu_all = (Eall @ u - eall) / reg
        for _ in range(REFINEMENTS):
            shift += hard * reg * nu_all
            nu_all = (Eall @ u - eall + shift) / reg
        rho[act] = -nu_all[m:]
        return u, nu_all[:m], H @ u + h + Eall.T @ nu_all, rho
    u, nu_all, g = _masked_np(H, h, Eall, eall, lb, ub, lo, up, reg)
    for _ in range(REFINEMENTS if hard.any() else 0):    # the hard rows' targets shifted by reg nu
        shift += hard * reg * nu_all
        u, nu_all, g = _masked_np(H, h, Eall, eall - shift, lb, ub, lo, up, reg)
    rho[act] = -nu_all[m:]
    return u, nu_all[:m], g, rho


#: an active row holds as an equality to this (relative, as X u = c in :mod:`.active_set`); in
#: mode 0 to 1e-6: there the X penalty's multipliers (~2e6 times the task's miss, scaled) pass
#: to the rows, and where the X rows depend on the active rows (five or more on a 7-joint arm)
#: the KKT solve leaves E u - t ~ 1e-8 relative
_ROW_EQ_TOL = {1: 1e-8, 0: 1e-6}


def _rows_ok(Es, ls, hs, u, rho, kappa, rlo, rup, mode: int) -> bool:
    """The rows hold (inactive: within bounds to _TOL; active: to _ROW_EQ_TOL) and the active
    rows' multipliers have the right sign."""
    Eu = Es @ u
    act = rlo | rup
    t = np.where(rlo, ls, 0.0) + np.where(rup, hs, 0.0)
    tol = _TOL * (1 + np.abs(Eu))
    ok = bool(np.all((Eu >= ls - tol)[~act]) and np.all((Eu <= hs + tol)[~act]))
    ok = ok and bool(np.all(np.abs(Eu - t)[act] <= _ROW_EQ_TOL[mode] * (1 + np.abs(t[act]))))
    return ok and bool(np.all(rho[rlo] * kappa[rlo] >= -_TOL) and np.all(rho[rup] * kappa[rup] <= _TOL))


def _one_change_np(u, g, rho, Hd, kappa, Es, ls, hs, lb, ub, lo, up, rlo, rup):
    """The hard modes' update (module doc): drop the active bound or row whose multiplier has
    the most wrong sign, else add the most violated one; the same sets when neither."""
    n = len(u)
    Eu = Es @ u
    with np.errstate(invalid="ignore"):
        sb = np.where(lo, g / Hd, np.where(up, -g / Hd, _BIG))
        sr = np.where(rlo, rho * kappa, np.where(rup, -rho * kappa, _BIG))
    s = np.concatenate([sb, sr])
    lo, up, rlo, rup = lo.copy(), up.copy(), rlo.copy(), rup.copy()
    j = int(np.argmin(s))
    if s[j] < -_TOL:
        if j < n:
            lo[j] = up[j] = False
        else:
            rlo[j - n] = rup[j - n] = False
        return lo, up, rlo, rup
    vlo_b, vup_b = np.maximum(lb - u, -_BIG), np.maximum(u - ub, -_BIG)
    vlo_r, vup_r = np.maximum(ls - Eu, -_BIG), np.maximum(Eu - hs, -_BIG)
    vb = np.where(lo | up, -_BIG, np.maximum(vlo_b, vup_b) - _TOL * (1 + np.abs(u)))
    vr = np.where(rlo | rup, -_BIG, np.maximum(vlo_r, vup_r) - _TOL * (1 + np.abs(Eu)))
    v = np.concatenate([vb, vr])
    j = int(np.argmax(v))
    if v[j] > 0:
        if j < n:
            lo[j], up[j] = vlo_b[j] >= vup_b[j], vlo_b[j] < vup_b[j]
        else:
            k = j - n
            rlo[k], rup[k] = vlo_r[k] >= vup_r[k], vlo_r[k] < vup_r[k]
    return lo, up, rlo, rup


def qp_solve_rows(scaled, rows_scaled, lb, ub, lo=None, up=None, rlo=None, rup=None, *,
                  mode: int = 1, max_iter: int = 40) -> ActiveSetResult:
    """One problem (``mode`` 1, 0 or -1, module doc) by the primal-dual active-set method in
    numpy from the warm start (lo, up, rlo, rup). ``scaled``: :func:`.active_set._scaled_np`
    of (X, c, W, d); ``rows_scaled``: :func:`scaled_rows` of (E, l, h)."""
    Xs, cs, Ws, ds, w, rs = scaled
    Es, ls, hs, re = rows_scaled
    n, n_l = Ws.shape[0], Es.shape[0]
    fin_lb, fin_ub = np.isfinite(lb), np.isfinite(ub)
    fin_l, fin_h = np.isfinite(ls), np.isfinite(hs)
    lo = (np.zeros(n, bool) if lo is None else np.asarray(lo, bool)) & fin_lb
    up = (np.zeros(n, bool) if up is None else np.asarray(up, bool)) & fin_ub & ~lo
    rlo = (np.zeros(n_l, bool) if rlo is None else np.asarray(rlo, bool)) & fin_l
    rup = (np.zeros(n_l, bool) if rup is None else np.asarray(rup, bool)) & fin_h & ~rlo
    xmode = 1 if mode == 1 else 0
    Hd = np.diag(Ws).copy()
    kappa = (Es * Es / Hd).sum(axis=1)
    hard = mode >= 0
    for it in range(1, max_iter + 1):
        u, nu, g, rho = _masked_rows_np(Ws, ds, Xs, cs, Es, ls, hs, lb, ub, lo, up, rlo, rup, mode)
        lo_n, up_n, rlo_n, rup_n = _one_change_np(u, g, rho, Hd, kappa, Es, ls, hs, lb, ub, lo, up, rlo, rup)
        if (np.array_equal(lo_n, lo) and np.array_equal(up_n, up) and np.array_equal(rlo_n, rlo)
                and np.array_equal(rup_n, rup)):
            ok = _check(u, g, Hd, Xs, cs, lb, ub, lo, up, xmode, np)
            if hard:
                ok = ok and _rows_ok(Es, ls, hs, u, rho, kappa, rlo, rup, mode)
            nu_out = nu * rs * w if xmode else np.zeros(Xs.shape[0])
            return ActiveSetResult(u, nu_out, lo, up, ok, mode, it, rlo, rup, rho * re * w)
        lo, up, rlo, rup = lo_n, up_n, rlo_n, rup_n
    return ActiveSetResult(u, np.zeros(Xs.shape[0]), lo, up, False, mode, max_iter, rlo, rup, np.zeros(n_l))


# -- CasADi SX --------------------------------------------------------------------------------
def _flags(mode):
    """(X rows hard, limit rows hard) as numbers (a Python mode) or SX 0/1 (a symbolic one)."""
    if isinstance(mode, (int, float)):
        return float(mode == 1), float(mode >= 0)
    return mode == 1, mode >= 0


def _scaled_sx(X, c, W, d, E, l, h):
    w, rs = QPScaling.scales(X, W, ca)
    re = QPScaling.scales(E, W, ca)[1]
    sc = lambda M, s: M * ca.repmat(s, 1, M.shape[1])  # noqa: E731
    return sc(X, rs), c * rs, W / w, d / w, sc(E, re), l * re, h * re, w, rs, re


def masked_rows_sx(X, c, W, d, lb, ub, lo, up, mode, rows, rlo, rup):
    """u, the unscaled nu of X u = c (zero unless mode 1) and rho of the rows, for a fixed
    active set of the controls (lo, up) and of the rows (rlo, rup), as SX: differentiable in
    the data with the set held fixed. ``mode`` 1, 0 or -1 (module doc), a number or SX;
    ``rows`` (E, l, h, fin_l, fin_h). Also returns (g, H, Es, ls, hs, rho scaled) for the
    active-set update. The KKT solve of :func:`_masked_rows_np` by its Schur complement."""
    E, l, hh = rows[:3]
    Xs, cs, H, h, Es, ls, hs, w, rs, re = _scaled_sx(X, c, W, d, E, l, hh)
    xh, rh = _flags(mode)
    m = X.shape[0]
    act = rlo + rup
    t = rlo * ls + rup * hs
    Eall = ca.vertcat(Xs, ca.mtimes(ca.diag(act), Es))
    eall = ca.vertcat(cs, act * t)
    reg = ca.vertcat((xh * _EPS + (1 - xh) * (0.5 / PENALTY_WEIGHT)) * ca.DM.ones(m, 1),
                     act * (rh * _EPS_ROW + (1 - rh) * (0.5 / LIMIT_PENALTY_WEIGHT)) + (1 - act))
    free = 1 - lo - up
    b = lo * lb + up * ub
    Df = ca.diag(free)
    A = ca.mtimes([Df, H, Df]) + ca.diag(lo + up)
    r = -free * (h + ca.mtimes(H, b))
    DE = ca.mtimes(Df, Eall.T)
    Ai = _chol_solve_sx(A, ca.horzcat(r, DE))
    Air, AiE = Ai[:, 0], Ai[:, 1:]
    S = ca.mtimes(Eall, ca.mtimes(Df, AiE)) + ca.diag(reg)
    L = _chol_factor_sx(S)
    rhs = ca.mtimes(Eall, ca.mtimes(Df, Air)) - (eall - ca.mtimes(Eall, b))
    nu = _chol_apply_sx(L, rhs)
    hard = ca.vertcat(xh * ca.DM.ones(m, 1), rh * act)
    shift = 0
    for _ in range(REFINEMENTS):       # the refinements of _masked_rows_np
        shift = shift + hard * reg * nu
        nu = _chol_apply_sx(L, rhs + shift)
    u = ca.mtimes(Df, Air - ca.mtimes(AiE, nu)) + b
    g = ca.mtimes(H, u) + h + ca.mtimes(Eall.T, nu)
    rho = -act * nu[m:]
    return u, xh * nu[:m] * rs * w, rho * re * w, (g, H, Es, ls, hs, rho)


def _first(mask):
    """The first 1 of a 0/1 SX vector (zeros when none)."""
    return mask * (ca.cumsum(mask) == 1)


def _one_change_sx(u, g, rho, Hd, kappa, Es, ls, hs, lbv, ubv, fin_lb, fin_ub, fin_l, fin_h, lo, up, rlo, rup):
    """:func:`_one_change_np` in SX (infinite bounds as 0 with their finite masks)."""
    n = u.shape[0]
    Eu = ca.mtimes(Es, u)
    sb = lo * (g / Hd) - up * (g / Hd) + (1 - lo - up) * _BIG
    sr = rlo * (rho * kappa) - rup * (rho * kappa) + (1 - rlo - rup) * _BIG
    s = ca.vertcat(sb, sr)
    smin = ca.mmin(s)
    drop = _first(s == smin) * (smin < -_TOL)
    vlo_b = fin_lb * (lbv - u) - (1 - fin_lb) * _BIG
    vup_b = fin_ub * (u - ubv) - (1 - fin_ub) * _BIG
    vlo_r = fin_l * (ls - Eu) - (1 - fin_l) * _BIG
    vup_r = fin_h * (Eu - hs) - (1 - fin_h) * _BIG
    vb = (lo + up) * (-_BIG) + (1 - lo - up) * (ca.fmax(vlo_b, vup_b) - _TOL * (1 + ca.fabs(u)))
    vr = (rlo + rup) * (-_BIG) + (1 - rlo - rup) * (ca.fmax(vlo_r, vup_r) - _TOL * (1 + ca.fabs(Eu)))
    v = ca.vertcat(vb, vr)
    vmax = ca.mmax(v)
    add = _first(v == vmax) * (vmax > 0) * (smin >= -_TOL)
    side = ca.vertcat(vlo_b >= vup_b, vlo_r >= vup_r)       # 1: the lower bound
    keep = 1 - drop
    lo_a = ca.vertcat(lo, rlo) * keep + add * side
    up_a = ca.vertcat(up, rup) * keep + add * (1 - side)
    return lo_a[:n], up_a[:n], lo_a[n:], up_a[n:]


def _pdas_rows_sx(X, c, W, d, lbv, ubv, fin_lb, fin_ub, rows, lo, up, rlo, rup, mode: int, iterations: int):
    """``iterations`` active-set steps on controls and rows from (lo, up, rlo, rup), frozen once
    the set repeats; (u, lo, up, rlo, rup, ok)."""
    fin_l, fin_h = rows[3], rows[4]
    done = ca.SX(0)
    u = g = rho = None
    for _ in range(iterations):
        u_k, _, _, (g_k, H, Es, ls, hs, rho_k) = masked_rows_sx(X, c, W, d, lbv, ubv, lo, up, mode, rows, rlo, rup)
        Hd = ca.diag(H)
        kappa = ca.mtimes(Es * Es, 1 / Hd)
        new = _one_change_sx(u_k, g_k, rho_k, Hd, kappa, Es, ls, hs, lbv, ubv, fin_lb, fin_ub, fin_l, fin_h,
                             lo, up, rlo, rup)
        lo_n, up_n, rlo_n, rup_n = (ca.if_else(done, a, b) for a, b in zip((lo, up, rlo, rup), new))
        same = ca.logic_and(ca.logic_and(ca.mmax(ca.fabs(lo_n - lo)) == 0, ca.mmax(ca.fabs(up_n - up)) == 0),
                            ca.logic_and(ca.mmax(ca.fabs(rlo_n - rlo)) == 0, ca.mmax(ca.fabs(rup_n - rup)) == 0))
        u = u_k if u is None else ca.if_else(done, u, u_k)
        g = g_k if g is None else ca.if_else(done, g, g_k)
        rho = rho_k if rho is None else ca.if_else(done, rho, rho_k)
        done = ca.logic_or(done, same)
        lo, up, rlo, rup = lo_n, up_n, rlo_n, rup_n
    xmode = 1 if mode == 1 else 0
    Xs, cs = _scaled_sx(X, c, W, d, *rows[:3])[:2]
    ok = ca.logic_and(done, _check(u, g, Hd, Xs, cs, lbv - 1e300 * (1 - fin_lb),
                                   ubv + 1e300 * (1 - fin_ub), lo, up, xmode, ca))
    if mode >= 0:
        Eu = ca.mtimes(Es, u)
        lsm, hsm = ls - 1e300 * (1 - fin_l), hs + 1e300 * (1 - fin_h)
        act = rlo + rup
        t = rlo * ls + rup * hs
        tol = _TOL * (1 + ca.fabs(Eu)) + act * _BIG
        rows_ok = ca.logic_and(ca.mmin(Eu - lsm + tol) >= 0, ca.mmin(hsm - Eu + tol) >= 0)
        rows_ok = ca.logic_and(rows_ok, ca.mmax(act * (ca.fabs(Eu - t) - _ROW_EQ_TOL[mode] * (1 + ca.fabs(t)))) <= 0)
        rows_ok = ca.logic_and(rows_ok, ca.mmin(rlo * rho * kappa + _TOL) >= 0)
        rows_ok = ca.logic_and(rows_ok, ca.mmax(rup * rho * kappa - _TOL) <= 0)
        ok = ca.logic_and(ok, rows_ok)
    return u, lo, up, rlo, rup, ok


def qp_solve_rows_sx(X, c, W, d, lb, ub, lo0, up0, rows, iterations: tuple[int, int] = ROW_ITERATIONS):
    """The compiled solve with limit rows: the active-set method on mode 1 from the warm start
    and from a cold one, then on mode 0 cold, chosen as in the module doc. Mode -1 (the limits
    infeasible with the control bounds alone) is not tried here: the mode 0 iteration does not
    check out then, ``ok`` is 0 and the caller solves the step stepwise (Clarabel decides
    there; a compiled criterion "the penalised solution violates a row" could not tell an
    infeasible row from one the task's penalty pulls across). ``rows`` (E, l, h, fin_l, fin_h);
    lo0 / up0 hold the controls' flags, then the rows'. Returns (u, lo, up, mode, ok), lo / up
    of the controls and the rows."""
    n = W.shape[0]
    n_l = rows[0].shape[0]
    fin_lb = ca.DM([1.0 if np.isfinite(v) else 0.0 for v in np.asarray(lb, float).ravel()])
    fin_ub = ca.DM([1.0 if np.isfinite(v) else 0.0 for v in np.asarray(ub, float).ravel()])
    lbv = ca.DM(np.where(np.isfinite(lb), lb, 0.0))
    ubv = ca.DM(np.where(np.isfinite(ub), ub, 0.0))
    fin_l, fin_h = rows[3], rows[4]
    z, zr = ca.SX.zeros(n, 1), ca.SX.zeros(n_l, 1)
    args = (X, c, W, d, lbv, ubv, fin_lb, fin_ub, rows)
    warm = (lo0[:n] * fin_lb, up0[:n] * fin_ub, lo0[n:] * fin_l, up0[n:] * fin_h)
    it_w, it_c = iterations
    uw, low, upw, rlow, rupw, okw = _pdas_rows_sx(*args, *warm, 1, it_w)
    uc, loc, upc, rloc, rupc, okc = _pdas_rows_sx(*args, z, z, zr, zr, 1, it_c)
    u0, lo0_, up0_, rlo0, rup0, ok0 = _pdas_rows_sx(*args, z, z, zr, zr, 0, it_c)
    Xs, cs = _scaled_sx(X, c, W, d, rows[0], rows[1], rows[2])[:2]
    miss = ca.mmax(ca.fabs(ca.mtimes(Xs, u0) - cs)) if X.shape[0] else ca.SX(0)
    ok0 = ca.logic_and(ok0, miss > INFEASIBLE_MISS * (1 + ca.mmax(ca.fabs(cs))))
    ok1 = ca.logic_or(okw, okc)

    def pick(a, b, c0):
        return ca.if_else(okw, a, ca.if_else(okc, b, c0))
    u = pick(uw, uc, u0)
    lo = pick(ca.vertcat(low, rlow), ca.vertcat(loc, rloc), ca.vertcat(lo0_, rlo0))
    up = pick(ca.vertcat(upw, rupw), ca.vertcat(upc, rupc), ca.vertcat(up0_, rup0))
    return u, lo, up, ok1, ca.logic_or(ok1, ok0)
