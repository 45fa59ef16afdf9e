"""Plants from bioMod files (biorbd): a skeleton with Hill-type muscles and first-order
activation dynamics, control-affine in the excitations as in the paper's Section 5.2:

    x = [q; qd; a],   u = excitations in [0, 1],
    qdd = FD(q, qd, tau_m(a, q, qd) - D qd),     ad = (u - a) / tau,
    a(x) = [qd; qdd; -a / tau],   B(x) = [0; 0; I / tau]   (constant).

FD is biorbd's forward dynamics and tau_m its muscle joint torques (``muscularJointTorque``:
muscle forces from the activations, lengths and velocities, times the moment arms of the
muscle paths). biorbd_casadi builds them as MX; hocp expands them to SX. A bioMod without
muscles gives u = the generalised forces, a(x) = [qd; FD(q, qd, -D qd)] and
B(x) = [0; dFD/dtau] (FD is affine in tau).

Names: states ``q_<dof>``, ``dq_<dof>`` (biorbd's degree-of-freedom names, e.g.
``upperarm_RotZ``) and ``a_<muscle>``, controls ``u_<muscle>`` (or ``tau_<dof>``),
signals ``<marker>_x``, ``_y``, ``_z`` and ``<marker>_vx``, ``_vy``, ``_vz`` for every
marker. State bounds: the bioMod's ``rangesQ`` / ``rangesQdot`` (biorbd's defaults where the
file gives none) and [0, 1] for activations. Units (``plant.units``): from biorbd's degree-of-
freedom names, ``..._Rot[XYZ]`` rad, rad/s (generalised force N m), ``..._Trans[XYZ]`` m, m/s
(N); activations and excitations 0-1; markers m, m/s.

The file is untrusted: it is read once by :func:`~hocp.plants.modelfile.read_model_text`,
keywords that make biorbd open other files (``meshfile``, ``mesh_folder_prefix``) are
refused, and biorbd parses a private copy of the checked text.
"""
from __future__ import annotations

import locale
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np

from ..errors import DimensionError
from ..model import symbols
from .basic import merge_params
from .modelfile import ModelFileError, ModelPlant, import_optional, read_model_text, signal_prefix

__all__ = ["from_biomod", "biomod_functions", "BiomodFunctions", "DEFAULT_TAU", "FORBIDDEN_KEYWORDS"]

DEFAULT_TAU = 0.05            # s, activation time constant (the paper's model, Section 5.2)
FORBIDDEN_KEYWORDS = ("meshfile", "mesh_folder_prefix")


def _checked_text(path) -> str:
    text = read_model_text(path)
    if "\x00" in text:
        raise ModelFileError(path, "path", "the bioMod contains a NUL character")
    for kw in FORBIDDEN_KEYWORDS:
        m = re.search(rf"(?i)(?<![\w]){kw}(?![\w])", text)
        if m:
            line = text.count("\n", 0, m.start()) + 1
            raise ModelFileError(path, "path", f"line {line}: {kw!r} (a reference to another file) is "
                                 "not allowed in a bioMod read by hocp; remove it (meshes only draw the model)")
    if not re.search(r"(?i)\bsegment\b", text):
        raise ModelFileError(path, "path", "not a bioMod: no segment is declared")
    return text


def _model(path):
    """biorbd_casadi's Model of the checked text (parsed from a private copy)."""
    brc = import_optional("biorbd_casadi", "biorbd-casadi", "plants from bioMod files (from_biomod)")
    text = _checked_text(path)
    saved = locale.setlocale(locale.LC_ALL)      # biorbd's reader sets LC_ALL to "C" and keeps it,
    with tempfile.TemporaryDirectory(prefix="hocp-biomod-") as tmp:   # which would make Python's
        copy = Path(tmp) / "model.bioMod"                            # default text encoding ASCII
        copy.write_text(text, encoding="utf-8")
        try:
            model = brc.Model(str(copy))
        except Exception as exc:  # noqa: BLE001 - biorbd raises RuntimeError with its message
            msg = str(exc).replace(str(copy), Path(path).name)
            raise ModelFileError(path, "path", f"biorbd could not read the model: {msg}"[:400]) from None
        finally:
            locale.setlocale(locale.LC_ALL, saved)
    if model.nbQ() == 0:
        raise ModelFileError(path, "path", "the bioMod has no degree of freedom")
    if model.nbQ() != model.nbQdot():
        raise ModelFileError(path, "path", "quaternion joints (nbQ != nbQdot) are not supported")
    return brc, model


