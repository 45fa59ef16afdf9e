"""Six-muscle planar human arm of the paper's Section 5.2 (Figure 6), docs/plants.md, human_arm.

Skeleton (Li & Todorov 2004; horizontal plane, no gravity):

    M(q) qdd + C(q, qd) + B_v qd = tau,
    M = [[a1 + 2 a2 cos q2, a3 + a2 cos q2], [a3 + a2 cos q2, a3]],
    C = a2 sin q2 [-qd2 (2 qd1 + qd2), qd1^2],  a1 = I1 + I2 + m2 l1^2, a2 = m2 l1 s2, a3 = I2.

Muscles SF, SX, EF, EX, BF, BX (shoulder / elbow / biarticular flexor / extensor), Virtual
Muscle tension (Brown, Cheng & Loeb fits), l normalised length, v normalised velocity:

    T = A(a, l) (F_L(l) F_V(l, v) + F_P(l)) * force_per_area * PCSA     (passive_inside)
    T = (A(a, l) F_L(l) F_V(l, v) + F_P(l)) * force_per_area * PCSA     (passive outside)
    A = 1 - exp(-(a / (a_f N_f))^N_f),  N_f = n_f0 + n_f1 (1/l - 1)
    F_L = exp(-|(l^fl_beta - 1) / fl_omega|^fl_rho)
    F_V = (vmax - v) / (vmax + (cv0 + cv1 l) v)             v <= 0
        = (bv - (av0 + av1 l + av2 l^2) v) / (bv + v)        v > 0
    F_P = fp_c exp(fp_k0 - fp_k1 l)

Moment arms m_ij(q_j) = a + b cos(c q_j) (metres, flexors positive), tau = m(q) T.
Muscle length: the length change is minus the integral of the moment arms,
dL_i(q) = -sum_j (a_ij q_j + b_ij / c_ij sin(c_ij q_j)), mapped linearly onto the range
[lmin_i, lmax_i] of docs/plants.md between the postures q = (0, 0) and q = (pi, pi):
l_i = l_i(0) + beta_i dL_i(q) with beta_i = (lmax_i - lmin_i) / |dL_i(pi, pi)| and
l_i(0) = lmax_i for a muscle that shortens from (0, 0) to (pi, pi) (the flexors), lmin_i
otherwise. The velocity is the same map's slope applied to the length rate:
v_i = -beta_i sum_j m_ij(q_j) qd_j (negative when shortening).

Activation: ad = (u - a) / tau with one tau (control-affine), u in [0, 1]. So
x = [q1, q2, dq1, dq2, a_SF, .., a_BX], a(x) = [qd; M^-1 (m T - C - B_v qd); -a/tau],
B = [0; 0; I/tau] is constant.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import casadi as ca
import numpy as np

from ..model import Plant, symbols
from .basic import merge_params

__all__ = ["human_arm", "arm_functions", "ArmFunctions", "MUSCLES", "ARM_DEFAULTS",
           "force_length", "force_velocity", "passive_force", "activation_factor",
           "tension", "moment_arms", "muscle_lengths", "muscle_velocities", "arm_inertia",
           "muscle_model_data", "muscle_model_figure"]

MUSCLES = ("SF", "SX", "EF", "EX", "BF", "BX")
ARM_STATES = ("q1", "q2", "dq1", "dq2") + tuple(f"a_{m}" for m in MUSCLES)
ARM_CONTROLS = tuple(f"u_{m}" for m in MUSCLES)

_SKELETON = {"l1": 0.30, "l2": 0.33, "s2": 0.16, "I1": 0.025, "I2": 0.045,
             "m2": 1.0,             # kg; 1.1 in ports citing Li's 2006 thesis
             "visc_11": 0.05, "visc_12": 0.025, "visc_22": 0.05, "tau_act": 0.05}
_PCSA = {"SF": 22.0, "SX": 12.0, "EF": 18.0, "EX": 14.0, "BF": 5.0, "BX": 10.0}   # cm^2
_RANGE = {"SF": (0.7, 1.2), "SX": (0.7, 1.1), "EF": (0.6, 1.1), "EX": (0.8, 1.25),
          "BF": (0.6, 1.1), "BX": (0.85, 1.2)}
# (shoulder a, b, c), (elbow a, b, c); c is unused where b = 0 (kept at 1.9)
_ARMS = {"SF": ((0.040, -0.008, 1.9), (0.0, 0.0, 1.9)),
         "SX": ((-0.042, 0.0, 1.9), (0.0, 0.0, 1.9)),
         "EF": ((0.0, 0.0, 1.9), (0.030, -0.011, 1.9)),
         "EX": ((0.0, 0.0, 1.9), (-0.019, 0.0, 1.9)),
         "BF": ((0.030, -0.011, 1.9), (0.032, -0.010, 1.9)),
         "BX": ((-0.039, 0.0, 1.9), (-0.022, 0.0, 1.9))}
_VIRTUAL_MUSCLE = {"force_per_area": 31.8,          # N/cm^2
                   "a_f": 0.56, "n_f0": 2.11, "n_f1": 4.16,
                   "fl_beta": 1.93, "fl_omega": 1.03, "fl_rho": 1.87,
                   "fv_vmax": -5.72, "fv_cv0": 1.38, "fv_cv1": 2.09,
                   "fv_av0": -3.12, "fv_av1": 4.21, "fv_av2": -2.67, "fv_bv": 0.62,
                   "fp_c": -0.02, "fp_k0": 13.8, "fp_k1": 18.7}


def _defaults() -> dict[str, float]:
    d = dict(_SKELETON)
    for m in MUSCLES:
        d[f"pcsa_{m}"] = _PCSA[m]
        d[f"lmin_{m}"], d[f"lmax_{m}"] = _RANGE[m]
        for joint, coeffs in zip(("sh", "el"), _ARMS[m]):
            for letter, val in zip("abc", coeffs):
                d[f"m{letter}_{joint}_{m}"] = val
    d.update(_VIRTUAL_MUSCLE)
    return d


#: Every number of docs/plants.md, human_arm, by parameter name (all CasADi parameters).
ARM_DEFAULTS: dict[str, float] = _defaults()


def force_length(l, P: Mapping):
    """F_L(l) = exp(-|(l^beta - 1) / omega|^rho); F_L(1) = 1."""
    return ca.exp(-ca.fabs((l ** P["fl_beta"] - 1) / P["fl_omega"]) ** P["fl_rho"])


def force_velocity(l, v, P: Mapping):
    """F_V(l, v), shortening (v <= 0) and lengthening (v > 0) branches; F_V(l, 0) = 1."""
    short = (P["fv_vmax"] - v) / (P["fv_vmax"] + (P["fv_cv0"] + P["fv_cv1"] * l) * v)
    lengthen = ((P["fv_bv"] - (P["fv_av0"] + P["fv_av1"] * l + P["fv_av2"] * l**2) * v)
                / (P["fv_bv"] + v))
    return ca.if_else(v <= 0, short, lengthen)


def passive_force(l, P: Mapping):
    """F_P(l) = fp_c exp(fp_k0 - fp_k1 l): negative (resists compression) at short l."""
    return P["fp_c"] * ca.exp(P["fp_k0"] - P["fp_k1"] * l)


def activation_factor(a, l, P: Mapping):
    """A(a, l) = 1 - exp(-(a / (a_f N_f(l)))^N_f(l)) for a > 0, and 0 for a <= 0.

    The branch keeps the derivatives finite at a = 0: d(a^N_f)/dN_f = a^N_f log(a) would
    be 0 * -inf there (casadi's if_else drops the unselected branch's NaN).
    """
    Nf = P["n_f0"] + P["n_f1"] * (1 / l - 1)
    return ca.if_else(a > 0, 1 - ca.exp(-(a / (P["a_f"] * Nf)) ** Nf), 0)


def tension(a, l, v, P: Mapping, pcsa, passive_inside: bool = True):
    """Muscle tension in N (elementwise on vectors a, l, v, pcsa)."""
    A = activation_factor(a, l, P)
    active = force_length(l, P) * force_velocity(l, v, P)
    fp = passive_force(l, P)
    scaled = A * (active + fp) if passive_inside else A * active + fp
    return scaled * P["force_per_area"] * pcsa


def _coeffs(P: Mapping, m: str, joint: str) -> tuple:
    return tuple(P[f"m{letter}_{joint}_{m}"] for letter in "abc")


def moment_arms(q, P: Mapping) -> ca.SX:
    """2 x 6 moment-arm matrix m(q): row 0 shoulder, row 1 elbow, flexors positive."""
    cols = []
    for m in MUSCLES:
        col = [a + b * ca.cos(c * q[j]) for j, (a, b, c) in
               enumerate((_coeffs(P, m, "sh"), _coeffs(P, m, "el")))]
        cols.append(ca.vertcat(*col))
    return ca.horzcat(*cols)


def _excursion(q, P: Mapping, m: str):
    """dL(q) = -sum_j integral_0^{q_j} m_j, the muscle-length change from q = (0, 0)."""
    out = 0
    for j, (a, b, c) in enumerate((_coeffs(P, m, "sh"), _coeffs(P, m, "el"))):
        out = out - (a * q[j] + b / c * ca.sin(c * q[j]))
    return out


def _length_map(P: Mapping, m: str) -> tuple:
    """(l(0), beta) of the linear map l = l(0) + beta dL(q) for muscle m."""
    span = _excursion([np.pi, np.pi], P, m)
    lmin, lmax = P[f"lmin_{m}"], P[f"lmax_{m}"]
    beta = (lmax - lmin) / ca.fabs(span)
    return ca.if_else(span < 0, lmax, lmin), beta


def muscle_lengths(q, P: Mapping) -> ca.SX:
    """Normalised lengths l(q) (6x1) by the linear map of the module docstring."""
    out = []
    for m in MUSCLES:
        l0, beta = _length_map(P, m)
        out.append(l0 + beta * _excursion(q, P, m))
    return ca.vertcat(*out)


def muscle_velocities(q, qd, P: Mapping) -> ca.SX:
    """Normalised velocities v = -beta m(q)^T qd (6x1), in optimal lengths per second."""
    arms = moment_arms(q, P)
    return ca.vertcat(*[-_length_map(P, m)[1] * ca.dot(arms[:, i], qd)
                        for i, m in enumerate(MUSCLES)])


def arm_inertia(q, P: Mapping) -> ca.SX:
    """Skeleton M(q) of the module docstring."""
    a1 = P["I1"] + P["I2"] + P["m2"] * P["l1"] ** 2
    a2, a3 = P["m2"] * P["l1"] * P["s2"], P["I2"]
    c2 = ca.cos(q[1])
    return ca.blockcat([[a1 + 2 * a2 * c2, a3 + a2 * c2], [a3 + a2 * c2, a3]])


def _skeleton_bias(q, qd, P: Mapping) -> ca.SX:
    """C(q, qd) + B_v qd."""
    a2 = P["m2"] * P["l1"] * P["s2"]
    C = a2 * ca.sin(q[1]) * ca.vertcat(-qd[1] * (2 * qd[0] + qd[1]), qd[0] ** 2)
    Bv = ca.blockcat([[P["visc_11"], P["visc_12"]], [P["visc_12"], P["visc_22"]]])
    return C + ca.mtimes(Bv, qd)


def _joint_torque(q, qd, act, P: Mapping, passive_inside: bool) -> ca.SX:
    pcsa = ca.vertcat(*[P[f"pcsa_{m}"] for m in MUSCLES])
    T = tension(act, muscle_lengths(q, P), muscle_velocities(q, qd, P), P, pcsa,
                passive_inside)
    return ca.mtimes(moment_arms(q, P), T)


def _hand(q, qd, P: Mapping) -> dict:
    x = P["l1"] * ca.cos(q[0]) + P["l2"] * ca.cos(q[0] + q[1])
    y = P["l1"] * ca.sin(q[0]) + P["l2"] * ca.sin(q[0] + q[1])
    J = ca.jacobian(ca.vertcat(x, y), q)
    v = ca.mtimes(J, qd)
    return {"hand_x": x, "hand_y": y, "hand_vx": v[0], "hand_vy": v[1]}


def human_arm(extra_params: dict | None = None, *, passive_inside: bool = True,
              **params) -> Plant:
    """The Section 5.2 arm: 10 states, 6 muscle controls u_SF..u_BX in [0, 1].

    Every number of docs/plants.md, human_arm is a CasADi parameter with the documented default (see
    :data:`ARM_DEFAULTS`). ``passive_inside`` (factory argument, default True, the common
    reading) puts F_P inside A(a, l); False adds F_P outside. Signals: hand_x, hand_y,
    hand_vx, hand_vy (shoulder at the origin).
    """
    if not isinstance(passive_inside, bool):
        raise TypeError(f"human_arm: passive_inside must be True or False, "
                        f"got {passive_inside!r}")
    inside = passive_inside
    prm = merge_params(ARM_DEFAULTS, params, extra_params, "human_arm")
    S = symbols(ARM_STATES, ARM_CONTROLS, prm)
    P = {k: S[k] for k in ARM_DEFAULTS}
    q, qd, act = S.x[0:2], S.x[2:4], S.x[4:10]
    rhs = _joint_torque(q, qd, act, P, inside) - _skeleton_bias(q, qd, P)
    a = ca.vertcat(qd, ca.solve(arm_inertia(q, P), rhs), -act / P["tau_act"])
    B = ca.vertcat(ca.SX.zeros(4, 6), ca.SX.eye(6) / P["tau_act"])
    name = "human_arm" if inside else "human_arm_passive_outside"
    return Plant(S, a, B, u_lb=0.0, u_ub=1.0, name=name, signals=_hand(q, qd, P))


@dataclass(frozen=True)
class ArmFunctions:
    """Numeric CasADi Functions of the arm at fixed parameters (for tests and analysis)."""

    params: dict
    lengths: ca.Function        # q -> l (6)
    velocities: ca.Function     # q, qd -> v (6)
    moment_arms: ca.Function    # q -> 2 x 6
    tension: ca.Function        # a, l, v (6 each) -> T (6), N
    torque: ca.Function         # q, qd, a -> tau (2), muscles only
    M: ca.Function              # q -> 2 x 2
    bias: ca.Function           # q, qd -> C + B_v qd
    F_L: ca.Function            # l -> F_L (scalar)
    F_V: ca.Function            # l, v -> F_V
    F_P: ca.Function            # l -> F_P
    A: ca.Function              # a, l -> A


def arm_functions(passive_inside: bool = True, **params) -> ArmFunctions:
    """CasADi Functions of the arm's parts with numeric parameters."""
    P = merge_params(ARM_DEFAULTS, params, None, "human_arm")
    q, qd = ca.SX.sym("q", 2), ca.SX.sym("qd", 2)
    a6, l6, v6 = ca.SX.sym("a", 6), ca.SX.sym("l", 6), ca.SX.sym("v", 6)
    a, l, v = ca.SX.sym("a"), ca.SX.sym("l"), ca.SX.sym("v")
    pcsa = ca.DM([P[f"pcsa_{m}"] for m in MUSCLES])
    F = ca.Function
    return ArmFunctions(
        params=P,
        lengths=F("lengths", [q], [muscle_lengths(q, P)]),
        velocities=F("velocities", [q, qd], [muscle_velocities(q, qd, P)]),
        moment_arms=F("moment_arms", [q], [moment_arms(q, P)]),
        tension=F("tension", [a6, l6, v6], [tension(a6, l6, v6, P, pcsa, passive_inside)]),
        torque=F("torque", [q, qd, a6], [_joint_torque(q, qd, a6, P, passive_inside)]),
        M=F("M", [q], [arm_inertia(q, P)]),
        bias=F("bias", [q, qd], [_skeleton_bias(q, qd, P)]),
        F_L=F("F_L", [l], [force_length(l, P)]),
        F_V=F("F_V", [l, v], [force_velocity(l, v, P)]),
        F_P=F("F_P", [l], [passive_force(l, P)]),
        A=F("A", [a, l], [activation_factor(a, l, P)]),
    )


