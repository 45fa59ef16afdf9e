"""Plants from URDF files: fixed-base serial or tree robots through adam-robotics' CasADi
backend (``adam.casadi.KinDynComputations``), as in the paper's eq. 43 and 50:

    (M(q) + I_a) qdd + h(q, qd) + D qd = S u,       x = [q; qd],
    a(x) = [qd; -M^-1 (h + D qd)],   B(x) = [0; M^-1 S].

h are adam's bias forces (Coriolis, centrifugal and gravity, its RNEA with the base at rest;
the joint rows of the floating-base quantities with the base transform I and base velocity
0), I_a the diagonal armature (reflected rotor inertia, not part of URDF; 0 by default),
D the diagonal joint viscous damping, S the actuator map (S = I: u are the joint
torques). M^-1 is never formed: a and B come from one ``casadi.solve(M, [-(h + D qd), S])``.
All expressions are SX (adam builds them from SX symbols).

Joints: the listed joints (revolute or continuous) are the states; every other moving joint
(revolute, continuous, prismatic, floating, planar) is held fixed at 0 by making it a fixed
joint in the text adam parses (a reduced model, as pinocchio's ``buildReducedModel`` at the
neutral configuration); ``<mimic>`` couplings are ignored. Listed prismatic joints are
refused (adam-robotics 0.5's CasADi backend builds a 12-row motion subspace for them and
slides them along the axis in the parent frame). The frame Jacobian is adam's where adam can
form it, else the CasADi Jacobian of the frame position (the same linear rows for a fixed
base: adam 0.5 cannot concatenate the Jacobian of a robot with exactly two joints). What
urdf_parser_py and adam print (``Unknown attribute "mu_coulomb"`` ...) is collected in
``plant.messages``, not printed (:func:`~hocp.plants.modelfile.captured_output`).

Names: states ``q_<joint>`` and ``dq_<joint>``, controls ``tau_<joint>`` (or the actuator
names), signals ``<frame>_x``, ``<frame>_y``, ``<frame>_z`` (the frame origin in the world
frame) and ``<frame>_vx``, ``<frame>_vy``, ``<frame>_vz`` (its velocity J qd, J the linear
rows of the frame Jacobian) and ``kinetic_energy`` (1/2 qd^T M qd: as a null-space potential
g, eq. 12, its qd-gradient gives the low level d = B^T grad g = qd, joint damping in the
redundant directions). Units (``plant.units``): rad, rad/s (the joints are revolute),
N m (the joint torques; actuator controls are left without one), m, m/s and J. Joint ranges and velocity limits become the state bounds
``plant.x_lb`` / ``plant.x_ub``; effort limits the control bounds (joint torques only).
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from ..errors import DimensionError
from ..model import symbols
from .basic import merge_params
from .manipulator import evaluate_batch
from .modelfile import (ModelFileError, ModelPlant, captured_output, import_optional, read_model_text,
                        signal_prefix)

__all__ = ["from_urdf", "urdf_functions", "UrdfFunctions", "UrdfJoint", "UrdfDescription", "parse_urdf",
           "reduced_urdf", "DEFAULT_GRAVITY"]

DEFAULT_GRAVITY = (0.0, 0.0, -9.81)       # m/s^2, world frame, z up
_MOVING = ("revolute", "continuous", "prismatic")
#: joint types an unlisted joint of is made fixed (held at q = 0, the identity for floating / planar)
_HELD = _MOVING + ("floating", "planar")
#: adam-robotics 0.5's CasADi backend gets prismatic joints wrong: a 12-row motion subspace
#: (M, h and J cannot be formed) and a translation along the axis in the parent frame
_UNSUPPORTED = {"prismatic": "adam-robotics 0.5's CasADi backend cannot form the dynamics of a "
                             "prismatic state (its motion subspace has 12 rows, and it slides along the "
                             "axis in the parent frame, not the joint frame); list revolute and continuous "
                             "joints only (unlisted prismatic joints are held fixed at 0)"}


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    type: str
    lower: float        # -inf / inf where the URDF gives no range (continuous joints)
    upper: float
    effort: float       # inf where not given
    velocity: float
    damping: float


@dataclass(frozen=True)
class UrdfDescription:
    """What hocp reads from a URDF itself (adam reads the rest): joints and frame names."""

    name: str
    joints: dict[str, UrdfJoint]
    links: tuple[str, ...]


def _float(el, attr: str, default: float, file, what: str) -> float:
    raw = el.get(attr) if el is not None else None
    if raw is None:
        return default
    try:
        v = float(raw)
    except ValueError:
        raise ModelFileError(file, "path", f"{what}: {attr}={raw!r} is not a number") from None
    if math.isnan(v):
        raise ModelFileError(file, "path", f"{what}: {attr} is NaN")
    return v


def _joint(el, file) -> UrdfJoint:
    name, typ = el.get("name"), el.get("type")
    if not name or not typ:
        raise ModelFileError(file, "path", "a <joint> without name or type")
    lim, dyn = el.find("limit"), el.find("dynamics")
    bounded = typ in ("revolute", "prismatic")
    lo = _float(lim, "lower", -math.inf if not bounded else 0.0, file, f"joint {name!r} limit")
    hi = _float(lim, "upper", math.inf if not bounded else 0.0, file, f"joint {name!r} limit")
    if bounded and lim is None:
        lo, hi = -math.inf, math.inf
    effort = _float(lim, "effort", math.inf, file, f"joint {name!r} limit")
    vel = _float(lim, "velocity", math.inf, file, f"joint {name!r} limit")
    effort = effort if effort > 0 else math.inf      # URDF: effort 0 is "not given"
    vel = vel if vel > 0 else math.inf
    if lo > hi:
        raise ModelFileError(file, "path", f"joint {name!r}: lower limit {lo} > upper {hi}")
    damping = _float(dyn, "damping", 0.0, file, f"joint {name!r} dynamics")
    return UrdfJoint(name, typ, lo, hi, effort, vel, damping)


def parse_urdf(text: str, file: str | Path = "<urdf>") -> UrdfDescription:
    """Joints (with limits and damping) and link names of a URDF document.

    Document type declarations are refused: URDF needs none, and entities are the XML
    routes to exponential expansion and to reading other files.
    """
    low = text[:200_000].lower()
    if "<!doctype" in low or "<!entity" in low:
        raise ModelFileError(file, "path", "XML document type / entity declarations are not allowed")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        line, col = exc.position
        raise ModelFileError(file, "path", f"malformed XML (line {line}, column {col + 1})") from None
    if root.tag != "robot":
        raise ModelFileError(file, "path", f"not a URDF: the root element is <{root.tag}>, expected <robot>")
    joints = {}
    for el in root.findall("joint"):
        j = _joint(el, file)
        if j.name in joints:
            raise ModelFileError(file, "path", f"joint {j.name!r} declared twice")
        joints[j.name] = j
    links = tuple(el.get("name") for el in root.findall("link") if el.get("name"))
    if not links:
        raise ModelFileError(file, "path", "the URDF declares no <link>")
    return UrdfDescription(root.get("name") or "robot", joints, links)


def _check_names(desc: UrdfDescription, joints: Sequence[str], frame: str, file) -> tuple[str, ...]:
    if isinstance(joints, str) or not joints:
        raise ModelFileError(file, "joints", "expected a non-empty list of joint names")
    moving = [n for n, j in desc.joints.items() if j.type in _MOVING]
    for n in joints:
        if n not in desc.joints:
            raise ModelFileError(file, "joints", f"unknown joint {n!r}; the URDF's moving joints: "
                                 f"{', '.join(moving) or '(none)'}")
        typ = desc.joints[n].type
        if typ not in _MOVING:
            raise ModelFileError(file, "joints", f"joint {n!r} is {typ}; hocp takes revolute and "
                                 "continuous joints as states (leave it out: unlisted joints are held "
                                 "fixed at 0)")
        if typ in _UNSUPPORTED:
            raise ModelFileError(file, "joints", f"joint {n!r} is {typ}: {_UNSUPPORTED[typ]}")
    if len(set(joints)) != len(joints):
        raise ModelFileError(file, "joints", "a joint is listed twice")
    if not isinstance(frame, str) or frame not in desc.links:
        raise ModelFileError(file, "frame", f"unknown frame (link) {frame!r}; links: {', '.join(desc.links)}"[:400])
    return tuple(joints)


def _gravity(g) -> np.ndarray:
    arr = np.asarray(g, float).reshape(-1)
    if arr.size == 1:
        arr = np.array([0.0, 0.0, -arr.item()])
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise DimensionError(f"from_urdf gravity: expected a finite number (along -z) or 3 numbers, got {g!r}")
    return arr


def _per_joint(v, n: int, default: np.ndarray, what: str) -> np.ndarray:
    if v is None:
        return default
    arr = np.asarray(v, float).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, arr.item())
    if arr.size != n or not np.isfinite(arr).all():
        raise DimensionError(f"from_urdf {what}: expected a finite number or {n} numbers, got {v!r}")
    return arr


def _actuator_map(actuators, joints: tuple[str, ...], file) -> tuple[list[str], np.ndarray]:
    """Controls and S (n_joints x n_u): ``None`` -> one torque per joint, else a mapping
    control name -> {joint: gain} (tau = S u)."""
    if actuators is None:
        return [f"tau_{signal_prefix(j)}" for j in joints], np.eye(len(joints))
    if not isinstance(actuators, Mapping) or not actuators:
        raise ModelFileError(file, "actuators", "expected a mapping: control name -> {joint: gain}")
    S = np.zeros((len(joints), len(actuators)))
    for k, (name, gains) in enumerate(actuators.items()):
        if not isinstance(gains, Mapping) or not gains:
            raise ModelFileError(file, "actuators", f"{name}: expected a mapping joint -> gain")
        for jn, g in gains.items():
            if jn not in joints:
                raise ModelFileError(file, "actuators", f"{name}: {jn!r} is not one of the joints "
                                     f"({', '.join(joints)})")
            if isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g):
                raise ModelFileError(file, "actuators", f"{name}.{jn}: expected a finite number, found {g!r}")
            S[joints.index(jn), k] = float(g)
    return [str(n) for n in actuators], S


def reduced_urdf(text: str, desc: UrdfDescription, joints: Sequence[str]) -> tuple[str, tuple[str, ...]]:
    """The URDF ``text`` as adam gets it, and the moving joints not in ``joints``, held fixed.

    Each held joint becomes a fixed joint (its origin: the moving joint at q = 0). Only what
    the dynamics need is kept: ``<link>`` (without ``<visual>`` / ``<collision>``, so meshes
    are never looked at) and ``<joint>``; ``<transmission>``, ``<gazebo>``, ``<sensor>`` and
    other top-level elements, which urdf_parser_py may fail on, are dropped. URDF defaults
    adam 0.5 does not apply are written out: a missing joint or inertial ``<origin>`` (the
    identity) and a missing joint ``<axis>`` (1 0 0)."""
    held = tuple(n for n, j in desc.joints.items() if j.type in _HELD and n not in joints)
    root = ET.fromstring(text)
    for el in list(root):
        if el.tag not in ("link", "joint"):
            root.remove(el)
    for link in root.findall("link"):
        for el in link.findall("visual") + link.findall("collision"):
            link.remove(el)
        inertial = link.find("inertial")
        if inertial is not None and inertial.find("origin") is None:
            ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
    for el in root.findall("joint"):
        if el.get("name") in held:
            el.set("type", "fixed")
        if el.find("origin") is None:
            ET.SubElement(el, "origin", xyz="0 0 0", rpy="0 0 0")
        if el.get("type") in _MOVING and el.find("axis") is None:
            ET.SubElement(el, "axis", xyz="1 0 0")
    return ET.tostring(root, encoding="unicode"), held


@contextmanager
def _parser_errors_to(lines: list[str]):
    """urdf_parser_py reports unknown tags and attributes through ``on_error`` (stderr):
    append them to ``lines`` instead while the block runs."""
    import sys
    mods = [m for m in (sys.modules.get("urdf_parser_py.xml_reflection.core"),
                        sys.modules.get("urdf_parser_py.xml_reflection")) if m is not None and hasattr(m, "on_error")]
    saved = [(m, m.on_error) for m in mods]
    for m in mods:
        m.on_error = lines.append
    try:
        yield
    finally:
        for m, fn in saved:
            m.on_error = fn


def _kindyn(text: str, joints: tuple[str, ...], gravity: np.ndarray, file, lines: list[str]):
    adam_casadi = import_optional("adam.casadi", "adam-robotics", "plants from URDF (from_urdf)")
    import_optional("liecasadi", "liecasadi", "plants from URDF (from_urdf)")
    with captured_output(("adam", "urdf_parser_py"), f"URDF {Path(str(file)).name}") as out, _parser_errors_to(out):
        try:
            kd = adam_casadi.KinDynComputations(text, list(joints), gravity=np.r_[gravity, 0.0, 0.0, 0.0])
        except Exception as exc:  # noqa: BLE001 - urdf_parser_py / adam raise many kinds
            kd = exc
    lines.extend(out)
    if isinstance(kd, Exception):
        raise ModelFileError(file, "path", f"adam could not build the model ({type(kd).__name__}: {kd})"[:400])
    return kd


def _frame_jacobian(kd, frame: str, H, q: ca.SX, p: ca.SX) -> tuple[ca.SX, str]:
    """The linear rows of the frame Jacobian in world-aligned axes, and where it came from:
    adam's, or (where adam cannot form it) the CasADi Jacobian dp/dq, the same rows for a
    fixed base (the velocity of the frame origin in world axes is dp/dt = dp/dq qd)."""
    n = q.shape[0]
    try:
        J = ca.SX(kd.jacobian(frame, H, q)[:3, 6:])
        if J.shape == (3, n):
            return J, "adam"
        why = f"shape {J.shape}"
    except Exception as exc:  # noqa: BLE001 - adam 0.5 fails e.g. for exactly two joints
        why = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return ca.jacobian(p, q), f"casadi (adam's Jacobian failed: {why})"[:300]


def _expressions(kd, frame: str, q: ca.SX, qd: ca.SX, file, armature=None,
                 lines: list[str] | None = None) -> dict[str, ca.SX]:
    """Fixed-base M (n x n, plus the diagonal ``armature``), h (n), frame position p (3) and
    Jacobian J (3 x n) from adam (``J_source``: see :func:`_frame_jacobian`)."""
    n = q.shape[0]
    H, vb = ca.SX.eye(4), ca.SX.zeros(6)
    with captured_output(("adam",), f"URDF {Path(str(file)).name}") as out:
        try:
            M = kd.mass_matrix(H, q)[6:, 6:]
            h = kd.bias_force(H, q, vb, qd)[6:]
            p = ca.SX(kd.forward_kinematics(frame, H, q)[:3, 3])
            J, source = _frame_jacobian(kd, frame, H, q, p)
            err = None
        except Exception as exc:  # noqa: BLE001
            err = exc
    if lines is not None:
        lines.extend(out)
    if err is not None:
        raise ModelFileError(file, "path", f"adam could not evaluate the model ({type(err).__name__}: {err})"[:400])
    if M.shape != (n, n) or h.shape != (n, 1) or p.shape != (3, 1):
        raise ModelFileError(file, "joints", f"adam returned M {M.shape}, h {h.shape}, p {p.shape} for {n} joints")
    M = ca.SX(M) + (ca.diag(ca.SX(armature)) if armature is not None else 0)
    return {"M": M, "h": ca.SX(h), "p": p, "J": J, "J_source": source}


def _load(path, joints, frame, gravity):
    """Read and check the URDF; adam's model of it with the unlisted joints held fixed.
    Returns (description, joints, KinDynComputations, held joints, parser messages)."""
    text = read_model_text(path)
    desc = parse_urdf(text, path)
    joints = _check_names(desc, joints, frame, path)
    reduced, held = reduced_urdf(text, desc, joints)
    lines: list[str] = []
    kd = _kindyn(reduced, joints, _gravity(gravity), path, lines)
    return desc, joints, kd, held, lines


def _state_bounds(desc: UrdfDescription, joints: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    js = [desc.joints[j] for j in joints]
    lo = [j.lower for j in js] + [-j.velocity for j in js]
    hi = [j.upper for j in js] + [j.velocity for j in js]
    return np.array(lo), np.array(hi)


def from_urdf(path: str | Path, joints: Sequence[str], frame: str, *,
              gravity=DEFAULT_GRAVITY, damping=None, armature=None, actuators: Mapping | None = None,
              u_lb=None, u_ub=None, effort_limits: bool = True, name: str | None = None,
              extra_params: dict | None = None) -> ModelPlant:
    """A fixed-base robot from a URDF file as a control-affine plant (eq. 50).

    ``joints``: the moving joints that are states, in order (other joints are held at 0);
    ``frame``: the link whose origin is the hand (signals ``<frame>_x`` ... ``_vz``);
    ``gravity``: m/s^2, a number (along -z) or a world-frame 3-vector; ``damping``: joint
    viscous damping (N m s/rad), a number or one per joint, default the URDF's
    ``<dynamics damping>``; ``armature``: reflected rotor inertia added to M's diagonal
    (kg m^2 or kg; a number or one per joint; URDF has no field for it; default 0);
    ``actuators``: ``{control: {joint: gain}}`` (tau = S u),
    default one torque per joint; ``u_lb`` / ``u_ub``: control bounds, default
    -effort / +effort from the URDF (when ``effort_limits`` and one torque per joint).
    ``extra_params`` adds study parameters to the plant's symbols.
    Raises :class:`ModelFileError` (missing / malformed file, unknown joint or frame) and
    :class:`MissingDependencyError` without ``hocp[models]``.
    """
    desc, joints, kd, held, lines = _load(path, joints, frame, gravity)
    n = len(joints)
    D = _per_joint(damping, n, np.array([desc.joints[j].damping for j in joints]), "damping")
    Ia = _per_joint(armature, n, np.zeros(n), "armature")
    controls, S = _actuator_map(actuators, joints, path)
    js = [signal_prefix(j) for j in joints]
    sym = symbols([f"q_{j}" for j in js] + [f"dq_{j}" for j in js], controls,
                  merge_params({}, {}, extra_params, "urdf"))
    q, qd = sym.x[:n], sym.x[n:]
    e = _expressions(kd, frame, q, qd, path, Ia, lines)
    rhs = ca.solve(e["M"], ca.horzcat(-(e["h"] + D * qd), ca.SX(S)))
    a = ca.vertcat(qd, rhs[:, 0])
    B = ca.vertcat(ca.SX.zeros(n, S.shape[1]), rhs[:, 1:])
    if actuators is None and effort_limits:
        eff = np.array([desc.joints[j].effort for j in joints])
        u_lb = -eff if u_lb is None else u_lb
        u_ub = eff if u_ub is None else u_ub
    v = ca.mtimes(e["J"], qd)
    pre = signal_prefix(frame)
    signals = {f"{pre}_{c}": e["p"][i] for i, c in enumerate("xyz")}
    signals.update({f"{pre}_v{c}": v[i] for i, c in enumerate("xyz")})
    signals["kinetic_energy"] = 0.5 * ca.bilin(e["M"], qd, qd)
    x_lb, x_ub = _state_bounds(desc, joints)
    return ModelPlant(sym, a, B, u_lb=u_lb, u_ub=u_ub, name=name or desc.name, signals=signals,
                      x_lb=x_lb, x_ub=x_ub, source=str(path), joints=joints, held_joints=held,
                      messages=tuple(lines), units=_units(js, controls if actuators is None else (), pre))


def _units(joints: Sequence[str], torques: Sequence[str], frame: str) -> dict[str, str]:
    """Units of a URDF plant's names: listed joints are revolute or continuous (prismatic ones
    are refused), ``torques`` the controls that are joint torques."""
    out = {f"q_{j}": "rad" for j in joints}
    out.update({f"dq_{j}": "rad/s" for j in joints})
    out.update({c: "N m" for c in torques})
    out.update({f"{frame}_{c}": "m" for c in "xyz"})
    out.update({f"{frame}_v{c}": "m/s" for c in "xyz"})
    out["kinetic_energy"] = "J"
    return out


@dataclass(frozen=True)
class UrdfFunctions:
    """Numeric CasADi Functions of a URDF robot (gravity and damping fixed): ``M(q)``,
    ``bias(q, qd)`` (h + D qd), ``fk(q)`` (3), ``J(q)`` (3 x n), ``Jdot_qd(q, qd)`` (3) and
    ``qdd(q, qd, tau)``; the interface of :class:`~hocp.plants.manipulator.ManipulatorFunctions`.
    ``held_joints``: the moving joints held fixed at 0; ``messages``: what the parser printed;
    ``J_source``: ``"adam"`` or ``"casadi (...)"`` (the Jacobian of the frame position)."""

    n: int
    joints: tuple[str, ...]
    M: ca.Function
    bias: ca.Function
    fk: ca.Function
    J: ca.Function
    Jdot_qd: ca.Function
    qdd: ca.Function
    all: ca.Function
    held_joints: tuple[str, ...] = ()
    messages: tuple[str, ...] = ()
    J_source: str = "adam"

    def batch(self, q, qd) -> dict[str, np.ndarray]:
        """M (batch, n, n), bias (batch, n), fk (batch, 3), J (batch, 3, n), Jdot_qd (batch, 3)
        on arrays q, qd of shape (batch, n) (as ``ManipulatorFunctions.batch``)."""
        q, qd = np.atleast_2d(np.asarray(q, float)), np.atleast_2d(np.asarray(qd, float))
        if q.shape != qd.shape or q.shape[1] != self.n:
            raise DimensionError(f"UrdfFunctions.batch: expected q and qd of shape (batch, {self.n}), "
                                 f"got {q.shape} and {qd.shape}")
        M, bias, fk, J, jd = evaluate_batch(self.all, [q, qd])
        return {"M": M.transpose(0, 2, 1), "bias": bias, "fk": fk, "J": J.transpose(0, 2, 1), "Jdot_qd": jd}


def urdf_functions(path: str | Path, joints: Sequence[str], frame: str, *,
                   gravity=DEFAULT_GRAVITY, damping=None, armature=None) -> UrdfFunctions:
    """The dynamics and kinematics of :func:`from_urdf` as numeric Functions."""
    desc, joints, kd, held, lines = _load(path, joints, frame, gravity)
    n = len(joints)
    D = _per_joint(damping, n, np.array([desc.joints[j].damping for j in joints]), "damping")
    Ia = _per_joint(armature, n, np.zeros(n), "armature")
    q, qd, tau = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("tau", n)
    e = _expressions(kd, frame, q, qd, path, Ia, lines)
    bias = e["h"] + D * qd
    jdot = ca.mtimes(ca.jacobian(ca.mtimes(e["J"], qd), q), qd)
    f = {"M": ca.Function("M", [q], [e["M"]], ["q"], ["M"]),
         "bias": ca.Function("bias", [q, qd], [bias], ["q", "qd"], ["bias"]),
         "fk": ca.Function("fk", [q], [e["p"]], ["q"], ["p"]),
         "J": ca.Function("J", [q], [e["J"]], ["q"], ["J"]),
         "Jdot_qd": ca.Function("Jdot_qd", [q, qd], [jdot], ["q", "qd"], ["Jdot_qd"]),
         "qdd": ca.Function("qdd", [q, qd, tau], [ca.solve(e["M"], tau - bias)], ["q", "qd", "tau"], ["qdd"])}
    names = ["M", "bias", "fk", "J", "Jdot_qd"]
    f["all"] = ca.Function("urdf", [q, qd], [e["M"], bias, e["p"], e["J"], jdot], ["q", "qd"], names)
    return UrdfFunctions(n=n, joints=joints, **f, held_joints=held, messages=tuple(lines),
                         J_source=e["J_source"])
