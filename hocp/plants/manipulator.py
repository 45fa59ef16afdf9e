"""Planar n-link manipulators of the paper's Section 5.1 (Figure 4), n = 2..10.

Equations of motion (eq. 43) and first-order form (eq. 50):

    M(q) qdd + n(q, qd) = tau,
    a(x) = [qd; -M^-1 n],   B(x) = [0; M^-1],   x = [q; qd].

q are relative joint angles (q_1 from the x axis, q_i from link i-1); link i points along
phi_i = q_1 + ... + q_i. The links are equal uniform cylinders (docs/plants.md, planar_manipulator,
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
           "ManipulatorFunctions", "evaluate_batch", "MANIPULATOR_DEFAULTS", "N_MIN", "N_MAX",
           "HUMAN_JOINT_RANGES", "joint_range_bounds", "joint_range_violation", "two_link_ik"]

N_MIN, N_MAX = 2, 10

#: Defaults of docs/plants.md, planar_manipulator; every one is a CasADi parameter of the plant.
MANIPULATOR_DEFAULTS: dict[str, float] = {
    "total_length": 1.0,                     # m, end effector 1 m from the base (straight)
    "total_mass": 1.0,                       # kg, sum of the link masses
    "density": 1.0 / (math.pi * 0.05**2),    # kg/m^3: 1 m, 0.1 m diameter cylinder = 1 kg
    "gravity": 0.0,                          # m/s^2 along -y (9.81 for the reaching task)
    "viscosity": 0.0,                        # N m s/rad, joint viscous damping
}


#: Physiological ranges of the 2-link arm read as a human shoulder and elbow in the sagittal
#: plane, facing +x: q1 = -90 deg + shoulder flexion (q1 = -90 deg hangs down, 0 points forward,
#: +90 deg straight up), q2 = elbow flexion (0 = straight, positive q2 bends the forearm
#: counter-clockwise, as flexion does for a body facing +x). Values: the American Academy of
#: Orthopaedic Surgeons (AAOS) normal ranges as tabulated in C. C. Norkin and D. J. White,
#: "Measurement of Joint Motion: A Guide to Goniometry", 5th ed., F. A. Davis (2016),
#: Appendix A, Table A.1: shoulder flexion 0-180 deg, extension 0-60 deg; elbow flexion
#: 0-150 deg, extension 0 deg. Radians, (lower, upper) per joint.
HUMAN_JOINT_RANGES: dict[str, tuple[float, float]] = {
    "q1": (math.radians(-90.0 - 60.0), math.radians(-90.0 + 180.0)),   # shoulder: -150 .. 90 deg
    "q2": (0.0, math.radians(150.0)),                                   # elbow: 0 .. 150 deg
}


def joint_range_bounds(n: int = 2, ranges: Mapping[str, tuple[float, float]] | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """State bounds (x_lb, x_ub) over x = [q; qd] of an n-link arm: the joint ranges on the
    angles they name (default :data:`HUMAN_JOINT_RANGES`, defined for n = 2), velocities free.
    Pass them to :class:`hocp.optimal.OptimalControl` as ``x_lb=``, ``x_ub=``."""
    n = _check_n(n)
    ranges = HUMAN_JOINT_RANGES if ranges is None else ranges
    names = [f"q{i}" for i in range(1, n + 1)]
    unknown = set(ranges) - set(names)
    if unknown:
        raise DimensionError(f"joint ranges name {sorted(unknown)}; the {n}-link arm has {names}")
    lb, ub = np.full(2 * n, -np.inf), np.full(2 * n, np.inf)
    for i, name in enumerate(names):
        if name in ranges:
            lo, hi = (float(v) for v in ranges[name])
            if not lo < hi:
                raise DimensionError(f"joint range of {name}: expected lower < upper, got ({lo}, {hi})")
            lb[i], ub[i] = lo, hi
    return lb, ub


def joint_range_violation(q: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float:
    """Largest distance (rad) by which joint angles q (..., n) leave [lb, ub] (0 inside)."""
    q = np.asarray(q, float)
    n = q.shape[-1]
    return float(max(np.max(lb[:n] - q, initial=0.0), np.max(q - ub[:n], initial=0.0)))


def two_link_ik(p, link: float = 0.5) -> np.ndarray:
    """(q1, q2) of the equal-link 2-link arm (links of length ``link``) with the hand at p:
    the elbow-flexion solution, q2 in [0, pi], q1 in [-pi, pi); raises if p is out of reach."""
    x, y = (float(v) for v in p)
    c = (x * x + y * y - 2 * link**2) / (2 * link**2)
    if not -1.0 <= c <= 1.0:
        raise DimensionError(f"two_link_ik: hand position ({x:.3f}, {y:.3f}) m is out of the reach "
                             f"0 .. {2 * link} m")
    q2 = math.acos(c)
    q1 = math.atan2(y, x) - math.atan2(link * math.sin(q2), link * (1 + math.cos(q2)))
    return np.array([(q1 + math.pi) % (2 * math.pi) - math.pi, q2])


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


def _cross(a, b) -> ca.SX:
    """z component of the planar cross product a x b."""
    return a[0] * b[1] - a[1] * b[0]


def _chain_points(n: int, q: ca.SX, L) -> tuple[list, list]:
    """Unit link directions u_i and joint positions o_1..o_{n+1} (o_{n+1} is the hand)."""
    phi = ca.cumsum(q)
    axes = [ca.vertcat(ca.cos(phi[i]), ca.sin(phi[i])) for i in range(n)]
    joints = [ca.SX.zeros(2, 1)]
    for u in axes:
        joints.append(joints[-1] + L * u)
    return axes, joints


def _mass_matrix(n: int, coms: list, joints: list, m, Ic) -> ca.SX:
    """M_jk = sum_{i >= max(j,k)} m (c_i - o_j).(c_i - o_k) + I_c, from suffix sums."""
    M = ca.SX.zeros(n, n)
    S1, S2 = ca.SX.zeros(2, 1), ca.SX(0)
    for K in range(n - 1, -1, -1):          # suffix sums over links K..n-1
        S1, S2 = S1 + coms[K], S2 + ca.dot(coms[K], coms[K])
        cnt = n - K
        for j in range(K + 1):
            oj, oK = joints[j], joints[K]
            val = m * (S2 - ca.dot(S1, oj + oK) + cnt * ca.dot(oj, oK)) + cnt * Ic
            M[j, K] = val
            M[K, j] = val
    return M


def _bias_rnea(n: int, axes: list, qd: ca.SX, L, m, g, viscosity) -> ca.SX:
    """n(q, qd) by the planar recursive Newton-Euler algorithm with qdd = 0.

    Gravity enters as an upward acceleration g of the base; with qdd = 0 the angular
    accelerations vanish, so the links' rotational inertia does not appear.
    """
    omega = ca.cumsum(qd)
    acc = ca.vertcat(0, g)                  # acceleration of joint i's origin
    acc_com = []
    for i in range(n):
        centripetal = -omega[i] ** 2 * axes[i]
        acc_com.append(acc + L / 2 * centripetal)
        acc = acc + L * centripetal
    force, torque = ca.SX.zeros(2, 1), ca.SX(0)   # exerted on link i+1 by link i
    tau = [None] * n
    for i in range(n - 1, -1, -1):
        torque = (torque + _cross(L / 2 * axes[i], m * acc_com[i])
                  + _cross(L * axes[i], force))
        force = force + m * acc_com[i]
        tau[i] = torque
    return ca.vertcat(*tau) + viscosity * qd


def manipulator_expressions(n: int, q: ca.SX, qd: ca.SX, prm: Mapping) -> dict[str, ca.SX]:
    """Symbolic M(q), bias n(q, qd), fk k(q), J(q), Jdot qd; ``prm`` values may be SX.

    Closed forms: J[:, j] = perp(p - o_j) and Jdot qd = -L sum_i omega_i^2 u_i with
    omega_i = qd_1 + ... + qd_i the absolute angular velocity of link i.
    """
    n = _check_n(n)
    L, m, Ic = _link_geometry(n, prm)
    axes, joints = _chain_points(n, q, L)
    coms = [joints[i] + L / 2 * axes[i] for i in range(n)]
    hand = joints[n]
    J = ca.horzcat(*[ca.vertcat(-(hand[1] - o[1]), hand[0] - o[0]) for o in joints[:n]])
    omega = ca.cumsum(qd)
    Jdot_qd = -L * sum((omega[i] ** 2 * axes[i] for i in range(n)), ca.SX.zeros(2, 1))
    return {"M": _mass_matrix(n, coms, joints, m, Ic),
            "bias": _bias_rnea(n, axes, qd, L, m, prm["gravity"], prm["viscosity"]),
            "fk": hand, "J": J, "Jdot_qd": Jdot_qd}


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


#: columns per mapped evaluation; casadi's map construction cost grows with its width
CHUNK = 1024


def evaluate_batch(fn: ca.Function, inputs: list, chunk: int = CHUNK) -> list[np.ndarray]:
    """Evaluate ``fn`` (column-vector inputs) on a batch without DM conversions.

    ``inputs`` are arrays of shape (batch, n_i). Output k of shape (r, c) comes back as an
    array of shape (batch, c, r) (column-major blocks, i.e. the transpose of each sample's
    matrix; (batch, r) when c == 1). Evaluation uses a 2-thread map over ``chunk`` columns
    and casadi's buffer interface writing straight into numpy memory.
    """
    arrs = [np.ascontiguousarray(np.atleast_2d(np.asarray(a, dtype=float))) for a in inputs]
    N = arrs[0].shape[0]
    for i, a in enumerate(arrs):
        if a.shape != (N, fn.size1_in(i)) or fn.size2_in(i) != 1:
            raise DimensionError(f"{fn.name()}: input {i} expected shape (batch, "
                                 f"{fn.size1_in(i)}), got {a.shape}")
    shapes = [(fn.size2_out(k), fn.size1_out(k)) for k in range(fn.n_out())]
    outs = [np.empty((N,) + (sh if sh[0] > 1 else sh[1:])) for sh in shapes]
    fmap = fn.map(min(chunk, N), "thread", 2)
    buf, trigger = fmap.buffer()
    C = min(chunk, N)
    for start in range(0, N, C):
        stop = min(start + C, N)
        if stop - start == C:
            ins = [a[start:stop] for a in arrs]
            res = [o[start:stop] for o in outs]
        else:   # last, partial chunk: pad
            ins = [np.zeros((C,) + a.shape[1:]) for a in arrs]
            for a, b in zip(arrs, ins):
                b[:stop - start] = a[start:stop]
            res = [np.empty((C,) + o.shape[1:]) for o in outs]
        for i, a in enumerate(ins):
            buf.set_arg(i, memoryview(a))
        for k, o in enumerate(res):
            buf.set_res(k, memoryview(o))
        trigger()
        if stop - start != C:
            for o, r in zip(outs, res):
                o[start:stop] = r[:stop - start]
    return outs


@dataclass(frozen=True)
class ManipulatorFunctions:
    """Numeric CasADi Functions of one manipulator, parameters fixed at ``params``.

    ``M(q)``, ``bias(q, qd)``, ``fk(q)`` (2x1), ``J(q)`` (2xn), ``Jdot_qd(q, qd)`` (2x1) and
    ``all(q, qd) -> (M, bias, fk, J, Jdot_qd)``; use ``.map(N)`` for symbolic or numeric
    batch evaluation, or :meth:`batch` for numpy arrays with a leading batch axis.
    """

    n: int
    params: dict
    M: ca.Function
    bias: ca.Function
    fk: ca.Function
    J: ca.Function
    Jdot_qd: ca.Function
    all: ca.Function

    def batch(self, q, qd) -> dict[str, np.ndarray]:
        """All quantities on a batch: q, qd of shape (batch, n) -> arrays with leading batch.

        Returns M (batch, n, n), bias (batch, n), fk (batch, 2), J (batch, 2, n) and
        Jdot_qd (batch, 2).
        """
        q = np.atleast_2d(np.asarray(q, float))
        qd = np.atleast_2d(np.asarray(qd, float))
        if q.shape != qd.shape or q.shape[1] != self.n:
            raise DimensionError(f"ManipulatorFunctions.batch: expected q and qd of shape "
                                 f"(batch, {self.n}), got {q.shape} and {qd.shape}")
        M, bias, fk, J, jd = evaluate_batch(self.all, [q, qd])
        return {"M": M.transpose(0, 2, 1), "bias": bias, "fk": fk,
                "J": J.transpose(0, 2, 1), "Jdot_qd": jd}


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