def muscle_model_data(l=None, v=None, angles=None, passive_inside: bool = True, **params) -> dict:
    """The curves of Figure 6(a) as arrays.

    ``tension``: T / (force_per_area PCSA) at full activation a = 1 on the grid ``l`` x ``v``
    (normalised length and velocity; the same for every muscle, since only PCSA differs);
    ``moment_arms``: m_ij(theta) in metres for joint j in (shoulder, elbow) and each muscle
    over ``angles`` (a moment arm depends only on its own joint's angle). Defaults: l in
    [0.5, 1.3], v in [-2, 2] optimal lengths per second, angles in [0, pi].
    """
    P = merge_params(ARM_DEFAULTS, params, None, "human_arm")
    l = np.linspace(0.5, 1.3, 81) if l is None else np.asarray(l, float)
    v = np.linspace(-2.0, 2.0, 81) if v is None else np.asarray(v, float)
    angles = np.linspace(0.0, np.pi, 91) if angles is None else np.asarray(angles, float)
    ls, vs = ca.SX.sym("l"), ca.SX.sym("v")
    T = ca.Function("T1", [ls, vs], [tension(1.0, ls, vs, P, 1.0, passive_inside) / P["force_per_area"]])
    L, V = np.meshgrid(l, v, indexing="ij")
    grid = np.array(T.map(L.size)(L.ravel()[None, :], V.ravel()[None, :]), float).reshape(L.shape)
    arms = np.zeros((2, len(MUSCLES), angles.size))
    for i, m in enumerate(MUSCLES):
        for j, joint in enumerate(("sh", "el")):
            a, b, c = _coeffs(P, m, joint)
            arms[j, i] = a + b * np.cos(c * angles)
    return {"l": l, "v": v, "tension": grid, "angles": angles, "moment_arms": arms,
            "muscles": MUSCLES}


