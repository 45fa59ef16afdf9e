"""Load a YAML problem spec into hocp objects, validating every key (docs/spec.md).

Errors are :class:`~hocp.errors.SpecError` with the YAML key path, e.g.
``plant.B[1][0]: unknown name 'vv'; declared: p, v, mass``.
"""
from __future__ import annotations

import copy
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import DimensionError, HocpError, ModelError, SpecError
from ..interface import HighLevelModel
from ..highlevel.trajopt import GAIN_CANDIDATES, TRAINING_ROLLOUTS
from ..optimal.noise import TRAINING_ROLLOUTS as REFERENCE_ROLLOUTS
from ..optimal.solvers import DEFAULT_SOLVER, SOLVERS
from ..model import INTEGRATORS, Plant, Problem, Task
from .models import apply_state_bounds, build_file_plant, is_file_plant
from .sections import _build_cost, _build_model, _build_plant, _build_task, _vector_of_exprs, _x0
from .options import (CLARABEL_OPTIONS, IPOPT_OPTIONS, check_bounds, check_matrix, check_solver_options, check_vector)
from .safeyaml import brief, parse_yaml, read_yaml_file
from .settings import AnalysisSettings, NoiseSettings, OutputSettings
from ..status import UNREACHED_RTOL
from .validate import (MAX_CONTROLLERS, MAX_DT, MAX_ROLLOUTS, MAX_SIGMA, MAX_SIM_STEPS, MAX_STEPS, MAX_TARGETS,
                       MAX_TRAJECTORY_VALUES, _keys, _need, _number, _number_map, check_document, check_text)

__all__ = ["Study", "PaperStudy", "ControllerSpec", "load_spec", "load_study", "build_study", "apply_overrides",
           "CONTROLLER_TYPES"]

TOP_KEYS = {"name", "description", "plant", "parameters", "targets", "task", "cost", "horizon",
            "integrator", "x0", "controllers", "noise", "outputs", "analysis"}
CONTROLLER_TYPES = ("hierarchical", "state_lq", "optimal")
_CONTROLLER_KEYS = {
    "hierarchical": {"type", "label", "design", "R_v", "model", "lowlevel", "task", "trajopt", "noise_aware"},
    "state_lq": {"type", "label", "x_target", "Q", "QN"},
    "optimal": {"type", "label", "noise_aware", "ipopt", "init", "expand", "x_lb", "x_ub", "starts", "search", "solver"},
}


#: trajopt options that are words: ``starts`` (v = 0 and the LQ start, or v = 0 only) and
#: ``tune_gains`` (choose the feedback gains under the spec's noise, hocp.runner)
TRAJOPT_WORDS = {"starts": ("auto", "none"), "tune_gains": (True, False)}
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
    """One entry of ``controllers``: its type, label, the spec's options as written (vetted),
    its path in the spec, and what the loader built for a hierarchical one: ``problems`` (one
    per target, when it has a ``task:`` of its own; None: the study's), ``model`` (its
    high-level model; None: the study's), ``lowlevel`` (the low level's keyword settings) and
    ``fitted`` (a fitted model's recipe, or None)."""

    type: str
    label: str
    options: dict
    path: str
    problems: list | None = None
    model: HighLevelModel | None = None
    lowlevel: dict = field(default_factory=dict)
    fitted: FittedSpec | None = None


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
    noise: NoiseSettings
    outputs: OutputSettings
    analysis: AnalysisSettings
    y_target: list[np.ndarray | None] = field(default_factory=list)
    #: ``task.tolerance``: the share of the task's scale an output may miss its target by at the
    #: end before its entry is ``unreached``
    y_tolerance: float = UNREACHED_RTOL

    @property
    def seed(self) -> int:
        """The seed the run's summary records: ``noise.seed``."""
        return self.noise.seed


@dataclass
class PaperStudy:
    """A loaded ``study:`` spec: one of the paper's registered experiments
    (:data:`hocp.studies.STUDIES`) with its options checked against the study type's
    defaults. It runs as a whole (:func:`hocp.runner.run_study` calls the study's ``run``),
    not controller by controller as a :class:`Study` does."""

    name: str
    description: str
    spec: dict
    type: str                 # the key of hocp.studies.STUDIES
    options: dict             # every option of the type, validated (defaults filled in)
    outputs: OutputSettings
    #: ``hocp run --codegen``: compile the study's trajectory optimisers to C (Figure 6's, with
    #: its reference's iLQG; the other studies have no compiled path)
    codegen: bool = False

    @property
    def seed(self) -> int | None:
        """The seed the run's summary records: the study's ``seed`` option (None if it has none)."""
        return self.options.get("seed")


def _yaml(text: str):
    """Parse a YAML value (a spec or a ``--set`` value) with the bounded YAML 1.2 loader
    (:mod:`hocp.spec.safeyaml`); errors are SpecError."""
    return parse_yaml(text)


