"""Matplotlib figures: rollouts' signals and the figures ``hocp run`` writes.

Two kinds of figure:

- :func:`plot_rollouts` (``hocp.plot_rollouts(rollouts)``) draws with pyplot, for
  interactive use (``plt.show()`` shows it).
- The figures of a run (:func:`hocp.run_plots.run_figures`: ``comparison``, ``states``,
  ``ucm`` per target, ``paths``) and of the paper
  studies are built on :func:`new_figure`, a bare ``matplotlib.figure.Figure`` that pyplot
  does not track: nothing global, no second copy shown by a notebook's inline backend. Show
  one in a notebook by making it the cell's value; save it with :func:`save_figure` (PNG for
  quick looks, PDF for papers).

Axis labels carry units: :func:`signal_units` knows the builtin plants and takes those a
model file's plant declares (URDF, bioMod: ``plant.units``); signals of a user's plant are
labelled "(spec units)". Curves that coincide are said to coincide in the panel
title (:func:`coincidences`), and each controller has its own colour, dash and marker, drawn
widest first, so no curve hides another without the figure saying so.
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Mapping, Sequence

import casadi as ca
import numpy as np
from matplotlib.figure import Figure

__all__ = ["plot_rollouts", "plot_comparison", "plot_ucm", "ucm_setup", "coincidences", "failed_figure",
           "signal_units", "axis_label", "new_figure", "save_figure", "set_scale",
           "grid_axes", "grid_columns", "HocpFigure", "STYLES", "UNKNOWN_UNIT"]

UNKNOWN_UNIT = "spec units"

#: Units of the builtin plants' states, controls and signals (docs/plants.md).
_PLANT_UNITS: dict[str, dict[str, str]] = {
    "point_mass": {"p": "m", "v": "m/s", "f": "N"},
    "redundant_sum": {"x1": "a.u.", "x2": "a.u.", "u1": "a.u./s", "u2": "a.u./s"},
    "telescopic_arm": {"q1": "m", "q2": "m", "dq1": "m/s", "dq2": "m/s", "a1": "N", "a2": "N", "a3": "N",
                       "one": "1", "p_star": "m", "u1": "N", "u2": "N", "u3": "N", "hand": "m", "elbow": "m",
                       "tracking_error": "m"},
}
_ARM_SIGNALS = {"hand_x": "m", "hand_y": "m", "hand_vx": "m/s", "hand_vy": "m/s"}

#: Controller styles, drawn in this order: the widest solid line first, thinner dashed and
#: dotted ones with markers on top, so coinciding curves stay visible.
STYLES = ({"color": "C0", "ls": "-", "lw": 3.2, "marker": None, "alpha": 0.55},
          {"color": "C3", "ls": "--", "lw": 1.8, "marker": "o"},
          {"color": "C2", "ls": ":", "lw": 2.2, "marker": "s"},
          {"color": "C1", "ls": "-.", "lw": 1.5, "marker": "^"},
          {"color": "C4", "ls": (0, (5, 1, 1, 1)), "lw": 1.3, "marker": "v"},
          {"color": "C5", "ls": (0, (1, 1)), "lw": 1.3, "marker": "D"})


def _builtin_units(name: str) -> dict[str, str]:
    if name in _PLANT_UNITS:
        return dict(_PLANT_UNITS[name])
    if name.startswith("planar_manipulator"):
        n = int(name.rsplit("_", 1)[-1])
        out = {f"q{i}": "rad" for i in range(1, n + 1)}
        out.update({f"dq{i}": "rad/s" for i in range(1, n + 1)})
        out.update({f"tau{i}": "N m" for i in range(1, n + 1)})
        return {**out, **_ARM_SIGNALS}
    if name.startswith("human_arm"):
        from .plants.arm import MUSCLES
        out = {"q1": "rad", "q2": "rad", "dq1": "rad/s", "dq2": "rad/s", **_ARM_SIGNALS}
        out.update({f"a_{m}": "activation, 0-1" for m in MUSCLES})
        out.update({f"u_{m}": "excitation, 0-1" for m in MUSCLES})
        return out
    return {}


def signal_units(plant, task=None) -> dict[str, str]:
    """Unit of every state, control, signal and task output: a plant from a model file
    declares its own (``plant.units``: URDF joints rad, rad/s, torques N m, frame m, m/s;
    bioMod likewise), the builtin plants are known by name.

    A task output gets the unit of the state or signal it equals, or "a.u." when it only
    involves dimensionless states; anything else is :data:`UNKNOWN_UNIT`.
    """
    known = getattr(plant, "units", None) or _builtin_units(plant.name)
    sym = plant.sym
    names = list(sym.states) + list(sym.controls) + list(plant.signals)
    units = {n: known.get(n, UNKNOWN_UNIT) for n in names}
    if task is not None:
        exprs = {**{n: sym.x[i] for i, n in enumerate(sym.states)}, **plant.signals}
        for i, out in enumerate(task.outputs):
            e = task.h_expr[i]
            same = [n for n, ex in exprs.items() if ca.is_equal(ca.simplify(e - ex), ca.SX(0), 2)]
            dep = [n for j, n in enumerate(sym.states) if ca.depends_on(e, sym.x[j])]
            if same:
                units[out] = units[same[0]]
            elif dep and all(units[n] == "a.u." for n in dep):
                units[out] = "a.u."
            else:
                units[out] = UNKNOWN_UNIT
    return units


def axis_label(name: str, units: Mapping[str, str] | None) -> str:
    """'name (unit)', with :data:`UNKNOWN_UNIT` when the unit is not known."""
    return f"{name} ({(units or {}).get(name, UNKNOWN_UNIT)})"


class HocpFigure(Figure):
    """A Figure never tracked by pyplot that renders itself as PNG in notebooks
    (``_repr_png_``), whether or not IPython's matplotlib integration is loaded."""

    def _repr_png_(self) -> bytes:
        buf = io.BytesIO()
        self.savefig(buf, format="png", dpi=80)
        return buf.getvalue()


