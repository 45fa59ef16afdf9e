"""The figures ``hocp run`` writes for a controller study (a spec without ``study:``).

For each target (file names without a suffix for a spec with one target, ``_target<i>``
with several, ``i`` the index of ``targets[i]`` in summary.json and of ``target<i>/`` in
trajectories.npz):

- ``comparison``: the task outputs, then the controls, of every controller (mean +- 1 s.d.
  over the noisy rollouts when there are any), the output's target a dotted line;
- ``states``: the plant's states, grouped by unit (joint angles, then velocities, ...),
  when some state is not itself a task output;
- ``ucm``: with ``analysis.ucm`` and a redundant task, variance along the task and
  redundant directions (:func:`hocp.plotting.plot_ucm`).

Many signals make a grid of small panels (:func:`hocp.plotting.grid_columns`: up to 3
columns, one shared time axis). Each title names the problem and the target (its index and
parameters). With several targets, ``paths`` shows every target in one figure: the task-space
paths of each controller (deterministic rollouts) in the planes of the first position
outputs (those in m), the noisy rollouts' final points, each target marked and numbered.
"""
from __future__ import annotations

from typing import Iterator, Mapping

import numpy as np

from .plotting import (STYLES, _wrap, failed_figure, new_figure, plot_comparison, plot_ucm, signal_units)

__all__ = ["run_figures", "iter_run_figures", "target_text", "figure_name"]

#: at most this many characters of the spec's description go into a title
DESCRIPTION_CHARS = 240


def figure_name(kind: str, target: int, n_targets: int) -> str:
    """``kind`` for a spec with one target, else ``kind_target<i>``."""
    return kind if n_targets == 1 else f"{kind}_target{target}"


def target_text(study, ti: int) -> str:
    """With several targets "target 3 of targets 0-7 (tx = 0.17964, ty = 0.84095)", else empty."""
    n = len(study.problems)
    if n == 1:
        return ""
    params = study.target_params[ti] if ti < len(study.target_params) else {}
    vals = ", ".join(f"{k} = {v:.5g}" if isinstance(v, (int, float)) else f"{k} = {v}" for k, v in params.items())
    return f"target {ti} of targets 0-{n - 1}" + (f" ({vals})" if vals else "")


def run_figures(study, result) -> dict:
    """The figures of a controller study (``hocp run`` without ``study:``), by file name:
    :func:`iter_run_figures` (per target: ``comparison``, ``states``, ``ucm``; with several
    targets ``comparison_target0`` ... and ``paths``)."""
    return dict(iter_run_figures(study, result))


def iter_run_figures(study, result) -> Iterator[tuple[str, object]]:
    """(file name, figure) of every figure of the run, built one at a time (the caller saves
    and closes each). Rollouts that diverged are left out (the title says whose); a
    controller without one of the signals is left out of that panel (its title says so). A
    figure that fails anyway becomes a note naming the error
    (:func:`~hocp.plotting.failed_figure`), never an exception. A paper study's run has no
    rollouts here (its figures are the study's own, ``result.figures``)."""
    if not result.rollouts or not study.problems:
        return
    n = len(result.rollouts)
    units = None
    for ti in range(n):
        for kind, make in (("comparison", _comparison), ("states", _states), ("ucm", _ucm)):
            name = figure_name(kind, ti, n)
            try:
                units = units if units is not None else signal_units(study.problems[0].plant, study.problems[0].task)
                fig = make(study, result, ti, units)
            except Exception as exc:  # noqa: BLE001 - a figure must not lose the computed results
                fig = failed_figure(name, exc)
            if fig is not None:
                yield name, fig
    if n > 1:
        try:
            fig = _paths(study, result, units or {})
        except Exception as exc:  # noqa: BLE001
            fig = failed_figure("paths", exc)
        if fig is not None:
            yield "paths", fig