def load_spec(path: str | Path) -> dict:
    """Read a YAML spec file (size checked before reading, bounded YAML 1.2 loader: no alias
    bombs, duplicate keys or YAML 1.1 number forms); errors become SpecError."""
    doc = read_yaml_file(path)
    if not isinstance(doc, dict):
        raise SpecError("(top level)", f"{path}: the spec must be a YAML mapping, found {type(doc).__name__}")
    return _unshare(doc)


def _unshare(v):
    """A copy in which a YAML alias is its own copy of the anchored value (bounded: the reader
    refused documents that expand beyond MAX_NODES), so that ``--set`` changes one place only."""
    if isinstance(v, dict):
        return {k: _unshare(e) for k, e in v.items()}
    if isinstance(v, list):
        return [_unshare(e) for e in v]
    return v


_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _split_path(path: str) -> list:
    """``a.b[0].c`` -> ['a', 'b', 0, 'c']; anything malformed is a SpecError."""
    if not path:
        raise SpecError("--set", "empty key path (expected key.path=value)")
    if len(path) > 500:
        raise SpecError("--set", "key path longer than 500 characters")
    parts: list = []
    for chunk in path.split("."):
        if not chunk:
            raise SpecError(path, "--set: empty key between dots (expected key.path[index]=value)")
        m = _KEY.match(chunk)
        if not m:
            raise SpecError(path, f"--set: {chunk!r} does not start with a key name (letters, digits, _ and -)")
        parts.append(m.group(0))
        rest = chunk[m.end():]
        while rest:
            im = re.match(r"\[(\d{1,9})\]", rest)
            if not im:
                raise SpecError(path, f"--set: malformed index {brief(rest, 40)} (expected [non-negative integer])")
            parts.append(int(im.group(1)))
            rest = rest[im.end():]
    return parts