def new_figure(figsize: tuple[float, float], layout: str | None = "constrained") -> HocpFigure:
    """A Figure pyplot does not track (shown once in notebooks, freed when dropped)."""
    return HocpFigure(figsize=figsize, layout=layout)


def save_figure(fig, stem: str | Path, dpi: int = 100) -> list[Path]:
    """Write ``stem.png`` (quick look) and ``stem.pdf`` (vector); returns the paths. A figure
    that fails to render is replaced by a note naming the error (and a warning on stderr):
    a figure never loses the results written beside it."""
    stem = Path(stem)
    paths = [stem.parent / f"{stem.name}.png", stem.parent / f"{stem.name}.pdf"]
    try:
        fig.savefig(paths[0], dpi=dpi)
        fig.savefig(paths[1])
    except Exception as exc:  # noqa: BLE001 - the note says what failed
        note = failed_figure(stem.name, exc)
        note.savefig(paths[0], dpi=dpi)
        note.savefig(paths[1])
    return paths


def failed_figure(name: str, exc: BaseException) -> HocpFigure:
    """A figure that says figure ``name`` could not be drawn and why (warned on stderr)."""
    import sys
    msg = f"figure {name!r} could not be drawn: {type(exc).__name__}: {exc}"
    print(f"hocp: warning: {msg} (the results are written; this figure holds the note)", file=sys.stderr)
    fig = new_figure((7.5, 2.0))
    fig.text(0.02, 0.5, _wrap(msg, 100), fontsize=9, va="center", ha="left")
    fig.failed = msg
    return fig


def set_scale(ax, values, axis: str = "y", decades: float = 2.0) -> str:
    """Log scale when the finite values are all positive and span more than ``decades``
    decades; symlog when signed curves differ in size by as much; else linear. Returns it."""
    v = np.concatenate([np.ravel(np.asarray(a, float)) for a in values]) if len(values) else np.zeros(1)
    v = v[np.isfinite(v)]
    setter = ax.set_yscale if axis == "y" else ax.set_xscale
    if v.size and v.min() > 0 and v.max() / v.min() > 10**decades:
        setter("log")
        return "log"
    amps = [float(np.nanmax(np.abs(a))) for a in values if np.size(a) and np.isfinite(a).any()]
    amps = [a for a in amps if a > 0]
    if v.size and v.min() < 0 and len(amps) > 1 and max(amps) / min(amps) > 10**decades:
        setter("symlog", linthresh=min(amps))
        return "symlog"
    return "linear"


def _time_and_stats(ro, name: str):
    arr = ro.signal(name)
    t = ro.t if arr.shape[1] == ro.t.size else ro.t[:-1]
    return t, arr.mean(axis=0), arr.std(axis=0) if arr.shape[0] > 1 else None