def _names(model) -> tuple[list[str], list[str], list[str]]:
    dofs = [signal_prefix(s.to_string()) for s in model.nameDof()]
    muscles = [signal_prefix(s.to_string()) for s in model.muscleNames()]
    markers = [signal_prefix(s.to_string()) for s in model.markerNames()]
    for kind, names in (("degree of freedom", dofs), ("muscle", muscles), ("marker", markers)):
        if len(set(names)) != len(names):
            raise ModelFileError("", "path", f"two {kind} names are equal once made identifiers: {names}")
    return dofs, muscles, markers


def _ranges(model) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [], []
    for getter in ("QRanges", "QdotRanges"):
        vals = [(r.min(), r.max()) for seg in model.segments() for r in getattr(seg, getter)()]
        lo += [v[0] for v in vals]
        hi += [v[1] for v in vals]
    return np.array(lo, float), np.array(hi, float)


def _damping(damping, n: int) -> np.ndarray:
    if damping is None:
        return np.zeros((n, n))
    D = np.asarray(damping, float)
    if D.ndim == 0 or D.size == 1:
        D = float(D.reshape(-1)[0]) * np.eye(n)
    elif D.ndim == 1 and D.size == n:
        D = np.diag(D)
    if D.shape != (n, n) or not np.isfinite(D).all():
        raise DimensionError(f"from_biomod damping: expected a number, {n} numbers or a {n} x {n} "
                             f"matrix, got {damping!r}"[:200])
    return D


def _mx_dynamics(model, nq: int, nm: int) -> tuple[ca.Function, ca.Function]:
    """(q, qd, act, tau_extra) -> (qdd, tau_muscle) and q -> marker positions, expanded to SX."""
    q, qd = ca.MX.sym("q", nq), ca.MX.sym("qd", nq)
    act, tau_x = ca.MX.sym("act", nm), ca.MX.sym("tau", nq)
    if nm:
        states = model.stateSet()
        for k, s in enumerate(states):
            s.setActivation(act[k])
        tau_m = model.muscularJointTorque(states, q, qd).to_mx()
    else:
        tau_m = ca.MX.zeros(nq)
    qdd = model.ForwardDynamics(q, qd, tau_m + tau_x).to_mx()
    dyn = ca.Function("biomod_dynamics", [q, qd, act, tau_x], [qdd, tau_m]).expand()
    marks = [m.to_mx() for m in model.markers(q)]
    mk = ca.Function("biomod_markers", [q], [ca.horzcat(*marks) if marks else ca.MX.zeros(3, 0)]).expand()
    return dyn, mk


def from_biomod(path: str | Path, *, tau: float = DEFAULT_TAU, damping=None,
                markers: Sequence[str] | None = None, name: str | None = None,
                extra_params: dict | None = None) -> ModelPlant:
    """A bioMod skeleton with its muscles as a control-affine plant in the excitations.

    ``tau``: activation time constant (s), one for every muscle (one constant keeps the
    plant control affine); ``damping``: joint viscosity D (N m s/rad: a number, one per
    degree of freedom, or a matrix), added as -D qd; ``markers``: the markers that become
    signals (default all). Raises :class:`ModelFileError` and, without ``hocp[models]``,
    :class:`MissingDependencyError`.
    """
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not np.isfinite(tau) or tau <= 0:
        raise DimensionError(f"from_biomod tau: expected a time constant > 0, got {tau!r}")
    _, model = _model(path)
    nq, nm = model.nbQ(), model.nbMuscles()
    dofs, muscles, marker_names = _names(model)
    chosen = _chosen_markers(markers, marker_names, path)
    D = _damping(damping, nq)
    states = [f"q_{d}" for d in dofs] + [f"dq_{d}" for d in dofs] + [f"a_{m}" for m in muscles]
    controls = [f"u_{m}" for m in muscles] if nm else [f"tau_{d}" for d in dofs]
    sym = symbols(states, controls, merge_params({}, {}, extra_params, "biomod"))
    dyn, mk = _mx_dynamics(model, nq, nm)
    q, qd, act = sym.x[:nq], sym.x[nq:2 * nq], sym.x[2 * nq:]
    tau_d = -ca.mtimes(ca.SX(D), qd)
    if nm:
        qdd = dyn(q, qd, act, tau_d)[0]
        a = ca.vertcat(qd, qdd, -act / tau)
        B = ca.vertcat(ca.SX.zeros(2 * nq, nm), ca.SX.eye(nm) / tau)
        u_lb, u_ub = np.zeros(nm), np.ones(nm)
    else:
        t = ca.SX.sym("t_gen", nq)
        qdd_t = dyn(q, qd, act, tau_d + t)[0]
        a = ca.substitute(qdd_t, t, ca.SX.zeros(nq))
        a = ca.vertcat(qd, a)
        B = ca.vertcat(ca.SX.zeros(nq, nq), ca.jacobian(qdd_t, t))
        u_lb = u_ub = None
    x_lb, x_ub = _ranges(model)
    signals = _marker_signals(mk(q), q, qd, marker_names, chosen)
    return ModelPlant(sym, a, B, u_lb=u_lb, u_ub=u_ub, name=name or Path(path).stem, signals=signals,
                      x_lb=np.r_[x_lb, np.zeros(nm)], x_ub=np.r_[x_ub, np.ones(nm)],
                      source=str(path), joints=tuple(dofs), units=_units(dofs, muscles, signals))


