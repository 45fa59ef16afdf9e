"""Winding starts: the other homotopy classes of joints without a range.

A joint angle without limits (a planar arm's relative joint, a URDF's continuous joint, a
revolute one whose range spans more than a turn) reaches the same posture after a full turn,
and a movement that turns a link once can cost far less than one that does not. On planar 4-
and 5-link reaches (15 cm in 0.5 s, no gravity) the best optima known turn one or two distal
links a full revolution (4 links: joint 3 by -2 pi and joint 4 by +2 pi, so link 3 turns once
and link 4 keeps its orientation) at 1/3.6 to 1/10 of the zero start's cost, and an outside
search of about 100 starts per reach found that basin from one random start in 60. Which way
each joint winds is a discrete choice that a local solver does not cross, so the search
(:func:`hocp.optimal.search.search_optimum`) offers each choice directly:

- :func:`periodic_states`: the states i whose shift by 2 pi changes nothing: the discrete
  dynamics (F(x + 2 pi e_i, u) = F(x, u) + 2 pi e_i) and the cost of a trajectory, tested at
  the given trajectory and at perturbed copies of it (relative 1e-9); each with its velocity
  state j (f_i = x_j: row i of df/dx is e_j and of df/du zero), if it has one. Any state
  that enters the cost or dynamics other than through its sine and cosine (a muscle length
  linear in the joint angle, a posture cost) is not periodic.
- :func:`winding_starts`: from a trajectory (x, u) (the best so far), each periodic state
  wound alone (+-2 pi) and each pair wound oppositely (+2 pi / -2 pi and -2 pi / +2 pi: the
  links between the two joints of a serial chain turn once, the rest keep their orientation):
  the states x + 2 pi k s(t) (s the minimum-jerk ramp from 0 at t = 0 to 1 at the end, the
  velocity state by 2 pi k s'(t)) and the controls of one Gauss-Newton step per step on the
  dynamics, u_k + F_u^+ (x_{k+1} - F(x_k, u_k)), clipped to the control bounds. A start that
  leaves the NLP's state bounds is left out (a joint range shorter than the turn). They are
  ordered by their own cost, cheapest first.

The NLP (a simultaneous transcription: the states are variables) starts from these
infeasible guesses; IPOPT restores the dynamics inside the chosen winding class.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .._fast import FastFunction
from ..model import Problem

__all__ = ["PeriodicState", "WindingStart", "periodic_states", "winding_starts", "WINDINGS"]

#: the most winding starts the search tries by default (a 5-link arm has 5 x 6 = 30)
WINDINGS = 30
TURN = 2.0 * np.pi
#: relative tolerance of the invariance tests
RTOL = 1e-9


@dataclass(frozen=True)
class PeriodicState:
    """A state ``index`` of period 2 pi (its ``name``) and its velocity state (None if none)."""

    index: int
    name: str
    velocity: int | None


@dataclass(frozen=True)
class WindingStart:
    """A start in another winding class: its name, (x, u) and the cost of that guess."""

    name: str
    x: np.ndarray
    u: np.ndarray
    guess_cost: float


def _close(a: np.ndarray, b: np.ndarray) -> bool:
    scale = 1.0 + max(np.abs(a).max(initial=0.0), np.abs(b).max(initial=0.0))
    return bool(np.isfinite(a).all() and np.isfinite(b).all() and np.abs(a - b).max(initial=0.0) <= RTOL * scale)


def _samples(x: np.ndarray, u: np.ndarray, rng, count: int = 3):
    """The trajectory itself and ``count`` perturbed copies (unit-scale normal noise)."""
    yield x, u
    for _ in range(count):
        yield x + rng.standard_normal(x.shape), u + rng.standard_normal(u.shape)


def _jacobians(problem: Problem) -> ca.Function:
    """(x, u, p) -> (df/dx, df/du) of the plant's continuous dynamics."""
    pl = problem.plant
    x, u, p = pl.sym.x, pl.sym.u, pl.sym.p
    f = pl.f(x, u, p)
    return ca.Function("jac_f", [x, u, p], [ca.jacobian(f, x), ca.jacobian(f, u)])


def _velocity_state(jacs: list, i: int) -> int | None:
    """j with f_i = x_j at every point (row i of df/dx is e_j, of df/du zero), else None;
    ``jacs`` the (df/dx, df/du) at the test points."""
    found = None
    for jxm, jum in jacs:
        jx, ju = jxm[i], jum[i]
        nz = np.flatnonzero(jx)
        if np.abs(ju).max(initial=0.0) > 0 or nz.size != 1 or jx[nz[0]] != 1.0:
            return None
        if found is not None and nz[0] != found:
            return None
        found = int(nz[0])
    return found


