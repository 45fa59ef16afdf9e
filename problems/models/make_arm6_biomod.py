"""Write arm6.bioMod: the paper's planar two-joint, six-muscle arm (Section 5.2) for biorbd.

Run from the repository root: ``python problems/models/make_arm6_biomod.py`` (about 20 s;
needs numpy and scipy only). The output is deterministic (fixed seed).

Skeleton (Li & Todorov 2004 as re-implemented publicly; every number in docs/plants.md):
l1 = 0.30 m, l2 = 0.33 m, forearm centre of mass s2 = 0.16 m from the elbow, forearm mass
m2 = 1.0 kg, inertias about the joint axes I1 = 0.025, I2 = 0.045 kg m^2. biorbd wants
centroidal inertias, so the upper arm gets m1 = 1.4 kg at s1 = 0.11 m (Li & Todorov's values;
they do not enter the planar dynamics, only I1 does) and Izz_c = I - m s^2.

Muscles are straight lines (biorbd computes lengths, velocities and moment arms from the
path geometry), so the paper's moment-arm curves m(q) = a + b cos(c q) cannot be matched
exactly: the attachment points (and, for the two biarticular muscles, one via point on the
upper arm) are fitted by least squares to those curves over the task workspace, q1 in
[0, 1.8] rad and q2 in [0.6, 2.6] rad, with every path at least 0.12-0.22 m long. Optimal
fibre length and tendon slack length are then set so that the normalised fibre length spans
the paper's range between the postures (0, 0) and (pi, pi) (flexors longest at (0, 0)).
Maximal isometric force = 31.8 N/cm^2 x PCSA.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

L1, L2, S1, S2, M1, M2, I1, I2 = 0.30, 0.33, 0.11, 0.16, 1.4, 1.0, 0.025, 0.045
FORCE_PER_AREA = 31.8                          # N/cm^2
#: muscle: (PCSA cm^2, shoulder (a, b, c) or None, elbow (a, b, c) or None, (lmin, lmax), flexor)
MUSCLES = {
    "SF": (22, (0.040, -0.008, 1.9), None, (0.70, 1.20), True),
    "SX": (12, (-0.042, 0.0, 1.9), None, (0.70, 1.10), False),
    "EF": (18, None, (0.030, -0.011, 1.9), (0.60, 1.10), True),
    "EX": (14, None, (-0.019, 0.0, 1.9), (0.80, 1.25), False),
    "BF": (5, (0.030, -0.011, 1.9), (0.032, -0.010, 1.9), (0.60, 1.10), True),
    "BX": (10, (-0.039, 0.0, 1.9), (-0.022, 0.0, 1.9), (0.85, 1.20), False),
}
Q1, Q2 = np.linspace(0.0, 1.8, 31), np.linspace(0.6, 2.6, 31)
ELBOW = np.array([L1, 0.0])


def crossing(O, I, q):
    """Moment arm (flexion positive, -dL/dq) and length of the line O (parent frame, joint
    at the origin) to I (child frame) at joint angles q."""
    c, s = np.cos(q), np.sin(q)
    RI = np.stack([c * I[0] - s * I[1], s * I[0] + c * I[1]])
    dRI = np.stack([-s * I[0] - c * I[1], c * I[0] - s * I[1]])
    d = O[:, None] - RI
    L = np.linalg.norm(d, axis=0)
    return (d * dRI).sum(0) / L, L


def arm(t, q):
    a, b, c = t
    return a + b * np.cos(c * q)


def _pen(v, low, w=0.5):
    return w * np.maximum(0.0, low - np.atleast_1d(v))


def residual(p, sh, el):
    if sh is not None and el is not None:           # O (base) -> V (upper arm) -> I (forearm)
        O, V, I = p[:2], p[2:4], p[4:]
        (ms, Ls), (me, Le) = crossing(O, V, Q1), crossing(V - ELBOW, I, Q2)
        return np.concatenate([ms - arm(sh, Q1), me - arm(el, Q2), _pen(Ls, 0.12), _pen(Le, 0.12),
                               _pen([np.linalg.norm(O), np.linalg.norm(I)], 0.04)])
    if sh is not None:                               # O (base) -> I (upper arm)
        m, L = crossing(p[:2], p[2:], Q1)
        return np.concatenate([m - arm(sh, Q1), _pen(L, 0.22), _pen([np.linalg.norm(p[:2]), np.linalg.norm(p[2:])], 0.04)])
    m, L = crossing(p[:2] - ELBOW, p[2:], Q2)        # O (upper arm) -> I (forearm)
    return np.concatenate([m - arm(el, Q2), _pen(L, 0.22),
                           _pen([np.linalg.norm(p[:2] - ELBOW), np.linalg.norm(p[2:])], 0.04)])


def fit(sh, el, rng, starts: int = 40):
    n = 6 if sh is not None and el is not None else 4
    best = None
    for _ in range(starts):
        r = least_squares(residual, rng.uniform(-0.3, 0.3, n), args=(sh, el), bounds=(-0.35, 0.35))
        if best is None or r.cost < best.cost:
            best = r
    k = len(Q1) * (2 if n == 6 else 1)
    return best.x, float(np.sqrt(np.mean(best.fun[:k] ** 2))), float(np.abs(best.fun[:k]).max())


def path_length(p, sh, el, q1, q2):
    if sh is not None and el is not None:
        return crossing(p[:2], p[2:4], np.array([q1]))[1][0] + crossing(p[2:4] - ELBOW, p[4:], np.array([q2]))[1][0]
    if sh is not None:
        return crossing(p[:2], p[2:], np.array([q1]))[1][0]
    return crossing(p[:2] - ELBOW, p[2:], np.array([q2]))[1][0]


def vec(v2) -> str:
    return f"{v2[0]:.6f} {v2[1]:.6f} 0"


def muscle_block(name, pcsa, p, sh, el, lrange, flexor, rms, mx) -> str:
    L0, Lpi = path_length(p, sh, el, 0.0, 0.0), path_length(p, sh, el, np.pi, np.pi)
    l_at0, l_atpi = (lrange[1], lrange[0]) if flexor else (lrange[0], lrange[1])
    l_opt = (L0 - Lpi) / (l_at0 - l_atpi)
    slack = L0 - l_at0 * l_opt
    if not (l_opt > 0 and slack > 0):
        raise RuntimeError(f"{name}: l_opt {l_opt:.4f}, tendon slack {slack:.4f} must be > 0")
    group = {True: "base_to_forearm", False: None}
    if sh is not None and el is not None:
        grp, origin, insertion = group[True], p[:2], p[4:]
    elif sh is not None:
        grp, origin, insertion = "base_to_upperarm", p[:2], p[2:]
    else:
        grp, origin, insertion = "upperarm_to_forearm", p[:2], p[2:]
    lines = [f"// {name}: PCSA {pcsa} cm^2; moment-arm fit r.m.s. {rms * 1e3:.2f} mm, max {mx * 1e3:.2f} mm",
             f"muscle {name}", "    type hilldegroote", f"    musclegroup {grp}",
             f"    originposition {vec(origin)}", f"    insertionposition {vec(insertion)}",
             f"    optimallength {l_opt:.6f}", f"    maximalforce {FORCE_PER_AREA * pcsa:.1f}",
             f"    tendonslacklength {slack:.6f}", "    pennationangle 0", "    maxvelocity 10",
             "endmuscle"]
    if sh is not None and el is not None:
        lines += [f"viapoint {name}_via", "    parent upperarm", f"    muscle {name}", f"    musclegroup {grp}",
                  f"    position {vec(p[2:4])}", "endviapoint"]
    return "\n".join(lines)


HEADER = """version 4
// arm6: the planar two-joint, six-muscle arm of Todorov, Li & Pan (2005), Section 5.2, for
// biorbd. Generated by problems/models/make_arm6_biomod.py (see its docstring and
// docs/plants.md for every number and its source). Horizontal plane: no gravity.
// Shoulder at the origin, q1 from the x axis, q2 the elbow angle (flexion positive).
// Joint viscosity is not part of bioMod: hocp adds it (from_biomod(damping=...)).
gravity 0 0 0