def _finite_runs(runs: Mapping) -> tuple[dict, list[str]]:
    """The rollouts of each controller that did not diverge; labels with none left."""
    out, gone = {}, []
    for label, ro in runs.items():
        good = ro.finite() if hasattr(ro, "finite") else ro
        if good is None:
            gone.append(label)
        else:
            out[label] = good
    return out, gone


def _noisy(result, ti: int) -> dict:
    return result.noisy[ti] if ti < len(result.noisy) and result.noisy[ti] else {}


def _description(study) -> str:
    desc = (study.description or "").strip().splitlines()
    if not desc:
        return ""
    d = desc[0].strip()
    return d if len(d) <= DESCRIPTION_CHARS else d[:DESCRIPTION_CHARS - 3].rstrip() + "..."


def _title(study, result, ti: int, runs: Mapping, gone: list, what_of: str) -> str:
    ro0 = next(iter(runs.values()))
    what = (f"mean \u00b1 1 s.d. over {ro0.n_rollouts} rollouts, {100 * ro0.sigma:g}% control-multiplicative noise"
            if ro0.n_rollouts > 1 else "deterministic rollouts")
    tgt = target_text(study, ti)
    title = f"{study.name}{', ' + tgt if tgt else ''}: {what_of} of each controller ({what})"
    desc = _description(study)
    if desc:
        title += "\n" + desc
    noisy = _noisy(result, ti)
    left_out = {label: ro.n_rollouts - runs[label].n_rollouts for label, ro in noisy.items()
                if label in runs and runs[label].n_rollouts < ro.n_rollouts}
    if gone or left_out:
        title += "\n" + "; ".join([f"{', '.join(gone)}: diverged, not shown"] * bool(gone) +
                                  [f"{k}: {m} diverged rollouts left out" for k, m in left_out.items()])
    return title


def _comparison(study, result, ti: int, units):
    prob = study.problems[ti]
    runs, gone = _finite_runs(_noisy(result, ti) or result.rollouts[ti])
    if not runs:
        return None
    outputs, controls = list(prob.task.outputs), list(prob.plant.sym.controls)
    yt = study.y_target[ti] if ti < len(study.y_target) else None
    targets = {} if yt is None else {o: float(v) for o, v in zip(outputs, np.ravel(yt))}
    return plot_comparison(runs, [outputs, controls], units=units, targets=targets,
                           title=_title(study, result, ti, runs, gone, "outputs and controls"))


def _state_groups(prob, units: Mapping) -> list[list[str]]:
    """The states by unit, in order of first appearance (angles, velocities, activations)."""
    groups: dict[str, list[str]] = {}
    for s in prob.plant.sym.states:
        groups.setdefault(units.get(s, "?"), []).append(s)
    return list(groups.values())


def _shown_as_outputs(prob) -> bool:
    """Every state is itself one of the task outputs (the comparison shows them all)."""
    import casadi as ca
    sym, h = prob.plant.sym, prob.task.h_expr
    rows = [h[i] for i in range(h.numel())]
    return all(any(ca.is_equal(r, sym.x[j], 1) for r in rows) for j in range(sym.n_x))


def _states(study, result, ti: int, units):
    prob = study.problems[ti]
    if _shown_as_outputs(prob):
        return None
    runs, gone = _finite_runs(_noisy(result, ti) or result.rollouts[ti])
    if not runs:
        return None
    return plot_comparison(runs, _state_groups(prob, units), units=units, scale="linear",
                           title=_title(study, result, ti, runs, gone, "states"))


def _ucm(study, result, ti: int, units):
    if not (study.analysis.ucm and _noisy(result, ti)):
        return None
    runs, _ = _finite_runs(_noisy(result, ti))
    if not runs:
        return None
    tgt, desc = target_text(study, ti), _description(study)
    title = "\n".join(x for x in (tgt, desc) if x) or None
    return plot_ucm(runs, study.problems[ti], target=study.y_target[ti] if ti < len(study.y_target) else None,
                    units=units, title=title)


# -- every target in one figure ------------------------------------------------------------------

