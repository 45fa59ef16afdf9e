"""Save designed controllers and high-level models, and load them back without redesigning.

File format (``.npz``, version 1; never pickle): a NumPy ``.npz`` archive holding the
controller's arrays and one entry ``__meta__``, a JSON string::

    {"format": "hocp-controller", "version": 1, "kind": "state_feedback" | "hierarchical",
     "label": ..., "hocp": "0.1.0", "plant": {"states": [...], "controls": [...]},
     "task": {"outputs": [...]}, ...}

- ``state_feedback`` (:class:`~hocp.controllers.StateFeedback`: the optimum's TVLQR /
  iLQG feedback, full-state LQ): arrays ``u_bar``, ``K``, ``x_bar``, ``lb``, ``ub`` and
  ``info/active`` when present; ``info`` keeps its JSON-safe entries (noise_sigma, status,
  cost_optimal).
- ``hierarchical`` (:class:`~hocp.controllers.HierarchicalController`): the high-level
  :class:`~hocp.highlevel.AffinePolicy` (``policy/v_bar``, ``policy/K``, ``policy/y_bar``),
  the low level's constructor settings (``lowlevel``: form, predictive, lambdas, Clarabel
  settings, x_ref) and the high-level model (``model``: name, implicit, n_y, n_v, n_p and
  its CasADi Function (y, p) -> (f, G) in CasADi's own serialization, ``Function.serialize``).

Loading needs the :class:`~hocp.model.Problem` to run on (the plant, task and cost are not
stored: they come from the spec or your code); its state, control and output names and the
model's dimensions must match the file, or :class:`~hocp.errors.SpecError` says what
differs. The low level is rebuilt from the settings, so a loaded controller's rollouts
equal the original's to the last bit.
"""
from __future__ import annotations

import json
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import SpecError

__all__ = ["save_controller", "load_controller", "save_model", "load_model", "model_to_data",
           "model_from_data", "controller_payload", "write_payload", "FORMAT", "VERSION"]

FORMAT, VERSION = "hocp-controller", 1


def model_to_data(model) -> dict:
    """A :class:`~hocp.highlevel.HighLevelModel` as JSON-safe data (its fG serialized)."""
    fn = model.fG
    return {"name": model.name, "implicit": bool(model.implicit), "n_y": int(fn.numel_in(0)),
            "n_p": int(fn.numel_in(1)), "n_v": int(model.n_v), "fG": fn.serialize()}


def model_from_data(data: dict, task):
    """Rebuild a HighLevelModel on ``task`` from :func:`model_to_data`'s output."""
    from .interface import HighLevelModel
    n_y, n_p = task.y.numel(), task.plant.sym.p.numel()
    if (data["n_y"], data["n_p"]) != (n_y, n_p):
        raise SpecError("model", f"the saved high-level model takes n_y = {data['n_y']} outputs and "
                        f"{data['n_p']} parameters; this task has {n_y} and {n_p}")
    try:
        fn = ca.Function.deserialize(data["fG"])
    except RuntimeError as exc:
        raise SpecError("model", f"cannot read the saved CasADi function: {exc}") from None
    f, G = fn(task.y, task.plant.sym.p)
    return HighLevelModel(task, f, G, implicit=data["implicit"], name=data["name"])


def _structure(problem) -> dict:
    sym = problem.plant.sym
    return {"plant": {"states": list(sym.states), "controls": list(sym.controls)},
            "task": {"outputs": list(problem.task.outputs)}}


def _check_structure(meta: dict, problem, path) -> None:
    have = _structure(problem)
    for part, key in (("plant", "states"), ("plant", "controls"), ("task", "outputs")):
        saved = meta.get(part, {}).get(key)
        if saved is not None and list(saved) != have[part][key]:
            raise SpecError(str(path), f"saved controller is for {key} {saved}; this problem has "
                            f"{have[part][key]} (load it with the problem it was designed for)")


def _json_info(info: dict) -> tuple[dict, dict]:
    """Split StateFeedback.info into JSON-safe entries and arrays (others are dropped)."""
    meta, arrays = {}, {}
    for k, v in (info or {}).items():
        if isinstance(v, (bool, int, float, str)) or v is None:
            meta[k] = v
        elif isinstance(v, np.ndarray):
            arrays[f"info/{k}"] = v
    return meta, arrays


def controller_payload(ctrl, problem=None) -> tuple[dict, dict]:
    """(metadata, arrays) of a controller: its saved form, as data (what a worker sends back)."""
    from .controllers import HierarchicalController, StateFeedback
    from .interface import AffinePolicy
    meta = {"format": FORMAT, "version": VERSION, "label": ctrl.label, **_version()}
    if problem is not None:
        meta.update(_structure(problem))
    if isinstance(ctrl, StateFeedback):
        info, arrays = _json_info(ctrl.info)
        arrays.update(u_bar=ctrl.u_bar, K=ctrl.K, x_bar=ctrl.x_bar, lb=ctrl.lb, ub=ctrl.ub)
        return {**meta, "kind": "state_feedback", "info": info, "hold_at_bounds": bool(ctrl.hold_at_bounds)}, arrays
    if isinstance(ctrl, HierarchicalController):
        pol = ctrl.policy
        if not isinstance(pol, AffinePolicy):
            raise TypeError(f"save_controller: the high-level policy is a {type(pol).__name__}; only "
                            "an AffinePolicy (reduced LQ, trajectory optimisation) can be saved")
        ll = ctrl.lowlevel
        meta.update(_structure(ll.problem))
        return ({**meta, "kind": "hierarchical", "lowlevel": dict(ll.settings), "model": model_to_data(ll.model)},
                {"policy/v_bar": pol.v_bar, "policy/K": pol.K, "policy/y_bar": pol.y_bar})
    raise TypeError(f"save_controller: cannot save a {type(ctrl).__name__}; saved kinds are "
                    "StateFeedback and HierarchicalController")