def periodic_states(problem: Problem, x: np.ndarray, u: np.ndarray, *, seed=0) -> list[PeriodicState]:
    """The states of period 2 pi (module docstring), tested along (x, u) ((N+1, n_x), (N, n_u))
    and perturbed copies of it (seeded)."""
    x, u = np.asarray(x, float), np.asarray(u, float)
    if not (np.isfinite(x).all() and np.isfinite(u).all()):
        return []
    F = FastFunction(problem.F)
    rng = np.random.default_rng(seed)
    samples = list(_samples(x, u, rng))
    names = problem.plant.sym.states
    out, jacs = [], None
    for i in range(problem.plant.n_x):
        e = np.zeros(problem.plant.n_x)
        e[i] = TURN
        ok = True
        with np.errstate(all="ignore"):
            for xs, us in samples:
                c0 = problem.evaluate_cost(xs, us).total
                c1 = problem.evaluate_cost(xs + e, us).total
                if not _close(np.array([c0]), np.array([c1])):
                    ok = False
                    break
                for k in (0, len(us) // 2, len(us) - 1):
                    a = F(xs[k], us[k], problem.p)[0].ravel()
                    b = F(xs[k] + e, us[k], problem.p)[0].ravel() - e
                    if not _close(a, b):
                        ok = False
                        break
                if not ok:
                    break
        if ok:
            if jacs is None:        # at the trajectory's and one copy's first and last steps
                jac = _jacobians(problem)
                jacs = [tuple(np.array(m, float) for m in jac(xs[k], us[k], problem.p))
                        for xs, us in samples[:2] for k in (0, len(us) - 1)]
            out.append(PeriodicState(i, names[i], _velocity_state(jacs, i)))
    return out


def _ramp(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """The minimum-jerk ramp s(t) from 0 to 1 over the horizon and its rate, at the N+1 times."""
    T = float(problem.times[-1] - problem.times[0])
    s = (np.asarray(problem.times, float) - problem.times[0]) / T
    return 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5, (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / T


def _step_jacobian(problem: Problem) -> FastFunction:
    """(x, u, p) -> (F(x, u), dF/du)."""
    pl = problem.plant
    xs, us, ps = ca.MX.sym("x", pl.n_x), ca.MX.sym("u", pl.n_u), ca.MX.sym("p", np.size(problem.p))
    nxt = problem.F(xs, us, ps)
    return FastFunction(ca.Function("F_u", [xs, us, ps], [nxt, ca.jacobian(nxt, us)]))


def _controls(problem: Problem, Fu: FastFunction, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """One Gauss-Newton step per step on x_{k+1} = F(x_k, u_k) from u, clipped to the bounds."""
    pl = problem.plant
    out = u.copy()
    for k in range(len(u)):
        nxt, J = Fu(x[k], u[k], problem.p)
        out[k] = u[k] + np.linalg.lstsq(np.asarray(J, float), x[k + 1] - np.asarray(nxt, float).ravel(), rcond=None)[0]
    return np.clip(out, pl.u_lb, pl.u_ub)


def _combinations(periodic: list[PeriodicState]):
    """(name, [(state, turns)]) of each state alone (+-1 turn) and each pair wound oppositely."""
    for a in periodic:
        for k in (1, -1):
            yield f"wind {a.name}{'+' if k > 0 else '-'}", [(a, k)]
    for ia, a in enumerate(periodic):
        for b in periodic[ia + 1:]:
            for k in (1, -1):
                yield (f"wind {a.name}{'+' if k > 0 else '-'} {b.name}{'-' if k > 0 else '+'}",
                       [(a, k), (b, -k)])


def winding_starts(problem: Problem, x: np.ndarray, u: np.ndarray, periodic: list[PeriodicState], *,
                   x_bounds=None, limit: int = WINDINGS) -> list[WindingStart]:
    """At most ``limit`` starts in the other winding classes of (x, u), cheapest guess first
    (module docstring); ``x_bounds`` (x_lb, x_ub) of the NLP, each (N+1, n_x) or broadcastable."""
    x, u = np.asarray(x, float), np.asarray(u, float)
    s, ds = _ramp(problem)
    lb, ub = (None, None) if x_bounds is None else x_bounds
    Fu = _step_jacobian(problem) if periodic else None
    out = []
    for name, turns in _combinations(periodic):
        xg = x.copy()
        for st, k in turns:
            xg[:, st.index] += k * TURN * s
            if st.velocity is not None:
                xg[:, st.velocity] += k * TURN * ds
        if lb is not None and ((xg < np.asarray(lb) - 1e-9).any() or (xg > np.asarray(ub) + 1e-9).any()):
            continue
        with np.errstate(all="ignore"):
            ug = _controls(problem, Fu, xg, u)
            cost = float(problem.evaluate_cost(xg, ug).total)
        if np.isfinite(ug).all() and np.isfinite(cost):
            out.append(WindingStart(name, xg, ug, cost))
    out.sort(key=lambda w: w.guess_cost)
    return out[:max(int(limit), 0)]
