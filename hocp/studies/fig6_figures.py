"""Figure 6 of the paper, drawn from a ``fig6_arm_reaching`` summary and its arrays:
(b) hand paths of the three controllers, deterministic and under noise; (c) the open-loop
muscle excitations, one map per muscle and controller (movement direction across, time down,
dark = high), one colour bar per muscle row; and a bar chart of the cost per target.

Inputs used (stable across the study's revisions): study keys ``cost``, ``cost_noisy``,
``gap``, ``gap_noisy``, ``cost_per_target``, ``cost_noisy_per_target``,
``activation_similarity``, ``n_targets``, ``dt``, ``r``, ``noise_sigma``, ``start_hand``,
``targets`` (optional diagnostics ``cost_y_p_penalty_per_target``, ``cost_warm_per_target``);
arrays ``t``, ``targets``, ``start_hand`` and ``{c}/u``, ``{c}/hand``, ``{c}/hand_noisy``.
"""
from __future__ import annotations

import numpy as np

from ..plotting import new_figure

__all__ = ["figures", "paths_and_maps", "cost_figure", "CONTROLLERS", "LABELS", "MUSCLE_NAMES"]

CONTROLLERS = ("y_p", "y_p_pd", "optimal")
LABELS = {"y_p": "hierarchical, y = p", "y_p_pd": "hierarchical, y = [p; dp/dt]", "optimal": "optimal"}
MUSCLE_NAMES = {"SF": "shoulder flexors", "SX": "shoulder extensors", "EF": "elbow flexors",
                "EX": "elbow extensors", "BF": "biarticular flexors", "BX": "biarticular extensors"}
COLOURS = {"y_p": "tab:blue", "y_p_pd": "tab:orange", "optimal": "tab:green"}


def _paths(ax, arrays: dict, study: dict, c: str, n_plot: int) -> None:
    import matplotlib.patches as mpatches
    p0 = np.asarray(arrays["start_hand"])
    T = (np.asarray(arrays["targets"]) - p0) * 100
    noisy = np.asarray(arrays[f"{c}/hand_noisy"])
    for i in range(T.shape[0]):
        col = f"C{i % 10}"
        for r in range(min(n_plot, noisy.shape[1])):
            h = (noisy[i, r] - p0) * 100
            ax.plot(h[:, 0], h[:, 1], color=col, lw=0.5, alpha=0.45)
        h = (np.asarray(arrays[f"{c}/hand"][i]) - p0) * 100
        ax.plot(h[:, 0], h[:, 1], color="k", lw=1.6)
        ax.add_patch(mpatches.Circle(T[i], 1.0, fill=False, color=col, lw=1.2))
    ax.plot(0, 0, "ko", ms=4)
    ax.set_aspect("equal")
    lim = float(np.abs(T).max()) + 4
    ax.set(xlim=(-lim, lim), ylim=(-lim, lim), xlabel="hand x - start (cm)", ylabel="hand y - start (cm)")
    if c in study["gap"]:
        line = (f"cost {100 * study['gap'][c]:+.0f}% vs optimal, {100 * study['gap_noisy'][c]:+.0f}% "
                "under noise")
    else:
        line = f"cost {1e6 * study['cost'][c]:.2f}e-6, {1e6 * study['cost_noisy'][c]:.2f}e-6 under noise"
    ax.set_title(f"(b) {LABELS[c]}\n{line}", fontsize=9)