#: biorbd names a degree of freedom SEGMENT_RotX ... SEGMENT_TransZ
_DOF_KIND = re.compile(r"_(Rot|Trans)[XYZ]$")


def _units(dofs: list[str], muscles: list[str], signals: dict) -> dict[str, str]:
    out = {}
    for d in dofs:
        kind = _DOF_KIND.search(d)
        if kind:
            rot = kind.group(1) == "Rot"
            out.update({f"q_{d}": "rad" if rot else "m", f"dq_{d}": "rad/s" if rot else "m/s"})
            if not muscles:
                out[f"tau_{d}"] = "N m" if rot else "N"
    out.update({f"a_{m}": "activation, 0-1" for m in muscles})
    out.update({f"u_{m}": "excitation, 0-1" for m in muscles})
    out.update({s: "m/s" if s.rsplit("_", 1)[-1].startswith("v") else "m" for s in signals})
    return out


def _chosen_markers(markers, names: list[str], path) -> list[str]:
    if markers is None:
        return list(names)
    if isinstance(markers, str) or not all(isinstance(m, str) for m in markers):
        raise ModelFileError(path, "markers", "expected a list of marker names")
    for m in markers:
        if m not in names:
            raise ModelFileError(path, "markers", f"unknown marker {m!r}; markers: {', '.join(names) or '(none)'}")
    return list(markers)


def _marker_signals(P: ca.SX, q: ca.SX, qd: ca.SX, names: list[str], chosen: list[str]) -> dict:
    out = {}
    for name in chosen:
        p = P[:, names.index(name)]
        v = ca.mtimes(ca.jacobian(p, q), qd)
        out.update({f"{name}_{c}": p[i] for i, c in enumerate("xyz")})
        out.update({f"{name}_v{c}": v[i] for i, c in enumerate("xyz")})
    return out


@dataclass(frozen=True)
class BiomodFunctions:
    """SX Functions of a bioMod model (damping not included): ``qdd(q, qd, act, tau)`` (forward
    dynamics with the muscle torques of activations ``act`` plus ``tau``),
    ``tau_muscle(q, qd, act)`` and ``markers(q)`` (3 x n_markers)."""

    dofs: tuple[str, ...]
    muscles: tuple[str, ...]
    markers: tuple[str, ...]
    qdd: ca.Function
    tau_muscle: ca.Function
    marker_positions: ca.Function


def biomod_functions(path: str | Path) -> BiomodFunctions:
    """biorbd_casadi's forward dynamics, muscle torques and markers, expanded to SX."""
    _, model = _model(path)
    nq, nm = model.nbQ(), model.nbMuscles()
    dofs, muscles, markers = _names(model)
    dyn, mk = _mx_dynamics(model, nq, nm)
    q, qd, act, t = ca.SX.sym("q", nq), ca.SX.sym("qd", nq), ca.SX.sym("act", nm), ca.SX.sym("tau", nq)
    qdd, tm = dyn(q, qd, act, t)
    return BiomodFunctions(tuple(dofs), tuple(muscles), tuple(markers),
                           ca.Function("qdd", [q, qd, act, t], [qdd], ["q", "qd", "act", "tau"], ["qdd"]),
                           ca.Function("tau_muscle", [q, qd, act], [tm], ["q", "qd", "act"], ["tau"]),
                           ca.Function("markers", [q], [mk(q)], ["q"], ["markers"]))