def plot_rollouts(ro, signals=None, ax=None, units=None):
    """Mean +- 1 sd of named signals (default: all outputs, then all controls), pyplot."""
    import matplotlib.pyplot as plt
    signals = list(signals) if signals is not None else list(ro.output_names) + list(ro.control_names)
    if ax is None:
        fig, axes = plt.subplots(len(signals), 1, figsize=(6, 1.8 * len(signals)), sharex=True, squeeze=False)
        axes = axes[:, 0]
    else:
        axes, fig = [ax] * len(signals), ax.figure
    for a, name in zip(axes, signals):
        t, m, s = _time_and_stats(ro, name)
        line, = a.plot(t, m, label=f"{ro.label}: {name}")
        if s is not None:
            a.fill_between(t, m - s, m + s, alpha=0.2, color=line.get_color())
        a.set_ylabel(axis_label(name, units))
        a.legend(fontsize=7)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def coincidences(results: Mapping, signal: str, rtol: float = 1e-3) -> list[tuple[list[str], float]]:
    """Groups of controllers whose mean curves of ``signal`` coincide: max |difference| <=
    rtol x the largest |value| of the panel. Returns [(labels, max difference)]."""
    means = {}
    for label, ro in results.items():
        try:
            means[label] = _time_and_stats(ro, signal)[1]
        except KeyError:
            continue
    scale = max((float(np.nanmax(np.abs(m))) for m in means.values()), default=0.0) or 1.0
    labels, parent = list(means), {k: k for k in means}
    diff: dict[str, float] = {}
    for i, a in enumerate(labels):
        for b in labels[i + 1:]:
            d = float(np.nanmax(np.abs(means[a] - means[b])))
            if np.isfinite(d) and d <= rtol * scale:
                ra, rb = parent[a], parent[b]
                for k, v in parent.items():
                    if v == rb:
                        parent[k] = ra
                diff[ra] = max(diff.get(ra, 0.0), diff.pop(rb, 0.0), d)
    groups = {}
    for k in labels:
        groups.setdefault(parent[k], []).append(k)
    return [(g, diff.get(root, 0.0)) for root, g in groups.items() if len(g) > 1]


