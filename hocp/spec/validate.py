"""Small validators shared by the spec modules: every error carries its YAML key path.

Also the spec's size limits (named constants below: generous, every bundled problem stays
well inside them) and the checks of a whole document (:func:`check_document`)."""
from __future__ import annotations

import keyword
import math
import re
from typing import Any

import numpy as np

from ..errors import SpecError
from ..noise import MAX_SIGMA    # noise.sigma, a noise_aware sigma, a study's noise_sigma: the noise model's limit
from .options import number_or_inf
from .safeyaml import MAX_COLLECTION, MAX_NESTING, MAX_NODES, brief

__all__ = ["_need", "_keys", "_number", "_number_map", "check_name", "check_names", "check_document",
           "MAX_STATES", "MAX_CONTROLS", "MAX_OUTPUTS", "MAX_PARAMS", "MAX_TARGETS", "MAX_CONTROLLERS",
           "MAX_STEPS", "MAX_ROLLOUTS", "MAX_DT", "MAX_SIGMA", "MAX_SIM_STEPS", "MAX_TRAJECTORY_VALUES", "RESERVED_NAMES"]

#: states of a plant
MAX_STATES = 500
#: controls of a plant
MAX_CONTROLS = 500
#: outputs of a task
MAX_OUTPUTS = 500
#: plant and study parameters
MAX_PARAMS = 1000
#: entries of ``targets``
MAX_TARGETS = 1000
#: controllers of a study
MAX_CONTROLLERS = 50
#: ``horizon.steps``
MAX_STEPS = 1_000_000
#: ``noise.rollouts``
MAX_ROLLOUTS = 100_000
#: simulated steps of a whole run: steps x (1 + rollouts) x targets x controllers
MAX_SIM_STEPS = 2_000_000_000
#: ``horizon.dt`` (s); beyond it every integrator step overflows
MAX_DT = 1e4
#: values held for one controller's Monte Carlo rollouts: rollouts x (steps + 1) x (n_x + n_u + n_y)
#: (8 bytes each: 2.5e8 values are 2 GB)
MAX_TRAJECTORY_VALUES = 250_000_000

_EXPR_CONSTANTS = {"pi", "e", "inf", "nan", "t"}


def _reserved() -> frozenset:
    from .expr import FUNCTIONS
    return frozenset(_EXPR_CONSTANTS | set(FUNCTIONS) | set(keyword.kwlist) | {"True", "False", "None"})


RESERVED_NAMES = _reserved()


def check_name(n, path: str, what: str) -> str:
    """A state / control / parameter / output name: an identifier, not a dunder, not a
    keyword, not a constant (pi, e, t, ...) or function (sin, ...) of the expression language."""
    if not isinstance(n, str):
        raise SpecError(path, f"{what} name: expected a string, found {brief(n)}")
    if not n.isidentifier() or not n.isascii():
        raise SpecError(path, f"{what} name {brief(n)} is not an identifier (letters, digits, _)")
    if n.startswith("_"):
        raise SpecError(path, f"{what} name {brief(n)}: names may not start with '_'")
    if n in RESERVED_NAMES:
        raise SpecError(path, f"{what} name {n!r} is reserved (a keyword, constant or function of the "
                        "expression language: pi, e, t, sin, exp, ...)")
    if len(n) > 100:
        raise SpecError(path, f"{what} name longer than 100 characters")
    return n


def check_names(names, path: str, what: str, limit: int, taken: dict | None = None) -> list[str]:
    """A list of distinct names (see :func:`check_name`), also distinct from ``taken``
    (name -> what it already is)."""
    if isinstance(names, str) or not isinstance(names, list):
        raise SpecError(path, f"{what}s: expected a list of names, found {brief(names)}")
    if not names:
        raise SpecError(path, f"{what}s: the list is empty")
    if len(names) > limit:
        raise SpecError(path, f"{len(names)} {what}s (limit {limit})")
    taken = dict(taken or {})
    for i, n in enumerate(names):
        check_name(n, f"{path}[{i}]", what)
        if n in taken:
            kind = taken[n]
            raise SpecError(f"{path}[{i}]", f"{what} name {n!r} is already declared as a{'n' * (kind[0] in 'aeiou')} {kind}")
        taken[n] = what
    return list(names)


MAX_NAME_CHARS = 200


def check_text(v, path: str, *, limit: int = MAX_NAME_CHARS) -> str:
    """A free-text name (a spec's or a plant's ``name``): a non-empty string of at most
    ``limit`` characters; a list, mapping or number is refused, not turned into text."""
    if not isinstance(v, str) or not v.strip():
        raise SpecError(path, f"expected a non-empty string, found {type(v).__name__} {brief(v)}")
    if len(v) > limit:
        raise SpecError(path, f"longer than {limit} characters ({len(v):,})")
    return v


def _need(d: Any, kind: type | tuple, path: str, what: str):
    if not isinstance(d, kind) or (kind is int and isinstance(d, bool)):
        kinds = kind if isinstance(kind, tuple) else (kind,)
        names = " or ".join({dict: "a mapping", list: "a list", str: "a string", int: "an integer",
                             float: "a number"}.get(k, k.__name__) for k in kinds)
        raise SpecError(path, f"{what}: expected {names}, found {type(d).__name__} {brief(d)}")
    return d


def _keys(d: dict, allowed: set, path: str, required: set = frozenset()) -> None:
    _need(d, dict, path or "(top level)", "section")
    for k in d:
        if k not in allowed:
            kp = brief(k, 60) if not isinstance(k, str) else k[:60]
            raise SpecError(f"{path}.{kp}" if path else kp,
                            f"unknown key; allowed here: {', '.join(sorted(allowed))}")
    for k in sorted(required):
        if k not in d:
            raise SpecError(f"{path}.{k}" if path else k, "required key is missing")


