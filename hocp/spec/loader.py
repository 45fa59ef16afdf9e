"""Load a YAML problem spec into hocp objects, validating every key (docs/spec.md).

Errors are :class:`~hocp.errors.SpecError` with the YAML key path, e.g.
``plant.B[1][0]: unknown name 'vv'; declared: p, v, mass``.
"""
from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import yaml

from ..errors import DimensionError, HocpError, ModelError, SpecError
from ..highlevel import HighLevelModel
from ..model import INTEGRATORS, Plant, Problem, Task
from .models import apply_state_bounds, build_file_plant, is_file_plant
from .sections import _build_cost, _build_model, _build_plant, _build_task, _vector_of_exprs, _x0
from .validate import _keys, _need, _number, _number_map

__all__ = ["Study", "ControllerSpec", "load_spec", "load_study", "build_study", "apply_overrides",
           "CONTROLLER_TYPES"]

TOP_KEYS = {"name", "description", "plant", "parameters", "targets", "task", "cost", "horizon",
            "integrator", "x0", "controllers", "noise", "outputs", "analysis"}
CONTROLLER_TYPES = ("hierarchical", "state_lq", "optimal")
_CONTROLLER_KEYS = {
    "hierarchical": {"type", "label", "design", "R_v", "model", "lowlevel", "task", "trajopt", "noise_aware"},
    "state_lq": {"type", "label", "x_target", "Q", "QN"},
    "optimal": {"type", "label", "noise_aware", "ipopt", "init", "expand", "x_lb", "x_ub"},
}


TRAJOPT_KEYS = {"max_iter": int, "tol": float, "ftol": float, "mu0": float, "mu_max": float,
                "cost_scale": float}


@dataclass(frozen=True)
class FittedSpec:
    """``model: {fitted: ...}``: fit eq. 32-34 / 58 on an earlier controller's rollouts."""

    v_tilde: ca.SX            # meaning of v, in the plant's (u, x, p)
    rows: tuple | None        # outputs whose dynamics are fitted (others: base model)
    base_model: object        # HighLevelModel constructor (task -> model) or None
    data: str                 # label of the controller whose rollouts are used
    controls: str
    affine: bool
    source: str = "deterministic"   # or "noisy": the Monte Carlo rollouts (richer excitation)


@dataclass
class ControllerSpec:
    type: str
    label: str
    options: dict
    path: str


@dataclass
class Study:
    """A loaded spec: one Problem per target, the high-level model, controllers, settings."""

    name: str
    description: str
    spec: dict
    problems: list[Problem]
    target_params: list[dict]
    models: list[HighLevelModel]
    lowlevel: dict
    controllers: list[ControllerSpec]
    noise: dict
    outputs: dict
    analysis: dict
    y_target: list[np.ndarray | None] = field(default_factory=list)
    paper_study: tuple[str, dict] | None = None     # (study type, validated options)


