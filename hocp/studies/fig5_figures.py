"""Figure 5 of the paper, drawn from a ``fig5_adaptation`` summary and its arrays: hand paths
(a) before learning (trivial dynamics) and (b) after (adapted), the optimum dashed in both,
gravity downward; (c) the total cost of every reach."""
from __future__ import annotations

import math

import numpy as np

from ..plotting import new_figure

__all__ = ["figure"]

COLOURS = {"trivial": "tab:blue", "adapted": "tab:red", "optimal": "0.35"}
TITLES = {"trivial": "(a) before learning: trivial dynamics, eq. 51",
          "adapted": "(b) after learning: adapted dynamics, eq. 58"}


def _arm(study: dict) -> np.ndarray:
    q1, q2 = study["start_posture"]
    elbow = 0.5 * np.array([math.cos(q1), math.sin(q1)])
    return np.array([[0.0, 0.0], elbow, elbow + 0.5 * np.array([math.cos(q1 + q2), math.sin(q1 + q2)])])


def _paths(ax, study: dict, arrays: dict, key: str, box) -> None:
    arm, targets = _arm(study), np.asarray(arrays["targets"])
    ax.plot(*arm.T, "-o", color="0.8", lw=6, ms=9, solid_capstyle="round", zorder=0, label="arm at the start")
    if study.get("joint_limits"):
        r = math.cos(math.radians(study["joint_ranges_deg"]["q2"][1]) / 2)   # reach at the elbow limit
        a = np.linspace(0, 2 * np.pi, 721)
        arc = r * np.column_stack([np.cos(a), np.sin(a)])
        inside = np.all((arc >= [box[0][0], box[1][0]]) & (arc <= [box[0][1], box[1][1]]), axis=1)
        runs = np.split(np.arange(a.size), np.flatnonzero(np.diff(inside.astype(int))) + 1)
        for k, run in enumerate(r_ for r_ in runs if inside[r_[0]]):    # only the arcs inside the box
            ax.plot(*arc[run].T, ":", color="0.55", lw=1, label=None if k else
                    f"closest reach: elbow at {study['joint_ranges_deg']['q2'][1]:.0f} deg")
    if "optimal/hand" in arrays:
        for i, h in enumerate(arrays["optimal/hand"]):
            ax.plot(*h.T, "--", color=COLOURS["optimal"], lw=1.3, label="optimum (NLP)" if i == 0 else None)
    for i, h in enumerate(arrays[f"{key}/hand"]):
        ax.plot(*h.T, color=COLOURS[key], lw=2.0, label=f"{key} (hierarchy)" if i == 0 else None)
    ax.plot(*targets.T, "o", ms=9, mfc="none", mec="k", mew=1.5, label="targets (0.3 m away)")
    ax.plot(*np.asarray(arrays["start_hand"]), "k+", ms=12, mew=2)
    ax.annotate("", xy=(0.94, 0.05), xytext=(0.94, 0.2), xycoords="axes fraction",
                arrowprops={"arrowstyle": "-|>", "color": "0.3", "lw": 1.5})
    ax.text(0.92, 0.12, "g", transform=ax.transAxes, color="0.3", fontsize=12, ha="right")
    ax.set_aspect("equal")
    ax.set(xlabel="hand x (m), shoulder at 0", ylabel="hand y (m)", xlim=box[0], ylim=box[1])
    ax.set_title(f"{TITLES[key]}\nJ = {1e4 * study[f'cost_{key}']:.3f}e-4 m$^2$, max deviation from the "
                 f"straight line {1e3 * study['path_curvature'][key]:.1f} mm (mean)", fontsize=9)
    ax.grid(alpha=0.3)


def _cost_bars(ax, study: dict) -> None:
    pt = study["per_target"]
    keys = [k for k in COLOURS if f"cost_{k}" in pt and pt[f"cost_{k}"] is not None]
    x = np.arange(len(pt["direction_deg"]))
    width = 0.8 / len(keys)
    for j, k in enumerate(keys):
        ax.bar(x + (j - (len(keys) - 1) / 2) * width, 1e4 * np.asarray(pt[f"cost_{k}"]), width,
               color=COLOURS[k], label=f"{k} (mean {1e4 * study[f'cost_{k}']:.3f})")
    ax.set_xticks(x, [f"{d:.0f}" for d in pt["direction_deg"]])
    ax.set(xlabel="reach direction (deg, 0 = +x, 90 = up)", ylabel="total cost, eq. 57 (1e-4 m$^2$)")
    ax.set_ylim(0, 1.25 * ax.get_ylim()[1])          # room for the legend above the bars
    ax.set_title("(c) total cost per reach", fontsize=9)
    ax.legend(fontsize=8, loc="upper center", ncols=len(keys), frameon=False)
    ax.grid(axis="y", alpha=0.3)


def _headline(study: dict) -> str:
    s = (f"Figure 5 (Section 5.1): 2-link arm under gravity, {study['targets']} reaches of "
         f"{study['target_distance']} m in {study['steps'] * study['dt']:g} s. Fit of eq. 58 explains "
         f"{100 * study['r2_accel']:.0f}% of pdd and {100 * study['r2_cost']:.0f}% of r (paper 87%, 95%); "
         f"adapting the high level cuts the total cost by {100 * study['cost_reduction']:.1f}% (paper 23%)")
    st = study.get("optimum_starts")
    if st:
        lim = "within the AAOS joint ranges" if study.get("joint_limits") else "without joint limits"
        s += (f"\noptimum: lowest cost of {len(st['names'])} starts per reach {lim}; the starts disagreed "
              f"on {st['targets_disagreeing']} of {study['targets']} reaches")
    return s


def figure(study: dict, arrays: dict):
    """The three panels of Figure 5 (``study``: the summary's ``study`` dict)."""
    fig = new_figure((15.5, 6.0))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1, 1, 1.05]})
    pts = np.concatenate([np.asarray(arrays[k]).reshape(-1, 2) for k in arrays if k.endswith("/hand")]
                         + [_arm(study)])
    lo, hi = pts.min(axis=0) - 0.05, pts.max(axis=0) + 0.05
    for ax, key in zip(axes[:2], ("trivial", "adapted")):
        _paths(ax, study, arrays, key, ((lo[0], hi[0]), (lo[1], hi[1])))
    handles, labels = [], []
    for ax in axes[:2]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), fontsize=8)
    _cost_bars(axes[2], study)
    fig.suptitle(_headline(study), fontsize=10)
    return fig