def _draw_controller(ax, ro, name: str, style: dict, k: int, step: bool) -> None:
    t, m, s = _time_and_stats(ro, name)
    mk = style.get("marker")
    every = (k * max(1, t.size // 40), max(1, t.size // 8))
    ax.plot(t, m, color=style["color"], ls=style["ls"], lw=style["lw"], marker=mk, markevery=every,
            ms=5, mfc="white" if mk else None, alpha=style.get("alpha", 1.0), label=ro.label,
            drawstyle="steps-post" if step else "default", zorder=2 + k)
    if s is not None:
        ax.fill_between(t, m - s, m + s, color=style["color"], alpha=0.12, lw=0,
                        step="post" if step else None, zorder=1)


def grid_columns(sizes: Sequence[int] | int) -> int:
    """Columns of a grid of panels in groups of ``sizes`` (each group starts a row): one up
    to 4 panels, else 2, 3 or 4, whichever needs the fewest rows plus empty slots (ties: the
    fewer columns). A 7-DOF arm's 6 outputs and 7 torques: 3; its 7 + 7 states: 4."""
    sizes = [sizes] if isinstance(sizes, int) else [int(n) for n in sizes if n]
    if sum(sizes) <= 4:
        return 1

    def cost(c: int) -> int:
        rows = sum(-(-n // c) for n in sizes)
        return rows + (rows * c - sum(sizes))
    return min((2, 3, 4), key=lambda c: (cost(c), c))


def _groups(signals) -> list[list[str]]:
    items = list(signals)
    if all(isinstance(x, str) for x in items):
        return [items]
    return [[x] if isinstance(x, str) else list(x) for x in items]


def grid_axes(fig, groups: Sequence[Sequence[str]], ncols: int) -> list:
    """One axes per name, ``ncols`` a row, each group starting a new row, all sharing the
    time axis; tick labels and "time (s)" only under the lowest panel of each column.
    Returns [(name, axes)] in order."""
    rows = sum(-(-len(g) // ncols) for g in groups)
    gs = fig.add_gridspec(rows, ncols)
    placed, r, first = [], 0, None
    for g in groups:
        for k, name in enumerate(g):
            ax = fig.add_subplot(gs[r + k // ncols, k % ncols], sharex=first)
            first = first or ax
            placed.append((name, ax, r + k // ncols, k % ncols))
        r += -(-len(g) // ncols)
    lowest = {c: max(row for _, _, row, col in placed if col == c) for c in {p[3] for p in placed}}
    for _, ax, row, col in placed:
        if row == lowest[col]:
            ax.set_xlabel("time (s)")
        else:
            ax.tick_params(labelbottom=False)
    return [(name, ax) for name, ax, _, _ in placed]


def plot_comparison(results: Mapping, signals: Sequence, *, units=None, title: str | None = None,
                    rtol: float = 1e-3, ncols: int | None = None, targets: Mapping[str, float] | None = None,
                    scale: str = "auto"):
    """The same signals for several controllers, one panel per signal, mean +- 1 s.d. band.

    ``signals``: names, or groups of names (each group starts a new row of the grid, e.g.
    the outputs, then the controls); ``ncols`` panels a row (default :func:`grid_columns`:
    one column up to 4 panels), all panels sharing the time axis.
    ``targets``: {signal: value} drawn as a dotted line in that panel. ``scale``: "auto"
    (:func:`set_scale`: log or symlog for curves spanning decades) or "linear" (states:
    an angle that passes near 0 is no reason for a log axis). Each controller
    keeps one style in every panel and is named in the figure's legend; a panel's title
    names controllers whose curves coincide (within ``rtol`` of the panel's scale) and
    those that lack the signal; controllers that coincide in every panel are named once,
    under the figure's title.
    """
    if scale not in ("auto", "linear"):
        raise ValueError(f"plot_comparison: scale must be 'auto' or 'linear', found {scale!r}")
    groups = [g for g in _groups(signals) if g]
    n = sum(len(g) for g in groups)
    if not results or not n:
        raise ValueError("plot_comparison: need at least one controller and one signal")
    ncols = max(1, int(ncols or grid_columns([len(g) for g in groups])))
    rows = sum(-(-len(g) // ncols) for g in groups)
    fig = new_figure((7.5, 1.9 * rows + 1.2) if ncols == 1 else ((4.2 if ncols < 4 else 3.7) * ncols,
                                                                 1.75 * rows + 1.6))
    placed = grid_axes(fig, groups, ncols)
    same = {name: _comparison_panel(ax, results, name, units, (targets or {}).get(name), scale, rtol)
            for name, ax in placed}
    everywhere = set.intersection(*[set(g) for g in same.values()]) if len(same) > 1 else set()
    for name, ax in placed:
        notes = [f"{' = '.join(g)} coincide (max |difference| {d:.1e})" for g, d in same[name].items()
                 if g not in everywhere]
        missing = [k for k in results if not _has(results[k], name)]
        if missing:
            notes.append(f"not a signal of {', '.join(missing)}")
        ax.set_title(_wrap("; ".join(notes), 100 // ncols) or " ", fontsize=8 if ncols < 2 else 7, loc="left")
    handles, labels = [], []
    for _, ax in placed:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 6), fontsize=8)
    if title is None:
        ro0 = next(iter(results.values()))
        band = (f"mean +- 1 s.d. over {ro0.n_rollouts} rollouts" if ro0.n_rollouts > 1 else "deterministic")
        title = f"{', '.join(name for name, _ in placed)} of each controller ({band})"
    if everywhere:
        title += "\n" + "; ".join(f"{' = '.join(g)} coincide in every panel (max |difference| "
                                  f"{max(same[n][g] for n in same):.1e})" for g in sorted(everywhere))
    fig.suptitle(_wrap(title.replace("+-", "\u00b1"), 95 if ncols == 1 else 60 * ncols), fontsize=9)
    return fig


def _comparison_panel(ax, results: Mapping, name: str, units, target, scale: str, rtol: float) -> dict:
    """Draw one panel; returns {(labels that coincide): max |difference|}."""
    have = {k: ro for k, ro in results.items() if _has(ro, name)}
    step = any(name in ro.control_names for ro in have.values())
    for k, (label, ro) in enumerate(have.items()):
        _draw_controller(ax, ro, name, STYLES[list(results).index(label) % len(STYLES)], k, step)
    if target is not None and np.isfinite(target):
        ax.axhline(float(target), color="k", ls=":", lw=1.0, zorder=1.5, label="target")
    curves = [_time_and_stats(ro, name)[1] for ro in have.values()]
    if scale != "linear":
        scale = set_scale(ax, curves + ([np.array([float(target)])] if target is not None and np.isfinite(target) else []))
    ax.set_ylabel(axis_label(name, units) + (f"\n[{scale}]" if scale != "linear" else ""), fontsize=9)
    ax.grid(alpha=0.3)
    return {tuple(g): d for g, d in coincidences(have, name, rtol)}


def _wrap(text: str, width: int) -> str:
    import textwrap
    return "\n".join(textwrap.fill(line, width) for line in text.splitlines())


def _has(ro, name: str) -> bool:
    return name in ro.state_names or name in ro.control_names or name in ro.output_names


# -- uncontrolled manifold ---------------------------------------------------------------------

def ucm_setup(problem, units: Mapping[str, str] | None = None, rtol: float = 1e-8) -> dict | None:
    """The elemental variables of a task and its Jacobian on them, or None without redundancy.

    The elemental variables are the states the task outputs depend on; where they mix units
    (an arm's y = [p; pd] involves angles and angular velocities), only the outputs whose
    states share one unit are kept (the hand position: the Jacobian J = dp/dq). The task is
    redundant in the UCM sense when there are more elemental variables than rank H at x0.
    Returns {states (indices), rows (output indices), H (x -> full-width rows of dh/dx), unit}.
    """
    sym, h = problem.plant.sym, problem.task.h_expr
    units = units or {}
    rows, unit = [], None
    for i in range(h.numel()):
        dep = [j for j in range(sym.n_x) if ca.depends_on(h[i], sym.x[j])]
        us = {units.get(sym.states[j], UNKNOWN_UNIT) for j in dep}
        if dep and len(us) == 1 and (unit is None or us == {unit}):
            rows.append((i, dep))
            unit = us.pop()
    if not rows:
        return None
    states = sorted({j for _, dep in rows for j in dep})
    idx = [i for i, _ in rows]
    Hf = ca.Function("H_ucm", [sym.x, sym.p], [ca.jacobian(h[idx], sym.x)])
    H = lambda x: np.array(Hf(x, problem.p), float)  # noqa: E731
    sv = np.linalg.svd(H(problem.x0)[:, states], compute_uv=False)
    rank = int(np.sum(sv > rtol * max(sv.max(initial=0.0), 1e-300)))
    if len(states) <= rank:
        return None
    return {"states": states, "rows": idx, "H": H, "unit": unit, "rank": rank,
            "names": [sym.states[j] for j in states], "outputs": [problem.task.outputs[i] for i in idx]}


def plot_ucm(results: Mapping, problem, *, target=None, units=None, title: str | None = None):
    """Variance along the task and redundant (null-space) directions of the task Jacobian
    over time (the analysis of the paper's Figure 3c) and, with two elemental variables, the
    final states in their plane with the task manifold and 1-s.d. ellipses (Figure 2).
    Returns None when the task has no redundant direction (see :func:`ucm_setup`)."""
    from .analysis import ucm_variance
    info = ucm_setup(problem, units)
    noisy = {k: ro for k, ro in results.items() if ro.n_rollouts > 2}
    if info is None or not noisy:
        return None
    plane = len(info["states"]) == 2
    fig = new_figure((11.5 if plane else 6.5, 4.6))
    axes = fig.subplots(1, 2 if plane else 1, squeeze=False)[0]
    styles = {label: STYLES[list(results).index(label) % len(STYLES)] for label in noisy}
    if plane:
        _ucm_plane(axes[0], noisy, styles, problem, info, target)
    ax = axes[-1]
    curves, var_of = [], {}
    for k, (label, ro) in enumerate(noisy.items()):
        st = styles[label]
        var = var_of[label] = ucm_variance(ro, info["H"], states=info["states"])
        k0 = _first_spread(var)
        curves += [var["task"][k0:], var["redundant"][k0:]]
        ax.plot(ro.t[k0:], var["redundant"][k0:], color=st["color"], ls="-", lw=3.4 if k == 0 else 1.6,
                alpha=st.get("alpha", 1.0), label=f"{label}: redundant")
        ax.plot(ro.t[k0:], var["task"][k0:], color=st["color"], ls="--", lw=1.6, marker=st["marker"] or "x",
                markevery=(k * 3, max(1, ro.t.size // 8)), ms=4, label=f"{label}: task")
    set_scale(ax, curves, decades=1.0)
    same = _same_variance(var_of)
    ax.set(xlabel="time (s)", ylabel=f"variance per dimension ({info['unit']})$^2$",
           title=f"variance along task (dashed) and redundant (solid) directions\nof "
                 f"d({', '.join(info['outputs'])})/d({', '.join(info['names'])})"
                 + (f"; {same}" if same else ""))
    ax.title.set_fontsize(9)
    ax.legend(fontsize=7, loc="best", ncols=2 if len(noisy) > 2 else 1)
    ax.grid(alpha=0.3)
    ro0 = next(iter(noisy.values()))
    head = (f"Uncontrolled manifold ({problem.name}): {ro0.n_rollouts} rollouts, {100 * ro0.sigma:g}% "
            f"control-multiplicative noise; task rank {info['rank']} of {len(info['states'])} elemental variables")
    fig.suptitle(_wrap(head + (f"\n{title}" if title else ""), 150 if plane else 80), fontsize=10)
    return fig


def _first_spread(var: Mapping, rtol: float = 1e-9) -> int:
    """First step at which both variances exceed round-off (the rollouts start together)."""
    ok = [(v > rtol * max(float(np.max(v)), 1e-300)) for v in (var["task"], var["redundant"])]
    idx = np.flatnonzero(ok[0] & ok[1])
    return int(idx[0]) if idx.size else 1


def _same_variance(var_of: Mapping, rtol: float = 1e-3) -> str:
    """'a = b coincide' for controllers whose task and redundant variance curves coincide."""
    labels, groups = list(var_of), []
    for a in labels:
        for g in groups:
            b = var_of[g[0]]
            scale = max(float(np.max(b["task"])), float(np.max(b["redundant"])), 1e-300)
            if all(np.max(np.abs(var_of[a][d] - b[d])) <= rtol * scale for d in ("task", "redundant")):
                g.append(a)
                break
        else:
            groups.append([a])
    return "; ".join(f"{' = '.join(g)} coincide" for g in groups if len(g) > 1)


def _ucm_plane(ax, noisy: Mapping, styles: Mapping, problem, info: dict, target) -> None:
    """Final states in the plane of the two elemental variables, 1-s.d. ellipses, manifold."""
    i, j = info["states"]
    pts = np.concatenate([ro.x[:, -1][:, [i, j]] for ro in noisy.values()])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.15 * max(float((hi - lo).max()), 1e-6)
    for k, (label, ro) in enumerate(noisy.items()):
        st = styles[label]
        xy = ro.x[:, -1][:, [i, j]]
        if k == 0:      # hollow and larger: a controller drawn later on the same points stays visible
            ax.scatter(*xy.T, s=22, facecolors="none", edgecolors=st["color"], lw=0.7, alpha=0.6, label=label)
        else:
            ax.scatter(*xy.T, s=6, alpha=0.5, color=st["color"], marker=st["marker"] or "o", lw=0, label=label)
        _ellipse(ax, xy, st["color"], st["ls"], 3.0 if k == 0 else 1.6)
    if target is not None and len(info["rows"]) == 1 and np.isfinite(np.ravel(target)[info["rows"][0]]):
        _manifold(ax, problem, info, float(np.ravel(target)[info["rows"][0]]), lo - pad, hi + pad,
                  next(iter(noisy.values())).x[:, -1].mean(axis=0))
    names, u = info["names"], info["unit"]
    ax.set(xlabel=f"{names[0]} ({u})", ylabel=f"{names[1]} ({u})",
           title="final states with 1-s.d. covariance ellipses")
    ax.title.set_fontsize(9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)


def _ellipse(ax, xy: np.ndarray, color, ls, lw: float) -> None:
    C = np.cov(xy.T)
    w, V = np.linalg.eigh(C)
    a = np.linspace(0, 2 * np.pi, 100)
    pts = xy.mean(axis=0) + (V @ (np.sqrt(np.maximum(w, 0))[:, None] * np.vstack([np.cos(a), np.sin(a)]))).T
    ax.plot(*pts.T, color=color, ls=ls, lw=lw, zorder=5)


def _manifold(ax, problem, info: dict, level: float, lo, hi, x_ref) -> None:
    """The task manifold h(x) = target through the plane (other states at x_ref)."""
    i, j = info["states"]
    g1, g2 = np.meshgrid(np.linspace(lo[0], hi[0], 80), np.linspace(lo[1], hi[1], 80))
    X = np.tile(x_ref, (g1.size, 1))
    X[:, i], X[:, j] = g1.ravel(), g2.ravel()
    h = problem.task.h.map(g1.size)(X.T, np.tile(problem.p[:, None], (1, g1.size)))
    vals = np.array(h, float)[info["rows"][0]].reshape(g1.shape)
    cs = ax.contour(g1, g2, vals, levels=[level], colors="k", linestyles="--", linewidths=1.0)
    if cs.allsegs and any(len(s) for s in cs.allsegs[0]):
        ax.plot([], [], "k--", lw=1.0, label=f"task manifold {info['outputs'][0]} = {level:g}")