segment base
endsegment

segment upperarm
    parent base
    rotations z
    rangesQ -0.5236 3.1416      // -30 to 180 deg (approximate human shoulder range in this plane)
    mass {m1}
    com {s1} 0 0
    inertia
        {ixx1:.6f} 0 0
        0 {izz1:.6f} 0
        0 0 {izz1:.6f}
endsegment

segment forearm
    parent upperarm
    RTinMatrix 0
    RT 0 0 0 xyz {l1} 0 0
    rotations z
    rangesQ 0 2.7925         // 0 to 160 deg (approximate elbow flexion range)
    mass {m2}
    com {s2} 0 0
    inertia
        {ixx2:.6f} 0 0
        0 {izz2:.6f} 0
        0 0 {izz2:.6f}
endsegment

marker elbow
    parent upperarm
    position {l1} 0 0
endmarker

marker hand
    parent forearm
    position {l2} 0 0
endmarker

musclegroup base_to_upperarm
    OriginParent base
    InsertionParent upperarm
endmusclegroup

musclegroup upperarm_to_forearm
    OriginParent upperarm
    InsertionParent forearm
endmusclegroup

musclegroup base_to_forearm
    OriginParent base
    InsertionParent forearm
endmusclegroup
"""


def main() -> None:
    izz1, izz2 = I1 - M1 * S1**2, I2 - M2 * S2**2     # centroidal, about z
    text = HEADER.format(m1=M1, s1=S1, m2=M2, s2=S2, l1=L1, l2=L2, izz1=izz1, izz2=izz2,
                         ixx1=izz1 / 10, ixx2=izz2 / 10)
    rng = np.random.default_rng(2005)
    blocks = []
    for name, (pcsa, sh, el, lrange, flexor) in MUSCLES.items():
        p, rms, mx = fit(sh, el, rng)
        blocks.append(muscle_block(name, pcsa, p, sh, el, lrange, flexor, rms, mx))
        print(f"{name}: moment-arm r.m.s. error {rms * 1e3:.2f} mm, max {mx * 1e3:.2f} mm")
    out = Path(__file__).with_name("arm6.bioMod")
    out.write_text(text + "\n" + "\n\n".join(blocks) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
