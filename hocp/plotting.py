"""Matplotlib figures behind the results' ``.plot()``. The backend is left to the caller
(inline in notebooks; the CLI selects Agg; matplotlib picks Agg itself without a screen)."""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

__all__ = ["plot_rollouts", "plot_comparison", "plot_ucm"]


def _band(ax, t, arr, label):
    m, s = arr.mean(axis=0), arr.std(axis=0)
    line, = ax.plot(t, m, label=label)
    if arr.shape[0] > 1:
        ax.fill_between(t, m - s, m + s, alpha=0.2, color=line.get_color())


def plot_rollouts(ro, signals=None, ax=None):
    """Mean +- 1 sd of named signals (default: all outputs, then all controls)."""
    signals = list(signals) if signals is not None else list(ro.output_names) + list(ro.control_names)
    if ax is None:
        fig, axes = plt.subplots(len(signals), 1, figsize=(6, 1.8 * len(signals)), sharex=True, squeeze=False)
        axes = axes[:, 0]
    else:
        axes, fig = [ax] * len(signals), ax.figure
    for a, name in zip(axes, signals):
        arr = ro.signal(name)
        t = ro.t if arr.shape[1] == ro.t.size else ro.t[:-1]
        _band(a, t, arr, f"{ro.label}: {name}")
        a.set_ylabel(name)
        a.legend(fontsize=7)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def plot_comparison(results: dict, signals):
    """The same signals for several controllers, one panel per signal."""
    signals = list(signals)
    fig, axes = plt.subplots(len(signals), 1, figsize=(6, 1.8 * len(signals)), sharex=True, squeeze=False)
    for a, name in zip(axes[:, 0], signals):
        for ro in results.values():
            arr = ro.signal(name)
            t = ro.t if arr.shape[1] == ro.t.size else ro.t[:-1]
            _band(a, t, arr, f"{ro.label}")
        a.set_ylabel(name)
        a.legend(fontsize=7)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def plot_ucm(results: dict, x_index=(0, 1), target_line=None):
    """Final states of every rollout in the plane of two states (Figure 2 of the paper)."""
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    i, j = x_index
    for ro in results.values():
        ax.scatter(ro.x[:, -1, i], ro.x[:, -1, j], s=6, alpha=0.5, label=ro.label)
    if target_line is not None:
        lo = min(ax.get_xlim()[0], ax.get_ylim()[0])
        hi = max(ax.get_xlim()[1], ax.get_ylim()[1])
        s = np.linspace(lo, hi, 2)
        ax.plot(s, target_line - s, "k--", lw=1, label="task manifold")
    names = next(iter(results.values())).state_names
    ax.set_xlabel(names[i])
    ax.set_ylabel(names[j])
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig
