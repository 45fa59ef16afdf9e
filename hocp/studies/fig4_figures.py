"""Figure 4 of the paper, drawn from a ``fig4_manipulators`` summary: (a) the family of
manipulators, (b) control energy, (c) acceleration error under noise; medians with the
interquartile band (the headline), means as hollow markers (secondary)."""
from __future__ import annotations

import numpy as np

from ..plotting import new_figure, set_scale

__all__ = ["figure"]

_STYLE = {"moore_penrose": ("C0", "o", "-"), "dynamically_consistent": ("C1", "s", "--"),
          "impedance": ("C2", "^", "-."), "operational_space": ("C3", "D", ":"),
          "hierarchical": ("C4", "v", "-")}


def _family(ax, ns) -> None:
    """Figure 4(a): each manipulator in the straight pose (equal links, hand 1 m away)."""
    for k, n in enumerate(sorted(ns)):
        y = -k
        xs = np.linspace(0.0, 1.0, n + 1)
        ax.plot(xs, np.full_like(xs, y), "-", color="0.35", lw=2.5, solid_capstyle="round")
        ax.plot(xs[:-1], np.full(n, y), "o", color="0.35", mfc="white", ms=4)
        ax.plot(xs[-1], y, "o", color="k", ms=6)
        ax.text(-0.06, y, f"n = {n}", ha="right", va="center", fontsize=8)
    ax.set(xlim=(-0.3, 1.08), ylim=(-len(ns) + 0.4, 0.6), xlabel="x (m), base at 0", yticks=[])
    ax.set_title("(a) manipulators: n equal links, 1 m, 1 kg\n(straight pose; filled: end effector)", fontsize=9)
    for side in ("left", "right", "top"):
        ax.spines[side].set_visible(False)


def _panel(ax, study: dict, key: str, ylabel: str, title: str, labels: dict) -> None:
    ns = study["ns"]
    med, iqr, mean = study[f"{key}_median"], study[f"{key}_iqr"], study[f"{key}_mean"]
    values = []
    for m in med:
        c, mk, ls = _STYLE.get(m, ("k", "o", "-"))
        y = np.array([med[m][str(n)] for n in ns])
        lo, hi = (np.array([iqr[m][str(n)][j] for n in ns]) for j in (0, 1))
        mu = np.array([mean[m][str(n)] for n in ns])
        ax.fill_between(ns, lo, hi, color=c, alpha=0.13, lw=0)
        ax.plot(ns, y, ls=ls, marker=mk, color=c, lw=1.8, ms=5, label=f"{labels.get(m, m)}: median, IQR band")
        ax.plot(ns, mu, ls="none", marker=mk, mfc="none", mec=c, ms=7, mew=0.9)
        values += [y, lo, hi, mu]
    set_scale(ax, values, decades=1.0)
    finite = np.concatenate(values)
    finite = finite[np.isfinite(finite) & (finite > 0)]
    if ax.get_yscale() == "log" and finite.size:
        ax.set_ylim(finite.min() / 1.6, finite.max() * 1.6)      # every point and band inside
    ax.set(xlabel="number of links n", ylabel=ylabel, xticks=ns)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, which="both" if ax.get_yscale() == "linear" else "major")


def figure(study: dict, labels: dict):
    """The three panels of Figure 4 from ``study`` (the summary's ``study`` dict); ``labels``
    the methods' legend names ({method: label})."""
    fig = new_figure((14.5, 4.9))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [0.7, 1, 1]})
    _family(axes[0], study["ns"])
    _panel(axes[1], study, "energy", r"control energy $\|\tau\|^2$ (N$^2$ m$^2$)",
           "(b) control energy", labels)
    _panel(axes[2], study, "accel_error", r"acceleration error $\|\ddot p - \ddot p^*\|$ (m/s$^2$)",
           f"(c) error under {100 * study['noise_sigma']:g}% control-multiplicative noise", labels)
    handles, labels = axes[1].get_legend_handles_labels()
    handles.append(axes[1].plot([], [], "ko", mfc="none", ls="none")[0])
    labels.append("mean over the database (secondary: heavy-tailed)")
    fig.legend(handles, labels, loc="outside lower center", ncols=3, fontsize=8)
    fig.suptitle(f"Figure 4 (Section 5.1): five ways to produce a desired end-effector acceleration on "
                 f"planar n-link manipulators; {study['samples']:,} random states per n (seed {study['seed']}); "
                 "lower is better", fontsize=10)
    return fig
