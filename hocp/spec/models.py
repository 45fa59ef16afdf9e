"""``plant: {urdf: ...}`` and ``plant: {biomod: ...}``: plants from model files in a spec.

The spec is untrusted input, and so is every path in it. A model file is read from the
spec file's directory tree, an installed package (``{package: NAME, file: PATH}``), or a
directory the user allows explicitly (``--models-dir``): the rules are in
:mod:`hocp.spec.modelpaths`. The file must be a regular file of at most 2 MB
(:data:`hocp.plants.modelfile.MAX_MODEL_BYTES`), checked before it is read. Every failure — a missing, escaping, oversized or malformed file, an
unknown joint, frame or marker, a missing ``hocp[models]`` — is a
:class:`~hocp.errors.SpecError` naming the YAML key and the file.
"""
from __future__ import annotations

import math
from pathlib import Path

from ..errors import DimensionError, SpecError
from ..plants.modelfile import MissingDependencyError, ModelFileError, ModelPlant
from .modelpaths import model_label, resolve_model_path
from .options import check_bounds, number_or_inf
from .safeyaml import brief
from .validate import _keys, _need, _number, check_name

__all__ = ["FILE_PLANT_KINDS", "is_file_plant", "build_file_plant", "resolve_model_path",
           "apply_state_bounds"]

FILE_PLANT_KINDS = ("urdf", "biomod")
_KEYS = {
    "urdf": {"urdf", "joints", "frame", "gravity", "damping", "armature", "actuators", "u_lb", "u_ub",
             "effort_limits", "joint_limits", "name"},
    "biomod": {"biomod", "tau", "damping", "markers", "joint_limits", "name"},
}


def is_file_plant(d) -> bool:
    """True for a plant section that names a model file."""
    return isinstance(d, dict) and any(k in d for k in FILE_PLANT_KINDS)


def _names(v, path: str, what: str) -> list[str]:
    _need(v, list, path, what)
    if not v:
        raise SpecError(path, f"{what}: the list is empty")
    return [_need(e, str, f"{path}[{i}]", what) for i, e in enumerate(v)]


def _numbers(v, path: str, n: int | None = None, *, inf_ok: bool = False) -> float | list[float]:
    """A number or a list of numbers (``inf`` / ``-inf`` allowed where ``inf_ok``)."""
    def one(e, p):
        if inf_ok:
            return number_or_inf(e, p, inf_ok=True)     # +-inf, also as "inf" / "-inf" (summary.json's form)
        return float(_number(e, p))
    if not isinstance(v, list):
        return one(v, path)
    if n is not None and len(v) != n:
        raise SpecError(path, f"expected a number or {n} numbers, found {len(v)}")
    return [one(e, f"{path}[{i}]") for i, e in enumerate(v)]


def _actuators(v, path: str) -> dict:
    _need(v, dict, path, "actuator map (control name -> {joint: gain})")
    for name, gains in v.items():
        check_name(name, f"{path}.{name if isinstance(name, str) else brief(name, 40)}", "control")
        _need(gains, dict, f"{path}.{name}", "joint -> gain mapping")
        for j, g in gains.items():
            _number(g, f"{path}.{name}.{j}")
    return v


def _bool(d: dict, k: str, default: bool) -> bool:
    v = d.get(k, default)
    if not isinstance(v, bool):
        raise SpecError(f"plant.{k}", f"expected true or false, found {brief(v)}")
    return v


def _urdf_kwargs(d: dict) -> dict:
    joints = _names(d["joints"], "plant.joints", "joint names")
    frame = _need(d["frame"], str, "plant.frame", "frame (link) name")
    kw: dict = {"joints": joints, "frame": frame, "effort_limits": _bool(d, "effort_limits", True)}
    if "gravity" in d:
        kw["gravity"] = _numbers(d["gravity"], "plant.gravity", 3)
    for k in ("damping", "armature"):
        if d.get(k) is not None:
            kw[k] = _numbers(d[k], f"plant.{k}", len(joints))
    if d.get("actuators") is not None:
        kw["actuators"] = _actuators(d["actuators"], "plant.actuators")
    lb, ub = check_bounds(d.get("u_lb"), d.get("u_ub"), None, "plant.u_lb", "plant.u_ub", "control")
    kw.update({k: v for k, v in (("u_lb", lb), ("u_ub", ub)) if v is not None})
    return kw


def _biomod_kwargs(d: dict) -> dict:
    kw: dict = {}
    if "tau" in d:
        kw["tau"] = float(_number(d["tau"], "plant.tau", positive=True))
    if d.get("damping") is not None:
        D = d["damping"]
        if isinstance(D, list) and D and all(isinstance(r, list) for r in D):
            kw["damping"] = [_numbers(r, f"plant.damping[{i}]", len(D)) for i, r in enumerate(D)]
        else:
            kw["damping"] = _numbers(D, "plant.damping")
    if d.get("markers") is not None:
        kw["markers"] = _names(d["markers"], "plant.markers", "marker names")
    return kw


def build_file_plant(d: dict, extra: dict, base_dir: str | Path | None,
                     models_dir: str | Path | None = None) -> ModelPlant:
    """The plant of a ``plant: {urdf: ...}`` or ``plant: {biomod: ...}`` section (the file
    resolved in ``base_dir``, an installed package or the opted-in ``models_dir``)."""
    kinds = [k for k in FILE_PLANT_KINDS if k in d]
    if len(kinds) > 1:
        raise SpecError("plant", "give one model file: urdf or biomod, not both")
    kind = kinds[0]
    _keys(d, _KEYS[kind], "plant", {kind, "joints", "frame"} if kind == "urdf" else {kind})
    path = resolve_model_path(d[kind], base_dir, f"plant.{kind}", models_dir)
    raw = model_label(d[kind])
    kw = _urdf_kwargs(d) if kind == "urdf" else _biomod_kwargs(d)
    if d.get("name") is not None:
        kw["name"] = _need(d["name"], str, "plant.name", "plant name")
    try:
        if kind == "urdf":
            from ..plants.urdf import from_urdf
            plant = from_urdf(path, extra_params=extra, **kw)
        else:
            from ..plants.biomod import from_biomod
            plant = from_biomod(path, extra_params=extra, **kw)
    except MissingDependencyError as exc:
        raise SpecError(f"plant.{kind}", f"{raw}: {exc}") from None
    except ModelFileError as exc:
        key = f"plant.{kind}" if exc.key == "path" else f"plant.{exc.key}"
        raise SpecError(key, f"{raw}: {exc.detail}") from None
    except KeyError as exc:                       # a study parameter clashing with the plant
        raise SpecError("parameters", str(exc.args[0])) from None
    except DimensionError as exc:
        raise SpecError("plant", f"{raw}: {exc}") from None
    if not _bool(d, "joint_limits", True):
        plant.x_lb[:] = -math.inf
        plant.x_ub[:] = math.inf
    return plant


def apply_state_bounds(controllers, plant) -> None:
    """An ``optimal`` controller without its own ``x_lb`` / ``x_ub`` gets the model file's
    joint ranges (``plant: {joint_limits: false}`` turns this off)."""
    if not isinstance(plant, ModelPlant):
        return
    for c in controllers:
        if c.type == "optimal":
            c.options.setdefault("x_lb", plant.x_lb.tolist())
            c.options.setdefault("x_ub", plant.x_ub.tolist())