class _SpecLoader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 floats: ``1e-5`` and ``2E3`` are numbers (YAML 1.1,
    PyYAML's default, reads them as strings and wants ``1.0e-5``). Nothing else changes."""


_FLOAT_12 = re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                         |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                         |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                         |[-+]?\.(?:inf|Inf|INF)
                         |\.(?:nan|NaN|NAN))$""", re.X)
_SpecLoader.yaml_implicit_resolvers = {k: [r for r in v if r[0] != "tag:yaml.org,2002:float"]
                                       for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_SpecLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))


def _yaml(text: str):
    return yaml.load(text, Loader=_SpecLoader)     # noqa: S506 - a SafeLoader subclass


def load_spec(path: str | Path) -> dict:
    """Read a YAML file with the safe loader (YAML 1.2 floats); errors become SpecError."""
    p = Path(path)
    if not p.is_file():
        raise SpecError("", f"spec file not found: {p}")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError("", f"cannot read {p}: {exc}") from None
    if len(text) > 2_000_000:
        raise SpecError("", f"{p}: spec larger than 2 MB")
    try:
        doc = _yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        raise SpecError("", f"{p}: malformed YAML{where}: {getattr(exc, 'problem', exc)}") from None
    except RecursionError:
        raise SpecError("", f"{p}: YAML nested too deeply") from None
    if not isinstance(doc, dict):
        raise SpecError("(top level)", f"{p}: the spec must be a YAML mapping, found {type(doc).__name__}")
    return doc


def _split_path(path: str) -> list:
    parts: list = []
    for chunk in path.split("."):
        while "[" in chunk:
            head, rest = chunk.split("[", 1)
            if head:
                parts.append(head)
            idx, chunk = rest.split("]", 1)
            if not idx.isdigit():
                raise SpecError(path, f"--set: index {idx!r} is not a non-negative integer")
            parts.append(int(idx))
        if chunk:
            parts.append(chunk)
    if not parts:
        raise SpecError(path, "--set: empty key path")
    return parts


def apply_overrides(doc: dict, overrides: list[str]) -> dict:
    """Apply ``key.path=value`` overrides (value parsed as YAML) to a copy of ``doc``."""
    doc = copy.deepcopy(doc)
    for item in overrides or []:
        if "=" not in item:
            raise SpecError(item, "--set expects key.path=value")
        key, raw = item.split("=", 1)
        try:
            value = _yaml(raw)
        except yaml.YAMLError:
            raise SpecError(key, f"--set: cannot parse value {raw!r} as YAML") from None
        parts = _split_path(key.strip())
        node = doc
        for i, part in enumerate(parts[:-1]):
            nxt = parts[i + 1]
            if isinstance(part, int):
                if not isinstance(node, list) or part >= len(node):
                    raise SpecError(key, f"--set: no list element [{part}]")
                node = node[part]
            else:
                if not isinstance(node, dict):
                    raise SpecError(key, f"--set: {part!r} is not inside a mapping")
                node = node.setdefault(part, [] if isinstance(nxt, int) else {})
        last = parts[-1]
        if isinstance(last, int):
            if not isinstance(node, list) or last >= len(node):
                raise SpecError(key, f"--set: no list element [{last}]")
        elif not isinstance(node, dict):
            raise SpecError(key, f"--set: {last!r} is not inside a mapping")
        node[last] = value
    return doc


def _controllers(v) -> list[ControllerSpec]:
    if v is None:
        v = ["hierarchical"]
    _need(v, list, "controllers", "controllers")
    if not v:
        raise SpecError("controllers", "at least one controller is required")
    out, labels = [], set()
    for i, c in enumerate(v):
        path = f"controllers[{i}]"
        if isinstance(c, str):
            c = {"type": c}
        _need(c, dict, path, "controller")
        typ = c.get("type")
        if typ not in CONTROLLER_TYPES:
            raise SpecError(f"{path}.type", f"expected one of {', '.join(CONTROLLER_TYPES)}, found {typ!r}")
        _keys(c, _CONTROLLER_KEYS[typ], path)
        label = c.get("label", typ)
        if not isinstance(label, str) or not label or not all(ch.isalnum() or ch in "_-" for ch in label):
            raise SpecError(f"{path}.label", f"labels are non-empty and use letters, digits, _ and -; found {label!r}")
        if label in labels:
            raise SpecError(f"{path}.label", f"label {label!r} used twice; give each controller its own label")
        if typ == "hierarchical":
            _check_hierarchical(c, path, labels)
        if typ == "optimal":
            _check_optimal(c, path)
        init = c.get("init", "zero")
        if typ == "optimal" and (not isinstance(init, str) or init not in {"zero", *labels}):
            raise SpecError(f"{path}.init", f"expected 'zero' or the label of a controller listed "
                            f"before this one ({', '.join(sorted(labels)) or 'none'}), found {c.get('init')!r}")
        labels.add(label)
        out.append(ControllerSpec(typ, label, {k: val for k, val in c.items() if k not in ("type", "label")}, path))
    return out


def _check_hierarchical(c: dict, path: str, labels: set) -> None:
    if c.get("design", "lq") not in ("lq", "trajopt"):
        raise SpecError(f"{path}.design", f"expected lq or trajopt, found {c.get('design')!r}")
    tro = c.get("trajopt")
    if tro is not None:
        _need(tro, dict, f"{path}.trajopt", "trajectory-optimisation options")
        _keys(tro, set(TRAJOPT_KEYS), f"{path}.trajopt")
        for k, v in tro.items():
            _number(v, f"{path}.trajopt.{k}", positive=k not in ("mu0", "ftol"), integer=TRAJOPT_KEYS[k] is int)
            if v < 0:
                raise SpecError(f"{path}.trajopt.{k}", f"must be >= 0, found {v!r}")
    _check_noise_aware(c, path)
    if c.get("noise_aware", False) is not False and c.get("design", "lq") != "trajopt":
        raise SpecError(f"{path}.noise_aware", "noise-aware gains need design: trajopt (the reduced LQ "
                        "of design: lq has no model of the plant's noise)")
    for where in (c.get("model"), (c.get("task") or {}).get("model") if isinstance(c.get("task"), dict) else None):
        if isinstance(where, dict) and "fitted" in where:
            data = where["fitted"].get("data") if isinstance(where["fitted"], dict) else None
            if not isinstance(data, str) or data not in labels:
                raise SpecError(f"{path}.model.fitted.data", f"expected the label of a controller listed before "
                                f"this one ({', '.join(sorted(labels)) or 'none'}), found {data!r}")


def _check_noise_aware(c: dict, path: str) -> None:
    """``noise_aware``: true (the spec's noise.sigma), false, or a sigma >= 0."""
    na = c.get("noise_aware", False)
    if not isinstance(na, bool):
        _number(na, f"{path}.noise_aware")
        if na < 0:
            raise SpecError(f"{path}.noise_aware", f"expected true, false or a sigma >= 0, found {na!r}")


def noise_aware_sigma(options: dict, noise: dict) -> float:
    """The sigma a controller's gains are designed for: ``noise_aware: true`` means the spec's
    ``noise.sigma``, a number is that sigma, false (the default) is 0."""
    na = options.get("noise_aware", False)
    if isinstance(na, bool):
        return float(noise["sigma"]) if na else 0.0
    return float(na)


def _check_optimal(c: dict, path: str) -> None:
    if c.get("ipopt") is not None:
        _need(c["ipopt"], dict, f"{path}.ipopt", "IPOPT options")
    if not isinstance(c.get("expand", True), bool):
        raise SpecError(f"{path}.expand", f"expected true or false, found {c['expand']!r}")
    _check_noise_aware(c, path)
    for k in ("x_lb", "x_ub"):
        if c.get(k) is not None:
            v = c[k]
            if isinstance(v, list):
                for i, e in enumerate(v):
                    _number(e, f"{path}.{k}[{i}]")
            else:
                _number(v, f"{path}.{k}")


def _fitted_spec(d, task: Task, path: str) -> FittedSpec:
    _keys(d, {"v_tilde", "rows", "base", "data", "controls", "affine", "source"}, path, {"v_tilde", "data"})
    source = d.get("source", "deterministic")
    if source not in ("deterministic", "noisy"):
        raise SpecError(f"{path}.source", f"expected deterministic or noisy, found {source!r}")
    S = task.plant.sym
    names = {**{n: S[n] for n in S.states + S.controls + S.params}, **task.plant.signals}
    v = ca.vertcat(*_vector_of_exprs(d["v_tilde"], None, names, f"{path}.v_tilde"))
    rows = d.get("rows")
    if rows is not None:
        _need(rows, list, f"{path}.rows", "list of output names")
        bad = [r for r in rows if r not in task.outputs]
        if bad:
            raise SpecError(f"{path}.rows", f"unknown output {bad[0]!r}; outputs: {', '.join(task.outputs)}")
        rows = tuple(rows)
    base = d.get("base")
    bases = {None: None, "point_mass": HighLevelModel.point_mass, "integrator": HighLevelModel.integrator}
    if not (base is None or isinstance(base, str)) or base not in bases:
        raise SpecError(f"{path}.base", f"expected point_mass or integrator, found {base!r}")
    if rows is not None and base is None:
        raise SpecError(f"{path}.base", "fitting only some rows needs a base model for the others")
    controls = d.get("controls", "applied")
    if controls not in ("applied", "commanded"):
        raise SpecError(f"{path}.controls", f"expected applied or commanded, found {controls!r}")
    affine = d.get("affine", True)
    if not isinstance(affine, bool):
        raise SpecError(f"{path}.affine", f"expected true or false, found {affine!r}")
    return FittedSpec(v, rows, bases[base], d["data"], controls, affine, source)


def _noise(v) -> dict:
    v = {} if v is None else v
    _keys(v, {"sigma", "rollouts", "seed", "clip"}, "noise")
    sigma = float(_number(v.get("sigma", 0.0), "noise.sigma"))
    if sigma < 0:
        raise SpecError("noise.sigma", f"must be >= 0, found {sigma}")
    rollouts = int(_number(v.get("rollouts", 100 if sigma > 0 else 0), "noise.rollouts", integer=True))
    if rollouts < 0 or rollouts > 1_000_000:
        raise SpecError("noise.rollouts", f"must be between 0 and 1e6, found {rollouts}")
    seed = int(_number(v.get("seed", 0), "noise.seed", integer=True))
    if seed < 0:
        raise SpecError("noise.seed", "must be >= 0")
    clip = v.get("clip", True)
    if not isinstance(clip, bool):
        raise SpecError("noise.clip", f"expected true or false, found {clip!r}")
    return {"sigma": sigma, "rollouts": rollouts, "seed": seed, "clip": clip}


def _flags(v, path: str, allowed: dict) -> dict:
    v = {} if v is None else v
    _keys(v, set(allowed), path)
    out = dict(allowed)
    for k, val in v.items():
        if not isinstance(val, type(allowed[k])) or isinstance(val, bool) != isinstance(allowed[k], bool):
            raise SpecError(f"{path}.{k}", f"expected {type(allowed[k]).__name__}, found {val!r}"[:200])
        out[k] = val
    return out


def _lowlevel(v, path: str = "task.lowlevel") -> dict:
    v = {} if v is None else v
    _keys(v, {"form", "predictive", "lambda1", "lambda2", "clarabel"}, path)
    from ..lowlevel import FORMS
    from ..derive import PREDICTIVE_MODES
    if v.get("form") is not None and v["form"] not in FORMS:
        raise SpecError(f"{path}.form", f"expected one of {', '.join(FORMS)}, found {v['form']!r}")
    if v.get("predictive", "auto") not in PREDICTIVE_MODES:
        raise SpecError(f"{path}.predictive", f"expected one of {', '.join(PREDICTIVE_MODES)}, found {v['predictive']!r}")
    for k in ("lambda1", "lambda2"):
        if v.get(k) is not None:
            _number(v[k], f"{path}.{k}", positive=True)
    if v.get("clarabel") is not None:
        _need(v["clarabel"], dict, f"{path}.clarabel", "Clarabel settings")
    return dict(v)


def _targets(doc: dict, params: dict) -> list[dict]:
    t = doc.get("targets")
    if t is None:
        return [dict(params)]
    _need(t, list, "targets", "targets")
    if not t:
        raise SpecError("targets", "the list of targets is empty")
    out = []
    for i, entry in enumerate(t):
        m = _number_map(entry, f"targets[{i}]")
        unknown = set(m) - set(params)
        if unknown:
            raise SpecError(f"targets[{i}].{sorted(unknown)[0]}", f"not a declared study parameter; "
                            f"declare it under parameters (declared: {', '.join(params) or '(none)'})")
        out.append({**params, **m})
    return out


def _check_option(value, default, path: str):
    if default is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise SpecError(path, f"expected true or false, found {value!r}"[:200])
    elif isinstance(default, (int, float)):
        kind = int if isinstance(default, int) else (int, float)
        if isinstance(value, bool) or not isinstance(value, kind):
            raise SpecError(path, f"expected {'an integer' if kind is int else 'a number'}, found {value!r}"[:200])
        _number(value, path)
    elif isinstance(default, list):
        _need(value, list, path, "list")
        if default:
            for i, v in enumerate(value):
                _check_option(v, default[0], f"{path}[{i}]")
    elif isinstance(default, str):
        _need(value, str, path, "string")
    elif isinstance(default, dict):
        _need(value, dict, path, "mapping")
    return value


def _build_paper_study(doc: dict) -> Study:
    from ..studies import STUDIES
    _keys(doc, {"name", "description", "study", "outputs"}, "", {"study"})
    st = _need(doc["study"], dict, "study", "study")
    typ = st.get("type")
    if not isinstance(typ, str) or typ not in STUDIES:
        raise SpecError("study.type", f"expected one of {', '.join(sorted(STUDIES))}, found {typ!r}")
    spec_t = STUDIES[typ]
    _keys(st, {"type", *spec_t.defaults}, "study")
    opts = {k: _check_option(st.get(k, d), d, f"study.{k}") for k, d in spec_t.defaults.items()}
    if spec_t.validate is not None:
        spec_t.validate(opts)
    name = doc.get("name", typ)
    return Study(name=str(name), description=str(doc.get("description", "")), spec=doc, problems=[],
                 target_params=[], models=[], lowlevel={}, controllers=[], noise={"seed": opts.get("seed"),
                 "rollouts": 0, "sigma": 0.0, "clip": True},
                 outputs=_flags(doc.get("outputs"), "outputs", {"figures": True, "trajectories": True}),
                 analysis={"ucm": False}, paper_study=(typ, opts))


def build_study(doc: dict, base_dir: str | Path | None = None) -> Study:
    """Validate a spec document and build its objects. Raises SpecError on any problem.

    ``base_dir``: the directory model files (``plant: {urdf: ...}``) are resolved in, the spec
    file's own directory when loaded with :func:`load_study`."""
    if isinstance(doc, dict) and "study" in doc:
        return _build_paper_study(doc)
    _keys(doc, TOP_KEYS | {"study"}, "", {"plant", "task", "horizon", "x0"})
    name = doc.get("name", "problem")
    if not isinstance(name, str):
        raise SpecError("name", f"expected a string, found {name!r}")
    params = _number_map(doc.get("parameters", {}) or {}, "parameters")
    plant = (build_file_plant(doc["plant"], params, base_dir) if is_file_plant(doc["plant"])
             else _build_plant(doc["plant"], params))
    task, target = _build_task(_need(doc["task"], dict, "task", "task"), plant)
    model_spec = doc["task"].get("model")
    lowlevel = _lowlevel(doc["task"].get("lowlevel"))
    cost = _build_cost(doc.get("cost"), task)
    hz = doc["horizon"]
    _keys(hz, {"steps", "dt"}, "horizon", {"steps", "dt"})
    steps = int(_number(hz["steps"], "horizon.steps", integer=True))
    if not 1 <= steps <= 10_000_000:
        raise SpecError("horizon.steps", f"must be an integer between 1 and 1e7, found {steps}")
    dt = float(_number(hz["dt"], "horizon.dt", positive=True))
    integ = doc.get("integrator", "euler")
    if integ not in INTEGRATORS:
        raise SpecError("integrator", f"expected one of {', '.join(INTEGRATORS)}, found {integ!r}")
    controllers = _controllers(doc.get("controllers"))
    apply_state_bounds(controllers, plant)
    plant_params = {k: v for k, v in zip(plant.sym.params, plant.sym.defaults)}
    problems, models, y_targets, tparams = [], [], [], _targets(doc, params)
    for i, tp in enumerate(tparams):
        p = plant.sym.param_vector({**plant_params, **tp})
        try:
            prob = Problem(plant, task, cost, dt=dt, steps=steps, x0=_x0(doc["x0"], plant, p),
                           params=tp, integrator=integ, name=name)
        except DimensionError as exc:
            raise SpecError("cost.R" if "cost R" in str(exc) else "x0", str(exc)) from None
        except ModelError as exc:
            where = "plant" if exc.part.startswith("plant") else "task.h" if exc.part.startswith("task") else "cost"
            raise SpecError(where, str(exc)) from None
        problems.append(prob)
        yt = (np.array(ca.Function("yt", [plant.sym.p], [ca.vertcat(*target)])(p), float).ravel()
              if target is not None else None)
        y_targets.append(yt)
    models = [_build_model(model_spec, task, "task.model")]
    for c in controllers:
        if c.type == "hierarchical":
            _hierarchical_variant(c, doc, plant, task, problems, model_spec, lowlevel)
    return Study(name=name, description=str(doc.get("description", "")), spec=doc,
                 problems=problems, target_params=tparams, models=models, lowlevel=lowlevel,
                 controllers=controllers, noise=_noise(doc.get("noise")),
                 outputs=_flags(doc.get("outputs"), "outputs", {"figures": True, "trajectories": True}),
                 analysis=_flags(doc.get("analysis"), "analysis", {"ucm": False}),
                 y_target=y_targets)


def _hierarchical_variant(c: ControllerSpec, doc: dict, plant: Plant, task: Task,
                          problems: list[Problem], model_spec, lowlevel: dict) -> None:
    """A hierarchical controller may bring its own y map (``task:``), model and low level.

    Its cost is the spec's cost section parsed again on its outputs (eq. 4), so the same
    q(t, x) is charged; its problems are stored in ``options['_problems']``."""
    o = c.options
    own = o.get("task")
    if own is not None:
        _need(own, dict, f"{c.path}.task", "task")
        vtask, _ = _build_task(own, plant, f"{c.path}.task")
        try:
            vcost = _build_cost(doc.get("cost"), vtask)
        except SpecError as exc:
            raise SpecError(exc.path, f"{exc.detail} (cost parsed on the outputs of {c.path}.task)") from None
        try:
            o["_problems"] = [Problem(plant, vtask, vcost, dt=pr.dt, steps=pr.steps, x0=pr.x0, params=pr.params,
                                      integrator=pr.integrator, name=pr.name) for pr in problems]
        except ModelError as exc:
            raise SpecError(f"{c.path}.task.h" if exc.part.startswith("task") else "cost", str(exc)) from None
        task = vtask
        model_spec = own.get("model", model_spec)
        lowlevel = {**lowlevel, **_lowlevel(own.get("lowlevel"), f"{c.path}.task.lowlevel")}
    if o.get("model") is not None:
        model_spec = o["model"]
    mpath = f"{c.path}.model" if o.get("model") is not None else (f"{c.path}.task.model" if own is not None else "task.model")
    if isinstance(model_spec, dict) and set(model_spec) == {"fitted"}:
        o["_fitted"] = _fitted_spec(_need(model_spec["fitted"], dict, f"{mpath}.fitted", "fitted model"),
                                    task, f"{mpath}.fitted")
        model_spec = None        # placeholder until the fit replaces it
    o["_model"] = _build_model(model_spec, task, mpath)
    o["_lowlevel"] = {**lowlevel, **_lowlevel(o.get("lowlevel"), f"{c.path}.lowlevel")}


def load_study(path: str | Path, overrides: list[str] | None = None) -> Study:
    """Read, override (``--set``) and build a spec."""
    doc = apply_overrides(load_spec(path), overrides or [])
    try:
        return build_study(doc, Path(path).parent)
    except SpecError:
        raise
    except HocpError as exc:
        raise SpecError("", str(exc)) from None
