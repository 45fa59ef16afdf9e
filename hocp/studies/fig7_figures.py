"""Figure 7 of the paper, drawn from a ``fig7_synergies`` summary and its arrays: (a) the
telescopic arm, (b) hierarchical vs optimal task and control vectors, (c, d) hand and elbow
under the optimal and the hierarchical law with 100% control-multiplicative noise."""
from __future__ import annotations

import numpy as np

from ..plotting import new_figure

__all__ = ["figure"]

STATE_LABELS = ["q1", "q2", "dq1", "dq2", "a1", "a2", "a3", "1", "p*"]
HIER, OPT = "tab:blue", "0.55"


def _schematic(ax) -> None:
    """(a) two unit masses on a line, E at q1 and H at q1 + q2; actuators wall-E, E-H, wall-H."""
    E, Hx = 0.2, 0.4
    ax.plot([0, 0], [-0.15, 0.35], color="k", lw=3)
    for y in np.linspace(-0.13, 0.33, 9):
        ax.plot([-0.03, 0], [y - 0.03, y], color="k", lw=0.8)
    for (x0, x1, y, name) in ((0, E, 0.0, "1"), (E, Hx, 0.0, "2"), (0, Hx, 0.22, "3")):
        xs = np.linspace(x0 + 0.015, x1 - 0.015, 41)
        ax.plot(xs, y + 0.018 * np.sin(np.linspace(0, 12 * np.pi, xs.size)), color="0.35", lw=1)
        ax.text((x0 + x1) / 2, y + 0.045, f"actuator {name}", ha="center", fontsize=7)
    ax.plot([Hx, Hx], [0.0, 0.22], color="0.35", lw=1)
    ax.plot(E, 0, "o", ms=14, color="tab:orange")
    ax.plot(Hx, 0, "o", ms=14, color="tab:blue")
    ax.text(E, -0.09, "E (elbow)\nat q1", ha="center", va="top", fontsize=7)
    ax.text(Hx, -0.09, "H (hand)\nat q1 + q2", ha="center", va="top", fontsize=7)
    ax.plot(0.47, 0, "k>", ms=6)
    ax.text(0.47, 0.05, "p*", ha="center", fontsize=8)
    ax.set(xlim=(-0.06, 0.52), ylim=(-0.3, 0.4), xlabel="position (m), wall at 0")
    ax.set_yticks([])
    ax.set_title("(a) telescopic arm: unit masses,\nspring-damper-force actuators", fontsize=9)
    for side in ("left", "right", "top"):
        ax.spines[side].set_visible(False)


def _bars(ax, a: np.ndarray, b: np.ndarray, labels, title: str) -> None:
    x = np.arange(len(labels))
    ax.bar(x - 0.2, a, 0.4, color=HIER, label="hierarchical: H (set by hand), sign(g) K (eq. 11)")
    ax.bar(x + 0.2, b, 0.4, color=OPT, label="optimal: H°, K° (leading singular vectors of L°)")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xticks(x, labels)
    ax.set(ylabel="element of the unit vector (dimensionless)")
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)


def _trajectories(ax, study: dict, arrays: dict, key: str, title: str, n_plot: int) -> int:
    t, X = arrays["t"], arrays[f"{key}/x"][:n_plot]
    for r in range(X.shape[0]):
        ax.plot(t, X[r, :, 0] + X[r, :, 1], color="tab:blue", lw=0.8, alpha=0.7,
                label="H (hand), one rollout each" if r == 0 else None)
        ax.plot(t, X[r, :, 0], color="tab:orange", lw=0.8, alpha=0.7, label="E (elbow)" if r == 0 else None)
    ax.plot(t, arrays["target"], "k--", lw=1.2, label="target p*")
    ax.set(xlabel="time (s)", ylabel="position (m)")
    ax.set_title(f"{title}\nhand RMS error {study['hand_rms_error'][key] * 1e3:.1f} mm, "
                 f"elbow s.d. {study['elbow_std'][key] * 1e3:.1f} mm", fontsize=9)
    ax.grid(alpha=0.3)
    return X.shape[0]


def figure(study: dict, arrays: dict, n_plot: int = 5):
    """The four panels of Figure 7."""
    fig = new_figure((13, 8.6))
    gs = fig.add_gridspec(2, 12)
    ax_a, ax_h, ax_k = fig.add_subplot(gs[0, :3]), fig.add_subplot(gs[0, 3:9]), fig.add_subplot(gs[0, 9:])
    _schematic(ax_a)
    H = np.asarray(study["H"]) / np.linalg.norm(study["H"])
    Kh = np.sign(study["g"]) * np.asarray(study["K"]) / np.linalg.norm(study["K"])
    _bars(ax_h, H, np.asarray(study["H_opt"]), STATE_LABELS, f"(b) task vectors, |cos| = {study['cos_H']:.4f}")
    ax_h.set_xlabel("state element (x = [q; dq; a; 1; p*])")
    _bars(ax_k, Kh, np.asarray(study["K_opt"]), ["u1", "u2", "u3"],
          f"(b) control vectors, |cos| = {study['cos_K']:.4f}")
    ax_k.set_xlabel("actuator")
    shown = 0
    for j, (key, title) in enumerate((("optimal", "(c) optimal  u = L° x"),
                                      ("hierarchical", "(d) hierarchical  u = K g H x (eq. 62)"))):
        ax = fig.add_subplot(gs[1, 6 * j:6 * (j + 1)])
        shown = _trajectories(ax, study, arrays, key, title, n_plot)
    handles, labels = ax_h.get_legend_handles_labels()
    h2, l2 = ax.get_legend_handles_labels()
    fig.legend(handles + h2, labels + l2, loc="outside lower center", ncols=3, fontsize=8)
    s = study["singular_values"]
    fig.suptitle(f"Figure 7 (Section 5.3): internal dynamics and synergies of the telescopic arm; Euler "
                 f"dt = {study['dt']:g} s, {100 * study['noise_sigma']:g}% control-multiplicative noise, "
                 f"{shown} of {study['rollouts']} rollouts shown\nsingular values of the optimal gain L°: "
                 f"({s[0]:.1f}, {s[1]:.2f}, {s[2]:.1e}), paper (447.6, 1.9, 0); high-level gain "
                 f"g = {study['g']:.4f} ({study['gain_method']})", fontsize=10)
    return fig
