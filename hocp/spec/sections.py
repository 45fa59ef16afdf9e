"""Builders of the plant, task, high-level model, cost and initial state sections of a spec."""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import DimensionError, SpecError
from ..interface import HighLevelModel
from ..model import Cost, Plant, Task, symbols
from ..plants import PLANTS, make_plant
from .expr import parse_expr
from .options import check_bounds
from .safeyaml import brief
from .validate import (MAX_CONTROLS, MAX_OUTPUTS, MAX_STATES, _keys, _need, _number, _number_map,
                       check_names, check_text)

__all__ = ["_build_plant", "_build_task", "_build_model", "_build_cost", "_x0", "_vector_of_exprs",
           "_matrix_of_exprs"]


def _vector_of_exprs(v, n: int | None, names, path: str) -> list[ca.SX]:
    _need(v, list, path, "vector")
    if n is not None and len(v) != n:
        raise SpecError(path, f"expected {n} entries, found {len(v)}")
    return [parse_expr(e, names, f"{path}[{i}]") for i, e in enumerate(v)]


def _matrix_of_exprs(v, shape: tuple[int, int], names, path: str) -> ca.SX:
    _need(v, list, path, "matrix")
    if len(v) != shape[0]:
        raise SpecError(path, f"expected {shape[0]} rows (a {shape[0]} x {shape[1]} matrix), found {len(v)}")
    rows = []
    for i, row in enumerate(v):
        _need(row, list, f"{path}[{i}]", "matrix row")
        if len(row) != shape[1]:
            raise SpecError(f"{path}[{i}]", f"expected {shape[1]} columns, found {len(row)}")
        rows.append(ca.horzcat(*[parse_expr(e, names, f"{path}[{i}][{j}]") for j, e in enumerate(row)]))
    return ca.vertcat(*rows)


def _build_plant(d: dict, extra: dict) -> Plant:
    path = "plant"
    _need(d, dict, path, "plant")
    if "builtin" in d:
        _keys(d, {"builtin", "params"}, path, {"builtin"})
        name = _need(d["builtin"], str, "plant.builtin", "builtin plant name")
        if name not in PLANTS:
            raise SpecError("plant.builtin", f"unknown builtin plant {name!r}; available: {', '.join(sorted(PLANTS))}")
        raw = d.get("params") or {}
        params = _number_map(d.get("params"), "plant.params")
        params = {k: (raw[k] if isinstance(raw[k], int) and not isinstance(raw[k], bool) else v)
                  for k, v in params.items()}          # structural integers (e.g. links n) stay int
        try:
            return make_plant(name, params, extra)
        except KeyError as exc:
            raise SpecError("plant.params", str(exc.args[0])) from None
        except (TypeError, ValueError) as exc:
            raise SpecError("plant.params", str(exc)) from None
    _keys(d, {"states", "controls", "params", "a", "B", "u_lb", "u_ub", "name"}, path,
          {"states", "controls", "a", "B"})
    states = check_names(d["states"], "plant.states", "state", MAX_STATES)
    controls = check_names(d["controls"], "plant.controls", "control", MAX_CONTROLS,
                           {n: "state" for n in states})
    params = _number_map(d.get("params"), "plant.params")
    taken = {**{n: "state" for n in states}, **{n: "control" for n in controls}}
    for k in params:
        if k in taken:
            raise SpecError(f"plant.params.{k}", f"parameter name {k!r} is already declared as a {taken[k]}")
    for k in extra:
        if k in taken:
            raise SpecError(f"parameters.{k}", f"parameter name {k!r} is already declared as a plant {taken[k]}")
    clash = set(params) & set(extra)
    if clash:
        raise SpecError(f"parameters.{sorted(clash)[0]}", f"{sorted(clash)[0]!r} is already a plant parameter")
    try:
        S = symbols(states, controls, {**params, **extra})
    except DimensionError as exc:
        raise SpecError("plant", str(exc)) from None
    names = {n: S[n] for n in S.states + S.params}
    a = ca.vertcat(*_vector_of_exprs(d["a"], S.n_x, names, "plant.a"))
    B = _matrix_of_exprs(d["B"], (S.n_x, S.n_u), names, "plant.B")
    lb, ub = check_bounds(d.get("u_lb"), d.get("u_ub"), S.n_u, "plant.u_lb", "plant.u_ub", "control", controls)
    lb, ub = (None if v is None else v if isinstance(v, list) else [v] * S.n_u for v in (lb, ub))
    return Plant(S, a, B, u_lb=lb, u_ub=ub, name=check_text(d.get("name", "custom"), "plant.name"))


