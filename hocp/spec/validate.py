"""Small validators shared by the spec modules: every error carries its YAML key path."""
from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SpecError

__all__ = ["_need", "_keys", "_number", "_number_map"]


def _need(d: Any, kind: type | tuple, path: str, what: str):
    if not isinstance(d, kind):
        kinds = kind if isinstance(kind, tuple) else (kind,)
        names = " or ".join({dict: "a mapping", list: "a list", str: "a string", int: "an integer",
                             float: "a number"}.get(k, k.__name__) for k in kinds)
        raise SpecError(path, f"{what}: expected {names}, found {type(d).__name__} {d!r}"[:200])
    return d


def _keys(d: dict, allowed: set, path: str, required: set = frozenset()) -> None:
    _need(d, dict, path or "(top level)", "section")
    for k in d:
        if k not in allowed:
            raise SpecError(f"{path}.{k}" if path else str(k),
                            f"unknown key; allowed here: {', '.join(sorted(allowed))}")
    for k in required:
        if k not in d:
            raise SpecError(f"{path}.{k}" if path else k, "required key is missing")


def _number(v, path: str, *, positive=False, integer=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SpecError(path, f"expected a number, found {type(v).__name__} {v!r}"[:200])
    if integer and not isinstance(v, int):
        raise SpecError(path, f"expected an integer, found {v!r}")
    try:
        finite = bool(np.isfinite(float(v))) and abs(float(v)) <= 1e300
    except OverflowError:            # an integer beyond the float range
        finite = False
    if not finite:
        raise SpecError(path, f"expected a finite number, found {v!r}"[:200])
    if positive and not v > 0:
        raise SpecError(path, f"must be > 0, found {v!r}")
    return v


def _number_map(d, path: str) -> dict[str, float]:
    _need(d, dict, path, "parameters")
    out = {}
    for k, v in d.items():
        if not isinstance(k, str) or not k.isidentifier() or k.startswith("__"):
            raise SpecError(f"{path}.{k}", "parameter names must be identifiers")
        out[k] = float(_number(v, f"{path}.{k}"))
    return out

