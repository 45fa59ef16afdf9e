"""Builders of the plant, task, high-level model, cost and initial state sections of a spec."""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import DimensionError, SpecError
from ..highlevel import HighLevelModel
from ..model import Cost, Plant, Task, symbols
from ..plants import PLANTS, make_plant
from .expr import parse_expr
from .validate import _keys, _need, _number, _number_map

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
        raw = d.get("params", {}) or {}
        params = _number_map(raw, "plant.params")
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
    states = [_need(s, str, f"plant.states[{i}]", "state name") for i, s in enumerate(_need(d["states"], list, "plant.states", "states"))]
    controls = [_need(s, str, f"plant.controls[{i}]", "control name") for i, s in enumerate(_need(d["controls"], list, "plant.controls", "controls"))]
    params = _number_map(d.get("params", {}) or {}, "plant.params")
    clash = set(params) & set(extra)
    if clash:
        raise SpecError("parameters", f"{sorted(clash)[0]!r} is already a plant parameter")
    try:
        S = symbols(states, controls, {**params, **extra})
    except DimensionError as exc:
        raise SpecError("plant", str(exc)) from None
    names = {n: S[n] for n in S.states + S.params}
    a = ca.vertcat(*_vector_of_exprs(d["a"], S.n_x, names, "plant.a"))
    B = _matrix_of_exprs(d["B"], (S.n_x, S.n_u), names, "plant.B")
    lb = _bound(d.get("u_lb"), S.n_u, "plant.u_lb")
    ub = _bound(d.get("u_ub"), S.n_u, "plant.u_ub")
    for i in range(S.n_u):
        if lb is not None and ub is not None and lb[i] > ub[i]:
            raise SpecError(f"plant.u_lb[{i}]", f"lower bound {lb[i]} > upper bound {ub[i]} for control {controls[i]!r}")
    return Plant(S, a, B, u_lb=lb, u_ub=ub, name=str(d.get("name", "custom")))


def _bound(v, n: int, path: str):
    if v is None:
        return None
    if isinstance(v, float) and np.isinf(v):
        return [v] * n
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return [float(_number(v, path))] * n
    _need(v, list, path, "bounds")
    if len(v) != n:
        raise SpecError(path, f"expected {n} entries (one per control), found {len(v)}")
    out = []
    for i, e in enumerate(v):
        if isinstance(e, str) and e.strip() in ("inf", "-inf", ".inf", "-.inf"):
            out.append(float(e.replace(".", "")))
        elif isinstance(e, float) and np.isinf(e):
            out.append(e)
        else:
            out.append(float(_number(e, f"{path}[{i}]")))
    return out


def _x_names(plant: Plant) -> dict[str, ca.SX]:
    S = plant.sym
    return {**{n: S[n] for n in S.states + S.params}, **plant.signals}


def _build_task(d: dict, plant: Plant, path: str = "task") -> tuple[Task, list | None]:
    _keys(d, {"h", "outputs", "model", "lowlevel", "g", "target"}, path, {"h"})
    names = _x_names(plant)
    h = d["h"]
    if isinstance(h, dict):
        outs = list(h)
        exprs = [parse_expr(e, names, f"{path}.h.{k}") for k, e in h.items()]
    elif isinstance(h, list):
        outs = d.get("outputs") or [f"y{i}" for i in range(len(h))]
        exprs = _vector_of_exprs(h, None, names, f"{path}.h")
    else:
        exprs, outs = [parse_expr(h, names, f"{path}.h")], d.get("outputs") or ["y"]
    if not exprs:
        raise SpecError(f"{path}.h", "the task needs at least one output")
    for o in outs:
        if not isinstance(o, str) or not o.isidentifier() or o in names or o == "t":
            raise SpecError(f"{path}.h", f"output name {o!r} must be a new identifier (not a state, parameter or signal)")
    g = parse_expr(d["g"], names, f"{path}.g") if d.get("g") is not None else None
    try:
        task = Task(plant, ca.vertcat(*exprs), outputs=outs, g=g)
    except DimensionError as exc:
        raise SpecError(path, str(exc)) from None
    target = None
    if d.get("target") is not None:
        pnames = {n: plant.sym[n] for n in plant.sym.params}
        target = _vector_of_exprs(d["target"], task.n_y, pnames, f"{path}.target")
    return task, target


def _build_model(d, task: Task, path: str) -> HighLevelModel:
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
                    f"{{prescribed: {{f, G}}}}, found {d!r}"[:200])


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
    """(expr, on_y): try the expression on y (+ params, t) first, then on x."""
    S = task.plant.sym
    pn = {n: S[n] for n in S.params}
    tn = {"t": S.t} if time_ok else {}
    y_names = {**{n: task.y[i] for i, n in enumerate(task.outputs)}, **pn, **tn}
    try:
        return parse_expr(v, y_names, path), True
    except SpecError as exc_y:
        if "unknown name" not in exc_y.detail:
            raise
    try:
        return parse_expr(v, {**_x_names(task.plant), **tn}, path), False
    except SpecError as exc:
        if "unknown name" in exc.detail:
            allowed = sorted(set(y_names) | set(_x_names(task.plant)))
            raise SpecError(path, exc.detail.split(";")[0] + "; use outputs or states (not both), "
                            f"parameters{' and t' if time_ok else ''}; declared: {', '.join(allowed)}") from None
        raise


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
    raise SpecError(path, f"expected a number, a diagonal list, a matrix or an expression, found {v!r}"[:200])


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