def _x_names(plant: Plant) -> dict[str, ca.SX]:
    S = plant.sym
    return {**{n: S[n] for n in S.states + S.params}, **plant.signals}


def _build_task(d: dict, plant: Plant, path: str = "task") -> tuple[Task, list | None]:
    _keys(d, {"h", "outputs", "model", "lowlevel", "g", "target", "tolerance"}, path, {"h"})
    names = _x_names(plant)
    h = d["h"]
    S = plant.sym
    taken = {**{n: "state" for n in S.states}, **{n: "control" for n in S.controls},
             **{n: "parameter" for n in S.params}, **{n: "plant signal" for n in plant.signals}}
    outs_given = d.get("outputs")
    if isinstance(h, dict):
        if outs_given is not None:
            raise SpecError(f"{path}.outputs", "give output names either as the keys of a mapping h or as "
                            "outputs: [...] beside a list h, not both")
        if len(h) > MAX_OUTPUTS:
            raise SpecError(f"{path}.h", f"{len(h)} outputs (limit {MAX_OUTPUTS})")
        outs = check_names(list(h), f"{path}.h", "output", MAX_OUTPUTS, taken)
        exprs = [parse_expr(e, names, f"{path}.h.{k}") for k, e in h.items()]
    else:
        if isinstance(h, list):
            if len(h) > MAX_OUTPUTS:
                raise SpecError(f"{path}.h", f"{len(h)} outputs (limit {MAX_OUTPUTS})")
            exprs = _vector_of_exprs(h, None, names, f"{path}.h")
        else:
            exprs = [parse_expr(h, names, f"{path}.h")]
        if outs_given is None:
            outs = [f"y{i}" for i in range(len(exprs))] if isinstance(h, list) else ["y"]
            for o in outs:
                if o in taken:
                    raise SpecError(f"{path}.outputs", f"the default output name {o!r} is already a {taken[o]}; "
                                    "name the outputs (outputs: [...] or a mapping h)")
        else:
            outs = check_names(outs_given, f"{path}.outputs", "output", MAX_OUTPUTS, taken)
            if len(outs) != len(exprs):
                raise SpecError(f"{path}.outputs", f"expected {len(exprs)} output names (one per entry of h), "
                                f"found {len(outs)}")
    if not exprs:
        raise SpecError(f"{path}.h", "the task needs at least one output")
    g = parse_expr(d["g"], names, f"{path}.g") if d.get("g") is not None else None
    try:
        task = Task(plant, ca.vertcat(*exprs), outputs=outs, g=g)
    except DimensionError as exc:
        raise SpecError(path, str(exc)) from None
    target = None
    if d.get("target") is not None:
        pnames = {n: plant.sym[n] for n in plant.sym.params}
        _need(d["target"], list, f"{path}.target", "vector")
        # null: an output with no target (not judged by final_error and the unreached check)
        given = [e if e is not None else 0 for e in d["target"]]
        target = [ca.SX(np.nan) if e is None else x for e, x in
                  zip(d["target"], _vector_of_exprs(given, task.n_y, pnames, f"{path}.target"))]
    return task, target


def _build_model(d, task: Task, path: str, ref=None) -> HighLevelModel:
    """The high-level model a spec names; none named (``d`` None) and a reference problem
    ``ref`` given: :meth:`HighLevelModel.automatic` (the implicit model on the outputs the low
    level can realise), else the integrator."""
    if d is None and ref is not None:
        return HighLevelModel.automatic(task, ref.dt, ref.x0, ref.p)
    if d is None or d == "integrator":
        return HighLevelModel.integrator(task)
    if d == "point_mass":
        try:
            return HighLevelModel.point_mass(task)
        except DimensionError as exc:
            raise SpecError(path, str(exc)) from None
    if d == "implicit":
        return HighLevelModel.implicit_model(task)
    if isinstance(d, dict) and set(d) == {"implicit"}:
        imp = d["implicit"]
        _keys(imp, {"G"}, f"{path}.implicit", {"G"})
        return HighLevelModel.implicit_model(task, _model_G(imp["G"], task, f"{path}.implicit.G"))
    if isinstance(d, dict) and set(d) == {"prescribed"}:
        pd_ = d["prescribed"]
        _keys(pd_, {"f", "G"}, f"{path}.prescribed", {"f", "G"})
        names = {**{n: task.y[i] for i, n in enumerate(task.outputs)},
                 **{n: task.plant.sym[n] for n in task.plant.sym.params}}
        f = ca.vertcat(*_vector_of_exprs(pd_["f"], task.n_y, names, f"{path}.prescribed.f"))
        return HighLevelModel(task, f, _model_G(pd_["G"], task, f"{path}.prescribed.G"))
    raise SpecError(path, f"expected integrator, point_mass, implicit, {{implicit: {{G}}}} or "
                    f"{{prescribed: {{f, G}}}}, found {brief(d)}")