def _maps(fig, gs, arrays: dict, study: dict) -> None:
    from ..plants.arm import MUSCLES
    n_t, N = np.asarray(arrays["optimal/u"]).shape[:2]
    dirs = 360.0 * np.arange(n_t) / n_t
    step = 360.0 / n_t
    extent = (dirs[0] - step / 2, dirs[-1] + step / 2, N * study["dt"], 0.0)
    for j, m in enumerate(MUSCLES):
        vmax = max(float(np.asarray(arrays["optimal/u"])[:, :, j].max()), 0.05)
        row = []
        for col, c in enumerate(CONTROLLERS):
            ax = fig.add_subplot(gs[1 + j, col])
            im = ax.imshow(np.asarray(arrays[f"{c}/u"])[:, :, j].T, cmap="gray_r", vmin=0, vmax=vmax,
                           aspect="auto", extent=extent, interpolation="nearest")
            ax.set_xticks(dirs[:: max(1, n_t // 4)])
            ax.tick_params(labelsize=7, labelbottom=(j == len(MUSCLES) - 1), labelleft=(col == 0))
            ax.set_yticks([0, 0.25, 0.5])
            if col == 0:
                ax.set_ylabel(f"{MUSCLE_NAMES[m]} ({m})\ntime (s)", fontsize=8)
            if j == 0:
                sim = study["activation_similarity"].get(c)
                ax.set_title(f"(c) {LABELS[c]}\n" + (f"correlation with the optimum r = {sim:.2f}"
                                                     if sim is not None else "reference"), fontsize=9)
            if j == len(MUSCLES) - 1:
                ax.set_xlabel("movement direction (deg)", fontsize=8)
            row.append(ax)
        cb = fig.colorbar(im, ax=row, extend="max", pad=0.01, aspect=8)
        cb.set_label("excitation u\n(0-1)", fontsize=7)
        cb.ax.tick_params(labelsize=6)


def paths_and_maps(study: dict, arrays: dict, n_plot: int = 5):
    """Figure 6(b, c): hand paths, then the muscle maps of each controller."""
    fig = new_figure((12.5, 16.5))
    gs = fig.add_gridspec(7, 3, height_ratios=[2.6] + [1] * 6)
    for col, c in enumerate(CONTROLLERS):
        _paths(fig.add_subplot(gs[0, col]), arrays, study, c, n_plot)
    _maps(fig, gs, arrays, study)
    n_noisy = min(n_plot, np.asarray(arrays["optimal/hand_noisy"]).shape[1])
    radius = 100 * float(np.linalg.norm(np.asarray(arrays["targets"])[0] - np.asarray(arrays["start_hand"])))
    fig.suptitle(f"Figure 6 (Section 5.2): reaching with the six-muscle arm to {study['n_targets']} targets "
                 f"at {radius:.0f} cm in {(np.asarray(arrays['optimal/u']).shape[1]) * study['dt']:g} s\n"
                 f"(b) black: deterministic path; colour: {n_noisy} paths under "
                 f"{100 * study['noise_sigma']:.0f}% control-multiplicative noise. (c) open-loop muscle "
                 "excitations, dark = high;\neach row shares one grey scale from 0 to the optimum's maximum "
                 "for that muscle (colour bar; higher values drawn black)", fontsize=10)
    return fig


def cost_figure(study: dict):
    """Cost J (eq. 60) of every target, deterministic and under noise, per controller."""
    fig = new_figure((12, 4.4))
    axes = fig.subplots(1, 2)
    n = study["n_targets"]
    x = np.arange(n)
    for ax, key, title in ((axes[0], "cost_per_target", "deterministic"),
                           (axes[1], "cost_noisy_per_target",
                            f"{100 * study['noise_sigma']:.0f}% control-multiplicative noise (mean)")):
        for j, c in enumerate(CONTROLLERS):
            ax.bar(x + (j - 1) * 0.27, 1e6 * np.asarray(study[key][c]), 0.27, color=COLOURS[c], label=LABELS[c])
        ax.set_xticks(x, [f"{360 * i / n:.0f}" for i in range(n)])
        if key == "cost_per_target":
            _diagnostic_markers(ax, study, x)
        ax.set(xlabel="movement direction (deg)", ylabel="cost J, eq. 60 (1e-6 m$^2$ s)")
        ax.set_title(f"cost per target, {title}", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), fontsize=8)
    fig.suptitle(f"Figure 6 (Section 5.2): cost of each reach, r = {study['r']:g}", fontsize=10)
    return fig


def _diagnostic_markers(ax, study: dict, x) -> None:
    """y = p with the penalty low level (x) and both hierarchies warm-started from the optimum (^)."""
    if "cost_y_p_penalty_per_target" in study:
        ax.plot(x - 0.27, 1e6 * np.asarray(study["cost_y_p_penalty_per_target"]), "kx", ms=7,
                label="y = p with the penalty low level")
    if "cost_warm_per_target" in study:
        for j, c in enumerate(("y_p", "y_p_pd")):
            ax.plot(x + (j - 1) * 0.27, 1e6 * np.asarray(study["cost_warm_per_target"][c]), "k^", ms=5,
                    mfc="none", label="hierarchy started from the optimum" if j == 0 else None)


def figures(study: dict, arrays: dict, n_plot: int = 5) -> dict:
    """All Figure 6 images: ``fig6`` (b, c), ``fig6_costs`` and ``fig6a`` (the muscle model)."""
    from ..plants.arm import muscle_model_figure
    return {"fig6": paths_and_maps(study, arrays, n_plot), "fig6_costs": cost_figure(study),
            "fig6a": muscle_model_figure()}
