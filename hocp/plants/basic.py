"""The two small plants of the paper's Sections 2.1 and 3.2."""
from __future__ import annotations

import casadi as ca

from ..model import Plant, symbols

__all__ = ["point_mass", "redundant_sum", "merge_params"]


def merge_params(defaults: dict, overrides: dict, extra: dict | None, plant: str) -> dict:
    """Defaults updated by overrides (names checked), then study parameters appended."""
    unknown = set(overrides) - set(defaults)
    if unknown:
        raise KeyError(f"{plant}: unknown parameter(s) {', '.join(sorted(unknown))}; "
                       f"available: {', '.join(defaults)}")
    out = {**defaults, **{k: float(v) for k, v in overrides.items()}}
    for k, v in (extra or {}).items():
        if k in out:
            raise KeyError(f"{plant}: study parameter {k!r} clashes with a plant parameter")
        out[k] = float(v)
    return out


def point_mass(extra_params: dict | None = None, **params) -> Plant:
    """1-D point mass of Section 3.2: x = [p; v], x' = [v; 0] + [0; 1/mass] f.

    With y = p, H B = 0 (dynamic incompatibility) and T(dt A) = [[1, dt/2], [0, 1]].
    """
    prm = merge_params({"mass": 1.0}, params, extra_params, "point_mass")
    S = symbols(["p", "v"], ["f"], prm)
    a = ca.vertcat(S["v"], 0)
    B = ca.vertcat(0, 1 / S["mass"])
    return Plant(S, a, B, name="point_mass")


def redundant_sum(extra_params: dict | None = None, **params) -> Plant:
    """Two independent first-order states driven by their own controls (Figure 2, Section 2.1):
    x_i' = -decay x_i + gain u_i. With Euler step dt this is the paper's
    x_i(t+1) = a x_i(t) + b u_i(t) with a = 1 - dt decay, b = dt gain; the task is
    y = x1 + x2 = target.
    """
    prm = merge_params({"decay": 0.0, "gain": 1.0}, params, extra_params, "redundant_sum")
    S = symbols(["x1", "x2"], ["u1", "u2"], prm)
    a = -S["decay"] * S.x
    B = S["gain"] * ca.SX.eye(2)
    return Plant(S, a, B, name="redundant_sum")