def _model_G(G_raw, task: Task, path: str) -> ca.SX:
    """G(y): n_y rows of n_v expressions in the outputs and parameters."""
    names = {**{n: task.y[i] for i, n in enumerate(task.outputs)},
             **{n: task.plant.sym[n] for n in task.plant.sym.params}}
    _need(G_raw, list, path, "matrix")
    n_v = len(G_raw[0]) if G_raw and isinstance(G_raw[0], list) else 0
    if n_v == 0:
        raise SpecError(path, "expected a non-empty matrix (list of rows)")
    return _matrix_of_exprs(G_raw, (task.n_y, n_v), names, path)


def _cost_expr(v, task: Task, path: str, time_ok: bool):
    """(expr, on_y): the expression on y (outputs, parameters, t) when it can be written so,
    else on x.

    Outputs, states, plant signals, parameters (and ``t`` in ``q``) may all be used in one
    expression. An expression in outputs and parameters only is on y (the form the reduced LQ
    design needs, eq. 4). A mixed one is rewritten on y when every state or signal in it is
    itself one of the task's outputs (``hand_vx`` where an output is ``vx: hand_vx``), else on
    x with each output replaced by its h(x) — so y = p and y = [p; pd] variants share one cost."""
    S = task.plant.sym
    tn = {"t": S.t} if time_ok else {}
    yn = {n: task.y[i] for i, n in enumerate(task.outputs)}
    xn = _x_names(task.plant)
    e = parse_expr(v, {**yn, **xn, **tn}, path)       # its "unknown name" lists every usable name
    on_x, on_y = ca.depends_on(e, S.x), ca.depends_on(e, task.y)
    if not on_x:
        return e, True
    if not on_y:
        return e, False
    # mixed: states / signals equal to an output's h(x) become that output
    h = task.h_expr
    as_y = {}
    for n, ex in xn.items():
        for i in range(task.n_y):
            if ex.shape == (1, 1) and ca.is_equal(ca.SX(ex), h[i], 20):
                as_y[n] = task.y[i]
                break
    e2 = parse_expr(v, {**yn, **xn, **as_y, **tn}, path)
    if not ca.depends_on(e2, S.x):
        return e2, True
    return ca.substitute(e, task.y, h), False


def _build_R(v, plant: Plant, path: str):
    S = plant.sym
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(_number(v, path, positive=True))
    if isinstance(v, list) and v and all(isinstance(e, list) for e in v):
        return _matrix_of_exprs(v, (S.n_u, S.n_u), _x_names(plant), path)
    if isinstance(v, list):
        return ca.diag(ca.vertcat(*_vector_of_exprs(v, S.n_u, _x_names(plant), path)))
    if isinstance(v, str):
        return parse_expr(v, _x_names(plant), path)
    raise SpecError(path, f"expected a number, a diagonal list, a matrix or an expression, found {brief(v)}")


def _build_cost(d: dict, task: Task) -> Cost:
    _keys(d or {}, {"q", "R", "terminal"}, "cost")
    d = d or {}
    kw: dict = {"R": _build_R(d.get("R", 1.0), task.plant, "cost.R")}
    for key, time_ok in (("q", True), ("terminal", False)):
        if d.get(key) is not None:
            e, on_y = _cost_expr(d[key], task, f"cost.{key}", time_ok)
            kw[f"{key}_y" if on_y else key] = e
    try:
        cost = Cost(task.plant.sym, task=task, **kw)
    except DimensionError as exc:
        raise SpecError("cost", str(exc)) from None
    return cost


def _x0(v, plant: Plant, p: np.ndarray, path: str = "x0") -> list[float]:
    S = plant.sym
    if isinstance(v, dict):
        missing = [s for s in S.states if s not in v]
        extra = [k for k in v if k not in S.states]
        if extra:
            raise SpecError(f"{path}.{extra[0]}", f"unknown state; states: {', '.join(S.states)}")
        if missing:
            raise SpecError(f"{path}.{missing[0]}", "initial value missing")
        v = [v[s] for s in S.states]
    pn = {n: S[n] for n in S.params}
    exprs = _vector_of_exprs(v, S.n_x, pn, path)
    f = ca.Function("x0", [S.p], [ca.vertcat(*exprs)])
    return np.array(f(p), float).ravel().tolist()