def _position_outputs(prob, units: Mapping) -> list[int]:
    """Indices of the first (up to 3) task outputs in metres: the task-space position."""
    return [i for i, o in enumerate(prob.task.outputs) if units.get(o) == "m"][:3]


def _paths(study, result, units: Mapping):
    prob = study.problems[0]
    pos = _position_outputs(prob, units)
    if len(pos) < 2:
        return None
    pairs = [(pos[0], pos[1])] + ([(pos[0], pos[2]), (pos[1], pos[2])] if len(pos) == 3 else [])
    labels = []
    for per in result.rollouts:
        labels += [k for k in per if k not in labels]
    fig = new_figure((5.2 * len(pairs), 5.4 if len(pairs) == 1 else 4.9))
    axes = fig.subplots(1, len(pairs), squeeze=False)[0]
    names = prob.task.outputs
    gone: list[str] = []
    for ax, (i, j) in zip(axes, pairs):
        gone = _path_panel(ax, study, result, labels, i, j)
        ax.set(xlabel=f"{names[i]} (m)", ylabel=f"{names[j]} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    handles, labs = axes[0].get_legend_handles_labels()
    fig.legend(handles, labs, loc="outside lower center", ncols=min(len(labs), 6), fontsize=8)
    noisy = next((r for per in result.noisy for r in per.values()), None)
    dots = (f"; dots: final points of the {noisy.n_rollouts} noisy rollouts ({100 * noisy.sigma:g}% noise)"
            if noisy is not None and noisy.n_rollouts > 1 else "")
    head = (f"{study.name}: task-space paths of each controller to each of the {len(result.rollouts)} targets "
            f"(lines: deterministic rollouts{dots}; x: target i, numbered 0-{len(result.rollouts) - 1})")
    desc = _description(study)
    if gone:
        head += f"\ndiverged, not drawn: {', '.join(gone)}"
    fig.suptitle(_wrap(head + (f"\n{desc}" if desc else ""), 50 * len(pairs) + 30), fontsize=9)
    return fig


def _path_panel(ax, study, result, labels: list, i: int, j: int) -> list[str]:
    """Draw the paths in the plane of outputs i, j; returns 'label (target t)' of the
    deterministic rollouts left out because they diverged."""
    gone, named = [], set()       # each controller (and "target") named once in the legend
    for ti, per in enumerate(result.rollouts):
        for label in labels:
            ro = per.get(label)
            if ro is None or not hasattr(ro, "y"):
                continue
            if hasattr(ro, "finite") and ro.finite() is None:
                gone.append(f"{label} (target {ti})")
                continue
            st = STYLES[labels.index(label) % len(STYLES)]
            y = np.asarray(ro.y)[0]
            ok = np.isfinite(y[:, i]) & np.isfinite(y[:, j])
            ax.plot(y[ok, i], y[ok, j], color=st["color"], ls=st["ls"], lw=min(st["lw"], 2.4),
                    alpha=st.get("alpha", 1.0), label=None if label in named else label,
                    zorder=2 + labels.index(label))
            named.add(label)
            noisy = _noisy(result, ti).get(label)
            good = noisy.finite() if noisy is not None and hasattr(noisy, "finite") else None
            if good is not None and good.n_rollouts > 1:
                end = np.asarray(good.y)[:, -1]
                ax.scatter(end[:, i], end[:, j], s=5, color=st["color"], alpha=0.45, lw=0, zorder=2)
        yt = study.y_target[ti] if ti < len(study.y_target) else None
        if yt is not None:
            ax.plot([yt[i]], [yt[j]], "kx", ms=8, mew=1.6, zorder=10, label=None if ti else "target")
            ax.annotate(str(ti), (yt[i], yt[j]), textcoords="offset points", xytext=(5, 4), fontsize=8)
    first = next((per[k] for per in result.rollouts for k in labels if k in per and hasattr(per[k], "y")), None)
    if first is not None:
        y0 = np.asarray(first.y)[0, 0]
        ax.plot([y0[i]], [y0[j]], "ko", ms=5, mfc="white", zorder=11, label="start")
    return gone
