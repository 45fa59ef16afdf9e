"""``hocp show``: the derived quantities at the initial state, as plain numbers.

Text output: one ``key: value`` a line, matrices as aligned tables whose rows and columns
carry the names of the signals they map (H: outputs x states, T: states x states, ...),
nested reports indented below their key. ``--json``: the same content as JSON whose numbers
are JSON numbers (never ``"DM(...)"``, ``array(...)`` or ``np.float64(...)`` text), with a
non-finite number as ``null``; a matrix's rows one a line.
"""
from __future__ import annotations

import json
import math
from typing import Any, Mapping, Sequence

__all__ = ["plain", "format_number", "show_text", "show_json", "show_command"]

#: significant digits of the text output (the JSON output keeps full precision)
DIGITS = 6
KEY_WIDTH = 16


def plain(obj: Any, *, finite_only: bool = False) -> Any:
    """``obj`` with every CasADi DM, NumPy array and NumPy scalar turned into Python lists,
    floats, ints and bools (dict keys as str, tuples as lists, -0.0 as 0.0); other objects
    as their ``str``. ``finite_only``: NaN and infinities become None (JSON's null)."""
    import numpy as np
    try:
        import casadi as ca
        if isinstance(obj, (ca.DM, ca.SX, ca.MX)):
            obj = np.array(ca.DM(obj)) if not isinstance(obj, ca.DM) else np.array(obj)
    except ImportError:  # pragma: no cover - casadi is a dependency
        pass
    if isinstance(obj, Mapping):
        return {str(k): plain(v, finite_only=finite_only) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if isinstance(obj, (list, tuple)):
        return [plain(v, finite_only=finite_only) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        if not math.isfinite(obj):
            return None if finite_only else float(obj)
        return 0.0 if obj == 0 else float(obj)
    return str(obj)


def format_number(v) -> str:
    """A number as plain text: ints as they are, floats to :data:`DIGITS` significant digits
    (``0.005``, ``-0.734888``, ``1e-08``, ``nan``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return "0" if v == 0 else f"{v:.{DIGITS}g}"
    return "null" if v is None else str(v)


def _scalar(v) -> bool:
    return v is None or isinstance(v, (bool, int, float, str))


def _is_matrix(v) -> bool:
    return (isinstance(v, list) and len(v) > 0 and all(isinstance(r, list) and r and all(
        isinstance(c, (int, float)) and not isinstance(c, bool) for c in r) for r in v)
        and len({len(r) for r in v}) == 1)


def _table(rows: Sequence[Sequence], row_names=None, col_names=None, indent: int = 0) -> list[str]:
    """Right-aligned columns of plain numbers, with optional row and column names."""
    cells = [[format_number(c) for c in r] for r in rows]
    n = len(cells[0])
    cols = list(col_names) if col_names is not None and len(col_names) == n else None
    rnames = list(row_names) if row_names is not None and len(row_names) == len(cells) else None
    widths = [max([len(r[j]) for r in cells] + ([len(cols[j])] if cols else [])) for j in range(n)]
    lead = max((len(s) for s in rnames), default=0) if rnames else 0
    pad = " " * indent
    out = []
    if cols:
        out.append(pad + " " * lead + "".join(f"  {c:>{w}}" for c, w in zip(cols, widths)))
    for i, r in enumerate(cells):
        name = f"{rnames[i]:<{lead}}" if rnames else ""
        out.append(pad + name + "".join(f"  {c:>{w}}" for c, w in zip(r, widths)))
    return out


def _value_lines(key: str, v, width: int, names: Mapping[str, tuple], depth: int = 0) -> list[str]:
    head = f"{key:>{width}}:"
    inner = width + (12 if depth == 0 else 4)      # nested keys: right-aligned further in
    if isinstance(v, dict):
        lines = [head]
        for k, sub in v.items():
            lines += _value_lines(k, sub, inner, {}, depth + 1)
        return lines
    if _is_matrix(v):
        rn, cn = names.get(key, (None, None))
        what = f"{len(v)} x {len(v[0])}" + (f" (rows: {rn[0]}, columns: {cn[0]})" if rn and cn else "")
        return [f"{head} {what}"] + _table(v, rn[1] if rn else None, cn[1] if cn else None, indent=width + 2)
    if isinstance(v, list) and v and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v):
        cn = names.get(key, (None, None))[1]
        if cn is not None and len(cn[1]) == len(v):
            return [f"{head} ({cn[0]})"] + _table([v], None, cn[1], indent=width + 2)
        return [f"{head} [{', '.join(format_number(c) for c in v)}]"]
    if isinstance(v, list) and all(_scalar(c) for c in v):
        return [f"{head} {', '.join(format_number(c) for c in v)}"]
    if isinstance(v, list):
        lines = [head]
        for i, sub in enumerate(v):
            lines += _value_lines(f"[{i}]", sub, inner, {}, depth + 1)
        return lines
    return [f"{head} {format_number(v)}"]


def show_text(out: Mapping, names: Mapping[str, tuple] | None = None, width: int = KEY_WIDTH) -> str:
    """``out`` (made :func:`plain`) as aligned text. ``names``: key -> (rows, columns), each
    (what, [names]) or None, to label a matrix's rows and columns (a vector's entries)."""
    lines = []
    for k, v in plain(out).items():
        lines += _value_lines(k, v, width, names or {})
    return "\n".join(lines)


def _json(v, indent: int) -> str:
    pad = " " * indent
    if isinstance(v, dict):
        if not v:
            return "{}"
        items = [f"{pad}  {json.dumps(k)}: {_json(x, indent + 2)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(v, list):
        if all(_scalar(c) for c in v):
            return json.dumps(v, allow_nan=False)
        return "[\n" + ",\n".join(f"{pad}  {_json(x, indent + 2)}" for x in v) + f"\n{pad}]"
    return json.dumps(v, allow_nan=False)


def show_json(out: Mapping) -> str:
    """``out`` as JSON with plain numbers (non-finite: null); lists of numbers one a line."""
    return _json(plain(out, finite_only=True), 0)


def _condition_35(prob) -> dict:
    """Condition 35/36 (does an exact f(y) = H a exist?) on states sampled around x0."""
    import numpy as np
    from ..errors import HocpError
    from ..highlevel.fitting import passive_compatibility
    try:
        return passive_compatibility(prob, samples=50, rng=np.random.default_rng(0))
    except HocpError as exc:
        return {"error": str(exc)}


def _paper_study(args, study) -> str:
    from ..studies import STUDIES
    typ, opts = study.type, study.options
    out = {"problem": study.name, "study_type": typ, "description": STUDIES[typ].description}
    if args.json:
        return show_json({**out, "options": opts})
    return show_text(out, width=12) + "\n    settings:\n" + show_text(opts, width=24)


def show_command(args) -> int:
    """The ``hocp show`` handler: derived quantities at x0, or a paper study's settings."""
    import numpy as np
    from ..derive import Derivation
    from ..spec import PaperStudy
    from ..status import EXIT_OK
    from . import common
    study = common.load(args)
    if isinstance(study, PaperStudy):
        common.say(_paper_study(args, study))
        return EXIT_OK
    prob = study.problems[0]
    der = Derivation(prob.task, prob.dt, x_ref=prob.x0, p_ref=prob.p)
    d = der.at(prob.x0, prob.p)
    mode = study.lowlevel.get("predictive", "auto")
    rep = der.compatibility(prob.x0, prob.p, mode)
    form = study.lowlevel.get("form") or ("qp" if prob.plant.bounded else "explicit")
    sym = prob.plant.sym
    out = {"problem": study.name, "n_x": prob.plant.n_x, "n_u": prob.plant.n_u, "n_y": prob.task.n_y,
           "states": list(sym.states), "controls": list(sym.controls),
           "outputs": list(prob.task.outputs), "x0": prob.x0, "dt": prob.dt,
           **{k: np.asarray(d[k]) for k in ("H", "HB", "T", "B_tilde", "HB_tilde")},
           "compatibility": rep.as_dict(), "lowlevel_form": form,
           "condition_35": _condition_35(prob),
           "highlevel_model": study.models[0].name, "T_squarings": der.squarings}
    if args.json:
        common.say(show_json(out))
        return EXIT_OK
    x, u, y = ("states", list(sym.states)), ("controls", list(sym.controls)), ("outputs", list(prob.task.outputs))
    names = {"x0": (None, x), "H": (y, x), "HB": (y, u), "T": (x, x), "B_tilde": (x, u), "HB_tilde": (y, u)}
    common.say(show_text(out, names))
    return EXIT_OK
