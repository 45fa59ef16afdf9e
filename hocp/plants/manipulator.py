"""Planar n-link manipulators of the paper's Section 5.1 (Figure 4), n = 2..10.

Equations of motion (eq. 43) and first-order form (eq. 50):

    M(q) qdd + n(q, qd) = tau,
    a(x) = [qd; -M^-1 n],   B(x) = [0; M^-1],   x = [q; qd].

q are relative joint angles (q_1 from the x axis, q_i from link i-1); link i points along
phi_i = q_1 + ... + q_i. The links are equal uniform cylinders (models.md section 1,
straight-pose reading): length L = total_length / n, mass m = total_mass / n, radius
r = sqrt(m / (density pi L)) (0.05 m for every n with the defaults), centroidal inertia
I_c = m (3 r^2 + L^2) / 12. M and n come from the Lagrangian form

    M = sum_i m J_ci^T J_ci + I_c J_wi^T J_wi,
    n = (d(M qd)/dq) qd - 1/2 d(qd^T M qd)/dq + dV/dq + viscosity qd,

with gravity along -y (V = sum_i m g y_ci). M^-1 is never formed symbolically: a and B are
built with ``casadi.solve`` (one symbolic factorisation of M shared by all right-hand sides).
The end effector is p = k(q) (forward kinematics), J = dk/dq and Jdot qd = d(J qd)/dq qd
(eq. 49).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import casadi as ca
import numpy as np

from ..errors import DimensionError
from ..model import Plant, symbols
from .basic import merge_params

__all__ = ["planar_manipulator", "manipulator_functions", "manipulator_expressions",
           "ManipulatorFunctions", "MANIPULATOR_DEFAULTS", "N_MIN", "N_MAX"]

N_MIN, N_MAX = 2, 10

#: Defaults of models.md section 1; every one is a CasADi parameter of the plant.
MANIPULATOR_DEFAULTS: dict[str, float] = {
    "total_length": 1.0,                     # m, end effector 1 m from the base (straight)
    "total_mass": 1.0,                       # kg, sum of the link masses
    "density": 1.0 / (math.pi * 0.05**2),    # kg/m^3: 1 m, 0.1 m diameter cylinder = 1 kg
    "gravity": 0.0,                          # m/s^2 along -y (9.81 for the reaching task)
    "viscosity": 0.0,                        # N m s/rad, joint viscous damping
}


def _check_n(n) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not N_MIN <= n <= N_MAX:
        raise DimensionError(f"planar_manipulator: n must be an integer in [{N_MIN}, {N_MAX}], "
                             f"got {n!r}")
    return n


def _link_geometry(n: int, prm: Mapping) -> tuple:
    """Length, mass and centroidal in-plane inertia of one link."""
    L = prm["total_length"] / n
    m = prm["total_mass"] / n
    r2 = m / (prm["density"] * math.pi * L)
    return L, m, m * (3 * r2 + L**2) / 12


def manipulator_expressions(n: int, q: ca.SX, qd: ca.SX, prm: Mapping) -> dict[str, ca.SX]:
    """Symbolic M(q), bias n(q, qd), fk k(q), J(q), Jdot qd; ``prm`` values may be SX."""
    n = _check_n(n)
    L, m, Ic = _link_geometry(n, prm)
    phi = ca.cumsum(q)
    c, s = ca.cos(phi), ca.sin(phi)
    joint = ca.SX.zeros(2, 1)
    M = ca.SX.zeros(n, n)
    V = ca.SX(0)
    for i in range(n):
        axis = ca.vertcat(c[i], s[i])
        com = joint + L / 2 * axis
        Jc = ca.jacobian(com, q)
        Jw = ca.horzcat(ca.SX.ones(1, i + 1), ca.SX.zeros(1, n - i - 1))
        M += m * ca.mtimes(Jc.T, Jc) + Ic * ca.mtimes(Jw.T, Jw)
        V += m * prm["gravity"] * com[1]
        joint = joint + L * axis
    Mqd = ca.mtimes(M, qd)
    kinetic = 0.5 * ca.dot(qd, Mqd)
    bias = (ca.mtimes(ca.jacobian(Mqd, q), qd) - ca.gradient(kinetic, q)
            + ca.gradient(V, q) + prm["viscosity"] * qd)
    J = ca.jacobian(joint, q)
    Jdot_qd = ca.mtimes(ca.jacobian(ca.mtimes(J, qd), q), qd)
    return {"M": M, "bias": bias, "fk": joint, "J": J, "Jdot_qd": Jdot_qd}


def _state_names(n: int) -> tuple[list[str], list[str]]:
    q = [f"q{i}" for i in range(1, n + 1)]
    return q + [f"d{name}" for name in q], [f"tau{i}" for i in range(1, n + 1)]


def planar_manipulator(n: int = 2, extra_params: dict | None = None, **params) -> Plant:
    """The n-link planar manipulator of Section 5.1 as a control-affine plant (eq. 50).

    ``n`` (2..10) is structural (a factory argument); ``total_length``, ``total_mass``,
    ``density``, ``gravity`` and ``viscosity`` (see :data:`MANIPULATOR_DEFAULTS`) are CasADi
    parameters. States q1..qn, dq1..dqn; controls tau1..taun (unbounded joint torques).
    Signals: hand_x, hand_y (k(q)), hand_vx, hand_vy (J qd).
    """
    n = _check_n(n)
    name = f"planar_manipulator_{n}"
    prm = merge_params(MANIPULATOR_DEFAULTS, params, extra_params, name)
    states, controls = _state_names(n)
    S = symbols(states, controls, prm)
    q, qd = S.x[:n], S.x[n:]
    e = manipulator_expressions(n, q, qd, {k: S[k] for k in MANIPULATOR_DEFAULTS})
    rhs = ca.solve(e["M"], ca.horzcat(-e["bias"], ca.SX.eye(n)))
    a = ca.vertcat(qd, rhs[:, 0])
    B = ca.vertcat(ca.SX.zeros(n, n), rhs[:, 1:])
    v = ca.mtimes(e["J"], qd)
    signals = {"hand_x": e["fk"][0], "hand_y": e["fk"][1], "hand_vx": v[0], "hand_vy": v[1]}
    return Plant(S, a, B, name=name, signals=signals)


@dataclass(frozen=True)
class ManipulatorFunctions:
    """Numeric CasADi Functions of one manipulator, parameters fixed at ``params``.

    ``M(q)``, ``bias(q, qd)``, ``fk(q)`` (2x1), ``J(q)`` (2xn), ``Jdot_qd(q, qd)`` (2x1) and
    ``all(q, qd) -> (M, bias, fk, J, Jdot_qd)``; use ``.map(N)`` (or :meth:`batch`) to
    evaluate on N columns at once.
    """

    n: int
    params: dict
    M: ca.Function
    bias: ca.Function
    fk: ca.Function
    J: ca.Function
    Jdot_qd: ca.Function
    all: ca.Function

    def batch(self, q, qd) -> dict:
        """All quantities on a batch: q, qd of shape (batch, n) -> arrays with leading batch.

        Returns M (batch, n, n), bias (batch, n), fk (batch, 2), J (batch, 2, n) and
        Jdot_qd (batch, 2).
        """
        q = np.atleast_2d(np.asarray(q, float))
        qd = np.atleast_2d(np.asarray(qd, float))
        if q.shape != qd.shape or q.shape[1] != self.n:
            raise DimensionError(f"ManipulatorFunctions.batch: expected q and qd of shape "
                                 f"(batch, {self.n}), got {q.shape} and {qd.shape}")
        N, n = q.shape[0], self.n
        out = self.all.map(N, "thread", 2)(q.T, qd.T)
        M, bias, fk, J, jd = (np.array(o, dtype=float) for o in out)
        return {"M": M.reshape(n, N, n, order="F").transpose(1, 0, 2),
                "bias": bias.T, "fk": fk.T, "Jdot_qd": jd.T,
                "J": J.reshape(2, N, n, order="F").transpose(1, 0, 2)}


def manipulator_functions(n: int = 2, **params) -> ManipulatorFunctions:
    """CasADi Functions M, bias, fk, J, Jdot_qd of the n-link manipulator (numeric params)."""
    n = _check_n(n)
    prm = merge_params(MANIPULATOR_DEFAULTS, params, None, f"planar_manipulator_{n}")
    q, qd = ca.SX.sym("q", n), ca.SX.sym("qd", n)
    e = manipulator_expressions(n, q, qd, prm)
    fns = {
        "M": ca.Function("M", [q], [e["M"]], ["q"], ["M"]),
        "bias": ca.Function("bias", [q, qd], [e["bias"]], ["q", "qd"], ["bias"]),
        "fk": ca.Function("fk", [q], [e["fk"]], ["q"], ["p"]),
        "J": ca.Function("J", [q], [e["J"]], ["q"], ["J"]),
        "Jdot_qd": ca.Function("Jdot_qd", [q, qd], [e["Jdot_qd"]], ["q", "qd"], ["Jdot_qd"]),
    }
    names = ["M", "bias", "fk", "J", "Jdot_qd"]
    fns["all"] = ca.Function("manipulator", [q, qd], [e[k] for k in names], ["q", "qd"], names)
    return ManipulatorFunctions(n=n, params=prm, **fns)