def _version() -> dict:
    from . import __version__
    return {"hocp": __version__}


def _write_npz(path: Path, arrays: dict) -> None:
    """Write whole or not at all: a temporary file in the same folder (its mode from the
    umask), then a rename."""
    from .outdir import write_atomic
    write_atomic(path, lambda tmp: np.savez(tmp, **arrays), suffix=".npz")


def save_controller(ctrl, path, problem=None) -> Path:
    """Write a StateFeedback or HierarchicalController to ``path`` (``.npz``, format above).

    ``problem`` (optional for a StateFeedback, implied for a hierarchy) records the plant's
    state / control names and the task's outputs, checked again on loading."""
    return write_payload(controller_payload(ctrl, problem), path)


def write_payload(payload: tuple[dict, dict], path) -> Path:
    """Write a :func:`controller_payload` to ``path`` (``.npz`` appended when missing)."""
    meta, arrays = payload
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    _write_npz(path, {**arrays, "__meta__": np.array(json.dumps(meta, allow_nan=False))})
    return path


def _read(path) -> tuple[dict, dict]:
    path = Path(path)
    if not path.is_file():
        raise SpecError(str(path), "no saved controller or model here (expected an .npz written by hocp)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("__meta__")))
    except (OSError, ValueError, KeyError) as exc:
        raise SpecError(str(path), f"not a saved hocp controller ({type(exc).__name__}: {exc})") from None
    if meta.get("format") != FORMAT:
        raise SpecError(str(path), f"not a saved hocp controller (format {meta.get('format')!r})")
    if meta.get("version") != VERSION:
        raise SpecError(str(path), f"saved with format version {meta.get('version')}; this hocp reads "
                        f"version {VERSION}")
    return meta, arrays


def load_controller(path, problem):
    """The controller saved at ``path``, ready to run on ``problem`` (no redesign)."""
    from .controllers import HierarchicalController, StateFeedback
    from .interface import AffinePolicy
    from .lowlevel import LowLevelController
    meta, a = _read(path)
    _check_structure(meta, problem, path)
    if meta["kind"] == "state_feedback":
        n_x, n_u = problem.plant.n_x, problem.plant.n_u
        if a["K"].shape[1:] != (n_u, n_x):
            raise SpecError(str(path), f"saved gains K have shape {a['K'].shape}; this problem needs (N, {n_u}, {n_x})")
        info = {**meta.get("info", {}), **{k[5:]: v for k, v in a.items() if k.startswith("info/")}}
        return StateFeedback(u_bar=a["u_bar"], K=a["K"], x_bar=a["x_bar"], lb=a["lb"], ub=a["ub"],
                             label=meta["label"], info=info, hold_at_bounds=bool(meta.get("hold_at_bounds", True)))
    if meta["kind"] == "hierarchical":
        model = model_from_data(meta["model"], problem.task)
        settings = dict(meta["lowlevel"])
        try:
            ll = LowLevelController(problem, model, **settings)
        except TypeError as exc:
            raise SpecError(str(path), f"the saved low-level settings do not fit this hocp: {exc}") from None
        policy = AffinePolicy(v_bar=a["policy/v_bar"], K=a["policy/K"], y_bar=a["policy/y_bar"])
        if policy.K.shape[1:] != (ll.n_v, problem.task.n_y):     # v and any null-space w
            raise SpecError(str(path), f"saved policy gains have shape {policy.K.shape}; this task needs "
                            f"(N, {ll.n_v}, {problem.task.n_y})")
        return HierarchicalController(ll, policy, label=meta["label"])
    raise SpecError(str(path), f"unknown saved controller kind {meta.get('kind')!r}")


def save_model(model, path) -> Path:
    """Write a HighLevelModel (e.g. a fitted one) to ``path`` (``.npz``, kind ``model``)."""
    meta = {"format": FORMAT, "version": VERSION, "kind": "model", "label": model.name, **_version(),
            "task": {"outputs": list(model.task.outputs)}, "model": model_to_data(model)}
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    _write_npz(path, {"__meta__": np.array(json.dumps(meta))})
    return path


def load_model(path, task):
    """The HighLevelModel saved at ``path``, rebuilt on ``task``."""
    meta, _ = _read(path)
    if meta["kind"] != "model":
        raise SpecError(str(path), f"holds a {meta['kind']} controller, not a high-level model")
    saved = meta.get("task", {}).get("outputs")
    if saved is not None and list(saved) != list(task.outputs):
        raise SpecError(str(path), f"saved model is for outputs {saved}; this task has {list(task.outputs)}")
    return model_from_data(meta["model"], task)