def muscle_model_figure(data: dict | None = None):
    """Figure 6(a): the tension surface at a = 1 (filled contours over length and velocity)
    and the posture-dependent moment arms of the six muscles at shoulder and elbow."""
    import matplotlib.pyplot as plt

    d = muscle_model_data() if data is None else data
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), gridspec_kw={"width_ratios": [1.2, 1, 1]})
    cs = axes[0].contourf(d["l"], d["v"], d["tension"].T, levels=20, cmap="viridis")
    axes[0].contour(d["l"], d["v"], d["tension"].T, levels=[0.0], colors="w", linewidths=0.8)
    fig.colorbar(cs, ax=axes[0], label="T / (31.8 N/cm^2 PCSA), a = 1")
    axes[0].set_xlabel("normalised length l")
    axes[0].set_ylabel("normalised velocity v (L0/s)")
    axes[0].set_title("muscle tension (Virtual Muscle)", fontsize=9)
    deg = np.degrees(d["angles"])
    for j, (ax, joint) in enumerate(zip(axes[1:], ("shoulder", "elbow"))):
        for i, m in enumerate(d["muscles"]):
            if np.any(d["moment_arms"][j, i] != 0):
                ax.plot(deg, 100 * d["moment_arms"][j, i], label=m)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel(f"{joint} angle (deg)")
        ax.set_ylabel("moment arm (cm), flexors > 0")
        ax.set_title(f"{joint} moment arms", fontsize=9)
        ax.legend(fontsize=7, ncol=2)
    fig.suptitle("Figure 6(a): six-muscle arm model (parameters and sources: docs/plants.md, human_arm)", fontsize=10)
    fig.tight_layout()
    return fig