def apply_overrides(doc: dict, overrides: list[str]) -> dict:
    """Apply ``key.path=value`` overrides (value parsed as YAML) to a copy of ``doc``."""
    doc = copy.deepcopy(doc)
    for item in overrides or []:
        if not isinstance(item, str) or "=" not in item:
            raise SpecError(brief(item, 60), "--set expects key.path=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        parts = _split_path(key)
        try:
            value = parse_yaml(raw, f"--set {key}")
        except SpecError as exc:
            raise SpecError(key, f"--set: cannot use the value: {exc.detail}") from None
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


def _controllers(v, plant: Plant | None = None) -> list[ControllerSpec]:
    if v is None:
        v = ["hierarchical"]
    _need(v, list, "controllers", "controllers")
    if not v:
        raise SpecError("controllers", "at least one controller is required")
    if len(v) > MAX_CONTROLLERS:
        raise SpecError("controllers", f"{len(v)} controllers (limit {MAX_CONTROLLERS})")
    out, labels = [], set()
    for i, c in enumerate(v):
        path = f"controllers[{i}]"
        if isinstance(c, str):
            c = {"type": c}
        _need(c, dict, path, "controller")
        typ = c.get("type")
        if typ not in CONTROLLER_TYPES:
            raise SpecError(f"{path}.type", f"expected one of {', '.join(CONTROLLER_TYPES)}, found {brief(typ)}")
        _keys(c, _CONTROLLER_KEYS[typ], path)
        label = c.get("label", typ)
        if (not isinstance(label, str) or not label or len(label) > 100 or not label.isascii()
                or not all(ch.isalnum() or ch in "_-" for ch in label)):
            raise SpecError(f"{path}.label", f"labels are non-empty (at most 100 characters) and use letters, "
                            f"digits, _ and -; found {brief(label)}")
        if label in labels:
            raise SpecError(f"{path}.label", f"label {label!r} used twice; give each controller its own label")
        if typ == "hierarchical":
            _check_hierarchical(c, path, labels)
        if typ == "optimal":
            c = _check_optimal(c, path, plant)
        if typ == "state_lq":
            c = _check_state_lq(c, path, plant)
        init = c.get("init", "zero")
        if typ == "optimal" and (not isinstance(init, str) or init not in {"zero", *labels}):
            raise SpecError(f"{path}.init", f"expected 'zero' or the label of a controller listed "
                            f"before this one ({', '.join(sorted(labels)) or 'none'}), found {brief(c.get('init'))}")
        labels.add(label)
        out.append(ControllerSpec(typ, label, {k: val for k, val in c.items() if k not in ("type", "label")}, path))
    return out


#: the designs of a hierarchical controller; unnamed, ``auto`` (hocp.highlevel.auto)
DESIGNS, DEFAULT_DESIGN = ("auto", "lq", "trajopt"), "auto"


def design_of(options: dict) -> str:
    """The design of a hierarchical controller's options (``auto`` when none is named)."""
    return options.get("design", DEFAULT_DESIGN)


def optimises_v(options: dict) -> bool:
    """Whether a hierarchical design optimises v through the augmented plant (trajopt, auto)."""
    return design_of(options) in ("trajopt", "auto")


def _check_hierarchical(c: dict, path: str, labels: set) -> None:
    design = design_of(c)
    if not isinstance(design, str) or design not in DESIGNS:
        raise SpecError(f"{path}.design", f"expected auto, lq or trajopt, found {brief(design)}")
    tro = c.get("trajopt")
    if tro is not None:
        _need(tro, dict, f"{path}.trajopt", "trajectory-optimisation options")
        _keys(tro, set(TRAJOPT_KEYS) | set(TRAJOPT_WORDS), f"{path}.trajopt")
        if design == "lq":
            raise SpecError(f"{path}.trajopt", "trajopt options need design: trajopt or auto")
        for k, allowed in TRAJOPT_WORDS.items():
            if k in tro and not any(tro[k] is a or (isinstance(a, str) and tro[k] == a) for a in allowed):
                raise SpecError(f"{path}.trajopt.{k}", f"expected one of {', '.join(map(str, allowed))}, "
                                f"found {brief(tro[k])}")
        for k, v in tro.items():
            if k in TRAJOPT_WORDS:
                continue
            _number(v, f"{path}.trajopt.{k}", positive=k not in ("mu0", "ftol"), integer=TRAJOPT_KEYS[k] is int)
            if v < 0:
                raise SpecError(f"{path}.trajopt.{k}", f"must be >= 0, found {brief(v)}")
        if tro.get("max_iter", 1) > 100_000:
            raise SpecError(f"{path}.trajopt.max_iter", f"must be at most 100000, found {tro['max_iter']}")
        mu0, mu_max = tro.get("mu0", 0.0), tro.get("mu_max", 1e10)     # HighLevelTrajOpt's defaults
        if not mu0 < mu_max:
            raise SpecError(f"{path}.trajopt.{'mu0' if 'mu0' in tro else 'mu_max'}",
                            f"need mu0 < mu_max (the regularisation's start below its cap), found mu0 = {mu0:g}, "
                            f"mu_max = {mu_max:g}")
    _check_noise_aware(c, path)
    if c.get("noise_aware", False) is not False and design == "lq":
        raise SpecError(f"{path}.noise_aware", "noise-aware gains need design: trajopt or auto (the reduced LQ "
                        "of design: lq has no model of the plant's noise)")
    for where in (c.get("model"), (c.get("task") or {}).get("model") if isinstance(c.get("task"), dict) else None):
        if isinstance(where, dict) and "fitted" in where:
            data = where["fitted"].get("data") if isinstance(where["fitted"], dict) else None
            if not isinstance(data, str) or data not in labels:
                raise SpecError(f"{path}.model.fitted.data", f"expected the label of a controller listed before "
                                f"this one ({', '.join(sorted(labels)) or 'none'}), found {brief(data)}")


def _check_noise_aware(c: dict, path: str) -> None:
    """``noise_aware``: true (the spec's noise.sigma), false, or a sigma >= 0."""
    na = c.get("noise_aware", False)
    if not isinstance(na, bool):
        _number(na, f"{path}.noise_aware")
        if not 0 <= na <= MAX_SIGMA:
            raise SpecError(f"{path}.noise_aware", f"expected true, false or a sigma in [0, {MAX_SIGMA:g}], found {brief(na)}")


def noise_aware_sigma(options: dict, noise: dict, default: bool = False) -> float:
    """The sigma a controller is designed for: ``noise_aware: true`` means the spec's
    ``noise.sigma``, a number is that sigma, false is 0; unset, ``default`` (false for a
    hierarchy, true for an optimum: its reference under noise)."""
    na = options.get("noise_aware", default)
    if isinstance(na, bool):
        return float(noise.sigma) if na else 0.0
    return float(na)


def _check_optimal(c: dict, path: str, plant: Plant | None) -> dict:
    """An ``optimal`` controller: the NLP ``solver`` (one of :data:`~hocp.optimal.solvers.SOLVERS`),
    vetted IPOPT options (:data:`~hocp.spec.options.IPOPT_OPTIONS`; no file or library options;
    only with solver ipopt), state bounds (a number or one per state, +-inf allowed,
    lower <= upper). Returns the entry with its bounds as float lists."""
    c = dict(c)
    if c.get("ipopt") is not None:
        c["ipopt"] = check_solver_options(c["ipopt"], IPOPT_OPTIONS, f"{path}.ipopt", "IPOPT")
    if not isinstance(c.get("expand", True), bool):
        raise SpecError(f"{path}.expand", f"expected true or false, found {brief(c['expand'])}")
    solver = c.get("solver", DEFAULT_SOLVER)
    if not isinstance(solver, str) or solver not in SOLVERS:
        raise SpecError(f"{path}.solver", f"expected one of {', '.join(SOLVERS)} (default {DEFAULT_SOLVER}), "
                        f"found {brief(solver)}")
    if solver != "ipopt" and c.get("ipopt") is not None:
        raise SpecError(f"{path}.ipopt", f"ipopt options apply to solver: ipopt; this controller's solver is {solver}")
    if c.get("search") is not None:
        _need(c["search"], dict, f"{path}.search", "mapping of random, hops, windings")
        _keys(c["search"], {"random", "hops", "windings"}, f"{path}.search")
        for k, v in c["search"].items():
            n = _number(v, f"{path}.search.{k}", integer=True)
            if not 0 <= n <= 200:
                raise SpecError(f"{path}.search.{k}", f"must be an integer between 0 and 200, found {brief(v)}")
    if c.get("starts", "auto") not in ("auto", "none") or not isinstance(c.get("starts", "auto"), str):
        raise SpecError(f"{path}.starts", f"expected auto (zero, rest, a continuation on R and every other "
                        f"controller's rollout) or none (init alone), found {brief(c.get('starts'))}")
    _check_noise_aware(c, path)
    n_x = plant.n_x if plant is not None else None
    lb, ub = check_bounds(c.get("x_lb"), c.get("x_ub"), n_x, f"{path}.x_lb", f"{path}.x_ub", "state",
                          plant.sym.states if plant is not None else None)
    for k, v in (("x_lb", lb), ("x_ub", ub)):
        if v is not None:
            c[k] = v if isinstance(v, list) or n_x is None else [v] * n_x
    return c


def _check_state_lq(c: dict, path: str, plant: Plant | None) -> dict:
    """A ``state_lq`` controller: ``x_target`` n_x numbers, ``Q`` / ``QN`` symmetric positive
    semidefinite n_x x n_x (a number or a diagonal list also accepted), as float lists."""
    if plant is None:
        return c
    c = dict(c)
    n = plant.n_x
    if c.get("x_target") is not None:
        c["x_target"] = check_vector(c["x_target"], n, f"{path}.x_target", "x_target (one value per state)")
    for k in ("Q", "QN"):
        if c.get(k) is not None:
            c[k] = check_matrix(c[k], n, f"{path}.{k}", f"{k} (state-cost Hessian)", definite="psd").tolist()
    return c


def _fitted_spec(d, task: Task, path: str) -> FittedSpec:
    _keys(d, {"v_tilde", "rows", "base", "data", "controls", "affine", "source"}, path, {"v_tilde", "data"})
    source = d.get("source", "deterministic")
    if source not in ("deterministic", "noisy"):
        raise SpecError(f"{path}.source", f"expected deterministic or noisy, found {brief(source)}")
    S = task.plant.sym
    names = {**{n: S[n] for n in S.states + S.controls + S.params}, **task.plant.signals}
    v = ca.vertcat(*_vector_of_exprs(d["v_tilde"], None, names, f"{path}.v_tilde"))
    rows = d.get("rows")
    if rows is not None:
        _need(rows, list, f"{path}.rows", "list of output names")
        bad = [r for r in rows if r not in task.outputs]
        if bad:
            raise SpecError(f"{path}.rows", f"unknown output {brief(bad[0])}; outputs: {', '.join(task.outputs)}")
        rows = tuple(rows)
    base = d.get("base")
    bases = {None: None, "point_mass": HighLevelModel.point_mass, "integrator": HighLevelModel.integrator}
    if not (base is None or isinstance(base, str)) or base not in bases:
        raise SpecError(f"{path}.base", f"expected point_mass or integrator, found {brief(base)}")
    if rows is not None and base is None:
        raise SpecError(f"{path}.base", "fitting only some rows needs a base model for the others")
    controls = d.get("controls", "applied")
    if controls not in ("applied", "commanded"):
        raise SpecError(f"{path}.controls", f"expected applied or commanded, found {brief(controls)}")
    affine = d.get("affine", True)
    if not isinstance(affine, bool):
        raise SpecError(f"{path}.affine", f"expected true or false, found {brief(affine)}")
    return FittedSpec(v, rows, bases[base], d["data"], controls, affine, source)


def _noise(v) -> NoiseSettings:
    v = {} if v is None else v
    _keys(v, {"sigma", "rollouts", "seed", "clip"}, "noise")
    sigma = float(_number(v.get("sigma", 0.0), "noise.sigma"))
    if not 0 <= sigma <= MAX_SIGMA:
        raise SpecError("noise.sigma", f"must be between 0 and {MAX_SIGMA:g} (limit), found {sigma:g}")
    rollouts = int(_number(v.get("rollouts", 100 if sigma > 0 else 0), "noise.rollouts", integer=True))
    if rollouts < 0 or rollouts > MAX_ROLLOUTS:
        raise SpecError("noise.rollouts", f"must be between 0 and {MAX_ROLLOUTS} (limit), found {rollouts}")
    seed = int(_number(v.get("seed", 0), "noise.seed", integer=True))
    if not 0 <= seed < 2**63:
        raise SpecError("noise.seed", f"must be an integer between 0 and 2**63 - 1, found {brief(seed)}")
    clip = v.get("clip", True)
    if not isinstance(clip, bool):
        raise SpecError("noise.clip", f"expected true or false, found {brief(clip)}")
    return NoiseSettings(sigma=sigma, rollouts=rollouts, seed=seed, clip=clip)


def _flags(v, path: str, allowed: dict) -> dict:
    v = {} if v is None else v
    _keys(v, set(allowed), path)
    out = dict(allowed)
    for k, val in v.items():
        if not isinstance(val, type(allowed[k])) or isinstance(val, bool) != isinstance(allowed[k], bool):
            raise SpecError(f"{path}.{k}", f"expected {type(allowed[k]).__name__}, found {brief(val)}")
        out[k] = val
    return out


def _lowlevel(v, path: str = "task.lowlevel") -> dict:
    v = {} if v is None else v
    _keys(v, {"form", "predictive", "lambda1", "lambda2", "clarabel", "state_bounds"}, path)
    from ..lowlevel import FORMS
    from ..derive import PREDICTIVE_MODES
    if v.get("form") is not None and (not isinstance(v["form"], str) or v["form"] not in FORMS):
        raise SpecError(f"{path}.form", f"expected one of {', '.join(FORMS)}, found {brief(v['form'])}")
    pm = v.get("predictive", "auto")
    if not isinstance(pm, str) or pm not in PREDICTIVE_MODES:
        raise SpecError(f"{path}.predictive", f"expected one of {', '.join(PREDICTIVE_MODES)}, found {brief(pm)}")
    for k in ("lambda1", "lambda2"):
        if v.get(k) is not None:
            _number(v[k], f"{path}.{k}", positive=True)
    sb = v.get("state_bounds", "auto")
    if not isinstance(sb, str) or sb not in ("auto", "none"):
        raise SpecError(f"{path}.state_bounds", f"expected auto (the model file's joint ranges and velocity "
                        f"limits) or none, found {brief(sb)}")
    v = dict(v)
    if v.get("clarabel") is not None:
        v["clarabel"] = check_solver_options(v["clarabel"], CLARABEL_OPTIONS, f"{path}.clarabel", "Clarabel")
    return v


def _targets(doc: dict, params: dict) -> list[dict]:
    t = doc.get("targets")
    if t is None:
        return [dict(params)]
    _need(t, list, "targets", "targets")
    if not t:
        raise SpecError("targets", "the list of targets is empty")
    if len(t) > MAX_TARGETS:
        raise SpecError("targets", f"{len(t)} targets (limit {MAX_TARGETS})")
    out = []
    for i, entry in enumerate(t):
        m = _number_map(_need(entry, dict, f"targets[{i}]", "target (a mapping parameter -> value)"),
                        f"targets[{i}]", names=False)
        unknown = set(m) - set(params)
        if unknown:
            raise SpecError(f"targets[{i}].{sorted(unknown)[0]}", f"not a declared study parameter; "
                            f"declare it under parameters (declared: {', '.join(params) or '(none)'})")
        out.append({**params, **m})
    return out


def _check_option(value, default, path: str, element=None):
    """``value`` checked against the kind of ``default`` (``element``: the kind of a list's
    entries when the default list is empty)."""
    if default is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise SpecError(path, f"expected true or false, found {brief(value)}")
    elif isinstance(default, (int, float)):
        kind = int if isinstance(default, int) else (int, float)
        if isinstance(value, bool) or not isinstance(value, kind):
            raise SpecError(path, f"expected {'an integer' if kind is int else 'a number'}, found {brief(value)}")
        _number(value, path)
        key = path.rsplit(".", 1)[-1]
        if (key == "seed" or key.endswith("_seed")) and not 0 <= value < 2**63:
            raise SpecError(path, f"a seed is an integer between 0 and 2**63 - 1, found {brief(value)}")
        if (key in ("rollouts", "samples", "steps", "targets", "n_targets") or key.endswith("_rollouts")
                or key.endswith("_starts") or key.endswith("_iter") or key.endswith("_restarts")) and value < 0:
            raise SpecError(path, f"must be >= 0, found {brief(value)}")
    elif isinstance(default, list):
        _need(value, list, path, "list")
        if len(value) > 1000:
            raise SpecError(path, f"a list of {len(value):,} entries (limit 1000)")
        if default or element is not None:
            for i, v in enumerate(value):
                _check_option(v, default[0] if default else element, f"{path}[{i}]")
    elif isinstance(default, str):
        _need(value, str, path, "string")
    elif isinstance(default, dict):
        _need(value, dict, path, "mapping")
    return value


def _build_paper_study(doc: dict) -> PaperStudy:
    from ..studies import STUDIES
    _keys(doc, {"name", "description", "study", "outputs"}, "", {"study"})
    st = _need(doc["study"], dict, "study", "study")
    typ = st.get("type")
    if not isinstance(typ, str) or typ not in STUDIES:
        raise SpecError("study.type", f"expected one of {', '.join(sorted(STUDIES))}, found {brief(typ)}")
    spec_t = STUDIES[typ]
    _keys(st, {"type", *spec_t.defaults}, "study")
    opts = {k: _check_option(st.get(k, d), d, f"study.{k}", spec_t.element_types.get(k))
            for k, d in spec_t.defaults.items()}
    if spec_t.validate is not None:
        spec_t.validate(opts)
    name, description = _name_description(doc, typ)
    return PaperStudy(name=name, description=description, spec=doc, type=typ, options=opts,
                      outputs=OutputSettings(**_flags(doc.get("outputs"), "outputs", asdict(OutputSettings()))))


MAX_DESCRIPTION_CHARS = 20_000


def _name_description(doc: dict, default: str) -> tuple[str, str]:
    name = check_text(doc.get("name", default), "name")
    desc = doc.get("description", "")
    if desc is None:
        desc = ""
    if not isinstance(desc, str):
        raise SpecError("description", f"expected a string, found {type(desc).__name__} {brief(desc)}")
    if len(desc) > MAX_DESCRIPTION_CHARS:
        raise SpecError("description", f"longer than {MAX_DESCRIPTION_CHARS:,} characters ({len(desc):,})")
    return name, desc


def cached_study(doc: dict, base_dir: str | None = None, models_dir: str | None = None) -> "Study | PaperStudy":
    """The :class:`Study` of a spec document, built once per process
    (:func:`hocp.parallel.cached`; ``base_dir``: where its model files are resolved, the spec
    file's directory; ``models_dir``: the user's opt-in directory for model files outside it,
    default this worker's, :func:`hocp.parallel.worker_models_dir`)."""
    from ..parallel import cached, spec_key, worker_models_dir
    models_dir = worker_models_dir() if models_dir is None else models_dir
    key = [doc, base_dir] if models_dir is None else [doc, base_dir, models_dir]
    return cached("study:" + spec_key(key), lambda: build_study(copy.deepcopy(doc), base_dir, models_dir=models_dir))


def build_study(doc: dict, base_dir: str | Path | None = None, *, models_dir: str | Path | None = None) -> Study | PaperStudy:
    """Validate a spec document and build its objects. Raises SpecError on any problem.

    ``base_dir``: the directory model files (``plant: {urdf: ...}``) are resolved in, the spec
    file's own directory when loaded with :func:`load_study`; ``models_dir``: a directory
    outside it the user allows model files from (absolute paths, ``..``; see
    :mod:`hocp.spec.modelpaths`). The document is checked as a
    whole first (:func:`~hocp.spec.validate.check_document`: size, no NaN, +-inf only in
    bounds); ``Study.spec`` is its JSON-safe copy (infinite bounds as "inf" / "-inf"). A spec
    with a top-level ``study:`` gives a :class:`PaperStudy`, any other a :class:`Study`."""
    if not isinstance(doc, dict):
        raise SpecError("(top level)", f"the spec must be a mapping, found {type(doc).__name__} {brief(doc)}")
    doc = check_document(doc)
    if "study" in doc:
        return _build_paper_study(doc)
    _keys(doc, TOP_KEYS | {"study"}, "", {"plant", "task", "horizon", "x0"})
    name, description = _name_description(doc, "problem")
    params = _number_map(doc.get("parameters"), "parameters")
    plant = (build_file_plant(doc["plant"], params, base_dir, models_dir) if is_file_plant(doc["plant"])
             else _build_plant(doc["plant"], params))
    task, target = _build_task(_need(doc["task"], dict, "task", "task"), plant)
    tolerance = _tolerance(doc["task"].get("tolerance", UNREACHED_RTOL))
    model_spec = doc["task"].get("model")
    lowlevel = _lowlevel(doc["task"].get("lowlevel"))
    cost = _build_cost(doc.get("cost"), task)
    hz = doc["horizon"]
    _keys(hz, {"steps", "dt"}, "horizon", {"steps", "dt"})
    steps = int(_number(hz["steps"], "horizon.steps", integer=True))
    if not 1 <= steps <= MAX_STEPS:
        raise SpecError("horizon.steps", f"must be an integer between 1 and {MAX_STEPS:,} (limit), found {steps}")
    dt = float(_number(hz["dt"], "horizon.dt", positive=True))
    if dt > MAX_DT:
        raise SpecError("horizon.dt", f"must be at most {MAX_DT:g} s (limit), found {dt:g}")
    integ = doc.get("integrator", "euler")
    if not isinstance(integ, str) or integ not in INTEGRATORS:
        raise SpecError("integrator", f"expected one of {', '.join(INTEGRATORS)}, found {brief(integ)}")
    controllers = _controllers(doc.get("controllers"), plant)
    noise = _noise(doc.get("noise"))
    tparams = _targets(doc, params)
    _check_work(doc, plant, task, steps, controllers, noise)
    apply_state_bounds(controllers, plant)
    plant_params = {k: v for k, v in zip(plant.sym.params, plant.sym.defaults)}
    problems, models, y_targets = [], [], []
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
    models = [_build_model(model_spec, task, "task.model", problems[0])]
    for c in controllers:
        if c.type == "hierarchical":
            _hierarchical_variant(c, doc, plant, task, problems, model_spec, lowlevel)
            _check_hierarchical_design(c, problems, models[0])
    return Study(name=name, description=description, spec=doc,
                 problems=problems, target_params=tparams, models=models, lowlevel=lowlevel,
                 controllers=controllers, noise=noise,
                 outputs=OutputSettings(**_flags(doc.get("outputs"), "outputs", asdict(OutputSettings()))),
                 analysis=AnalysisSettings(**_flags(doc.get("analysis"), "analysis", asdict(AnalysisSettings()))),
                 y_target=y_targets, y_tolerance=tolerance)


def _tolerance(v) -> float:
    """``task.tolerance``: a number in (0, 1], the share of the task's scale (the largest error
    of any output along the rollout) an output may miss its target by at the end."""
    f = _number(v, "task.tolerance")
    if not 0 < f <= 1:
        raise SpecError("task.tolerance", f"expected a share of the task's scale in (0, 1], found {brief(v)}")
    return float(f)


def _check_work(doc: dict, plant: Plant, task: Task, steps: int, controllers: list, noise: NoiseSettings) -> None:
    """Estimate the run's work and memory up front (limits in :mod:`hocp.spec.validate`)."""
    n_targets = len(doc["targets"]) if isinstance(doc.get("targets"), list) else 1
    rollouts = noise.rollouts if noise.active else 0
    # a trajectory-optimised hierarchy under noise also runs training rollouts for each
    # candidate of its gains (hocp.highlevel.trajopt.tuned_policy), counted as more rollouts
    training = TRAINING_ROLLOUTS * len(GAIN_CANDIDATES)
    tuned = sum(1 for c in controllers if noise.sigma > 0 and c.type == "hierarchical"
                and optimises_v(c.options)
                and (c.options.get("trajopt") or {}).get("tune_gains", True) is not False)
    # an optimum's reference under noise simulates each of its candidates (the TVLQR and an
    # iLQG from the optimum, rest and every other controller) on its own training draws
    references = sum(1 for c in controllers if rollouts and c.type == "optimal"
                     and noise_aware_sigma(c.options, noise, default=True) > 0)
    ref_rollouts = REFERENCE_ROLLOUTS * (len(controllers) + 2) * references
    sim = steps * ((1 + rollouts) * len(controllers) + training * tuned + ref_rollouts) * n_targets
    if sim > MAX_SIM_STEPS:
        raise SpecError("horizon.steps", f"horizon.steps x ((1 + noise.rollouts) x controllers + {training} training "
                        f"rollouts x tuned hierarchies + the optima's {ref_rollouts} training rollouts) x targets = "
                        f"{steps:,} x ({1 + rollouts:,} x {len(controllers)} + {training} x {tuned} + {ref_rollouts}) x "
                        f"{n_targets} = {sim:.3g} simulated steps (limit {MAX_SIM_STEPS:.3g}); reduce "
                        "horizon.steps, noise.rollouts or targets")
    width = plant.n_x + plant.n_u + task.n_y
    values = rollouts * (steps + 1) * width
    if values > MAX_TRAJECTORY_VALUES:
        raise SpecError("noise.rollouts", f"noise.rollouts x (horizon.steps + 1) x (n_x + n_u + n_y) = {rollouts:,} x "
                        f"{steps + 1:,} x {width} = {values:.3g} stored values per controller ({8 * values / 2**30:.3g} "
                        f"GiB; limit {MAX_TRAJECTORY_VALUES:.3g}); reduce noise.rollouts or horizon.steps")


def _check_hierarchical_design(c: ControllerSpec, problems: list[Problem], main_model) -> None:
    """What the runner would refuse only after computing: R_v's shape and definiteness, the
    reduced LQ design's needs (an explicit model, costs on y), the low-level form's needs
    (``potential``: a g(x); ``clarabel:`` settings: the qp form), a fitted v~'s size."""
    o = c.options
    prob = (c.problems or problems)[0]
    plant, task = prob.plant, prob.task
    fitted = c.fitted
    model = c.model or main_model
    n_v = int(fitted.v_tilde.numel()) if fitted is not None else model.n_v
    if fitted is not None:
        vpath = f"{c.path}.model.fitted.v_tilde" if o.get("model") is not None else f"{c.path}.task.model.fitted.v_tilde"
        if n_v > plant.n_u:
            raise SpecError(vpath, f"{n_v} entries for {plant.n_u} controls: v~ is a function of the controls "
                            "and cannot have more independent entries than there are controls")
        if fitted.rows is not None and fitted.base_model is not None:
            base = fitted.base_model(task)
            kept = [i for i, n in enumerate(task.outputs) if n not in fitted.rows]
            if base.n_v != n_v and any(not base.G_expr[i, :].is_zero() for i in kept):
                raise SpecError(vpath, f"{n_v} entries, but the base model's G has {base.n_v} columns in the "
                                "rows that are not fitted; give as many entries as the base model's v")
    if o.get("R_v") is not None:
        o["R_v"] = check_matrix(o["R_v"], n_v, f"{c.path}.R_v", "R_v (high-level control-cost Hessian)",
                                definite="pd").tolist()
    design = design_of(o)
    if design == "lq":
        if fitted is None and model.implicit:
            raise SpecError(f"{c.path}.design", "design: lq (the reduced LQ, eq. 59) needs an explicit high-level "
                            "model; the implicit model has no f(y): use design: trajopt")
        cost = prob.cost
        if cost.q_y_expr is None and not ca.SX(cost.q_expr).is_zero():
            raise SpecError("cost.q", f"{c.path} (design: lq) needs the running cost written on the task outputs "
                            f"({', '.join(task.outputs)}), eq. 4; it is on the states; use design: trajopt")
        if cost.terminal_y_expr is None and not ca.SX(cost.terminal_expr).is_zero():
            raise SpecError("cost.terminal", f"{c.path} (design: lq) needs the terminal cost written on the task "
                            f"outputs ({', '.join(task.outputs)}); it is on the states; use design: trajopt")
    ll = c.lowlevel
    form = ll.get("form") or ("qp" if plant.bounded else "explicit")
    where = f"{c.path}.lowlevel" if (o.get("lowlevel") or {}) else (f"{c.path}.task.lowlevel" if o.get("task") else "task.lowlevel")
    if ll.get("clarabel") and form != "qp":
        raise SpecError(f"{where}.clarabel", f"Clarabel settings need the qp low-level form; the form is {form!r}")
    if form == "potential" and task.g_expr is None:
        from ..derive import activation_states
        if not activation_states(plant, prob.x0, prob.p):
            raise SpecError(f"{where}.form", "form: potential needs a task potential g (task.g, eq. 12-14)")
    if fitted is None:
        # build the low level once (cheap: no solve) so that whatever its constructor refuses
        # is a spec error now, not a failure after the earlier controllers ran
        from ..lowlevel import LowLevelController
        try:
            LowLevelController(prob, model, **dict(ll))
        except (HocpError, ValueError, TypeError) as exc:
            raise SpecError(where, f"{c.path}: the low level cannot be built: {brief(str(exc), 300)}") from None


def _hierarchical_variant(c: ControllerSpec, doc: dict, plant: Plant, task: Task,
                          problems: list[Problem], model_spec, lowlevel: dict) -> None:
    """A hierarchical controller may bring its own y map (``task:``), model and low level.

    Its cost is the spec's cost section parsed again on its outputs (eq. 4), so the same
    q(t, x) is charged; its problems are stored in ``c.problems``."""
    o = c.options
    own = o.get("task")
    if own is not None:
        _need(own, dict, f"{c.path}.task", "task")
        if "tolerance" in own:
            raise SpecError(f"{c.path}.task.tolerance", "the unreached check's tolerance is the study's: "
                            "set it once, in the top-level task")
        vtask, _ = _build_task(own, plant, f"{c.path}.task")
        try:
            vcost = _build_cost(doc.get("cost"), vtask)
        except SpecError as exc:
            raise SpecError(exc.path, f"{exc.detail} (cost parsed on the outputs of {c.path}.task)") from None
        try:
            c.problems = [Problem(plant, vtask, vcost, dt=pr.dt, steps=pr.steps, x0=pr.x0, params=pr.params,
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
        c.fitted = _fitted_spec(_need(model_spec["fitted"], dict, f"{mpath}.fitted", "fitted model"),
                                    task, f"{mpath}.fitted")
        model_spec = "integrator"        # placeholder until the fit replaces it
    c.model = _build_model(model_spec, task, mpath, (c.problems or problems)[0])
    c.lowlevel = {**lowlevel, **_lowlevel(o.get("lowlevel"), f"{c.path}.lowlevel")}


def load_study(path: str | Path, overrides: list[str] | None = None, *,
               models_dir: str | Path | None = None) -> Study | PaperStudy:
    """Read, override (``--set``) and build a spec (``models_dir``: as :func:`build_study`)."""
    doc = apply_overrides(load_spec(path), overrides or [])
    try:
        return build_study(doc, Path(path).parent, models_dir=models_dir)
    except SpecError:
        raise
    except HocpError as exc:
        raise SpecError("", brief(str(exc), 500)) from None
    except RecursionError:
        raise SpecError("", "the spec is nested too deeply") from None
    except (ValueError, TypeError, KeyError, IndexError, ArithmeticError) as exc:
        # an untrusted spec reaching a check the loader lacks: still a spec error, never a traceback
        raise SpecError("", f"invalid spec ({type(exc).__name__}: {brief(str(exc), 300)})") from None