def _number(v, path: str, *, positive=False, integer=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SpecError(path, f"expected a number, found {type(v).__name__} {brief(v)}")
    if integer and not isinstance(v, int):
        raise SpecError(path, f"expected an integer, found {brief(v)}")
    number_or_inf(v, path)           # finite and within +-1e300 (the one rule for a number)
    if positive and not v > 0:
        raise SpecError(path, f"must be > 0, found {brief(v)}")
    return v


def _number_map(d, path: str, *, limit: int = MAX_PARAMS, names: bool = True) -> dict[str, float]:
    """A mapping name -> number (``parameters``, ``plant.params``, a ``targets`` entry); null
    (the key given without a value) is an empty mapping, anything else not a mapping is an error."""
    if d is None:
        return {}
    _need(d, dict, path, "parameters (a mapping name -> number)")
    if len(d) > limit:
        raise SpecError(path, f"{len(d)} parameters (limit {limit})")
    out = {}
    for k, v in d.items():
        if names:
            check_name(k, f"{path}.{k if isinstance(k, str) else brief(k, 40)}", "parameter")
        out[k] = float(_number(v, f"{path}.{k}"))
    return out


# ------------------------------------------------------------------ whole documents

#: the key paths where +-inf is documented ("unbounded"): control and state bounds
_INF_PATHS = (re.compile(r"^plant\.u_[lu]b(\[\d+\])?$"),
              re.compile(r"^controllers\[\d+\]\.x_[lu]b(\[\d+\])?$"))


def _measure(doc) -> None:
    """Expanded size, depth and cycles of a Python document (shared sub-objects allowed)."""
    size: dict[int, int] = {}
    height: dict[int, int] = {}
    state: dict[int, int] = {}
    stack = [(doc, False, "")]
    while stack:
        node, post, path = stack.pop()
        if not isinstance(node, (dict, list, tuple)):
            continue
        nid = id(node)
        kids = (list(node.items()) if isinstance(node, dict) else list(enumerate(node)))
        children = [(v, f"{path}.{k}" if isinstance(node, dict) and path else
                     (str(k) if isinstance(node, dict) else f"{path}[{k}]")) for k, v in kids]
        if post:
            s = 1 + sum(size.get(id(c), 1) for c, _ in children)
            if s > MAX_NODES:
                raise SpecError(path, f"the spec expands to more than {MAX_NODES:,} values")
            size[nid] = s
            height[nid] = 1 + max((height.get(id(c), 0) for c, _ in children), default=0)
            if height[nid] > MAX_NESTING:
                raise SpecError(path, f"lists and mappings nested deeper than {MAX_NESTING} levels")
            state[nid] = 2
            continue
        if state.get(nid) == 2:
            continue
        if state.get(nid) == 1:
            raise SpecError(path, "a list or mapping that contains itself (a recursive alias) is not allowed")
        if len(node) > MAX_COLLECTION:
            raise SpecError(path, f"a list or mapping of {len(node):,} entries (limit {MAX_COLLECTION:,})")
        state[nid] = 1
        stack.append((node, True, path))
        for c, cp in children:
            if isinstance(c, (dict, list, tuple)):
                if state.get(id(c)) == 1:
                    raise SpecError(cp, "a list or mapping that contains itself (a recursive alias) is not allowed")
                stack.append((c, False, cp))


def check_document(doc):
    """Check a whole spec document and return its JSON-safe copy.

    Bounded size and depth, no self-reference, mapping keys are strings, no NaN anywhere,
    +-inf only where documented (``plant.u_lb`` / ``plant.u_ub`` and an ``optimal``
    controller's ``x_lb`` / ``x_ub``, meaning unbounded); those are kept as the strings
    ``"inf"`` / ``"-inf"``, which the loader reads back, so summary.json (strict JSON) can
    always embed the spec. Values other than mappings, lists, strings, numbers, booleans and
    null (dates, bytes, sets — from the Python API) are refused."""
    _measure(doc)

    def walk(v, path: str):
        if isinstance(v, dict):
            out = {}
            for k, e in v.items():
                if not isinstance(k, str):
                    raise SpecError(f"{path}.{brief(k, 40)}" if path else brief(k, 40),
                                    f"mapping keys must be strings, found {type(k).__name__} {brief(k, 40)}")
                out[k] = walk(e, f"{path}.{k}" if path else k)
            return out
        if isinstance(v, np.ndarray) and v.ndim <= MAX_NESTING and v.size <= MAX_COLLECTION:
            v = v.tolist()                       # the Python API may pass arrays
        if isinstance(v, (list, tuple)):
            return [walk(e, f"{path}[{i}]") for i, e in enumerate(v)]
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        if v is None or isinstance(v, str):
            return v
        if isinstance(v, (int, np.integer)):
            return int(v)
        if isinstance(v, (float, np.floating)):
            f = float(v)
            if math.isnan(f):
                raise SpecError(path, "NaN (.nan) is not allowed in a spec")
            if math.isinf(f):
                if any(rx.match(path) for rx in _INF_PATHS):
                    return "-inf" if f < 0 else "inf"
                raise SpecError(path, f"{'-' if f < 0 else ''}.inf is not allowed here (only control and state "
                                "bounds — plant.u_lb / u_ub, an optimal controller's x_lb / x_ub — may be "
                                "infinite); give a finite number")
            return f
        raise SpecError(path, f"expected a plain YAML value (mapping, list, string, number, true/false, null), "
                        f"found {type(v).__name__} {brief(v, 60)}")

    return walk(doc, "")
