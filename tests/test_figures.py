"""Every figure hocp writes, rendered on small data and checked for structure, not pixels:
the number of data axes, axis labels with units, a title, no NaN in the drawn data, finite
limits, every curve, band and bar inside its axes (no clipping), axes legends covering no
data point, and a PDF next to the PNG."""
import re

import casadi as ca
import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
from matplotlib.collections import PathCollection, PolyCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.image import AxesImage  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

import hocp  # noqa: E402
from hocp.run_plots import run_figures  # noqa: E402
from hocp.plotting import (coincidences, plot_comparison, plot_ucm, save_figure,  # noqa: E402
                           set_scale, signal_units, ucm_setup)
from hocp.plants import make_plant  # noqa: E402
from hocp.studies import STUDIES, fig4, fig5, fig6_figures, fig7  # noqa: E402
from conftest import point_mass_problem  # noqa: E402

UNIT = re.compile(r"\(.+\)|^number of ")     # a unit, or a count


def data_axes(fig):
    return [a for a in fig.axes if not hasattr(a, "_colorbar")]


def _inside(vals, lim, log: bool) -> bool:
    lo, hi = sorted(lim)
    vals = np.asarray(vals, float)
    vals = vals[np.isfinite(vals)]
    if log:
        vals, lo, hi = np.log10(vals[vals > 0]), np.log10(lo), np.log10(hi)
    tol = 1e-9 * max(hi - lo, 1e-300)
    return bool(np.all((vals >= lo - tol) & (vals <= hi + tol)))


def _drawn_points(ax) -> np.ndarray:
    """Display coordinates of every data vertex of lines, scatters and bar tops."""
    pts = []
    for ln in ax.lines:
        xy = np.column_stack([ln.get_xdata(), ln.get_ydata()]).astype(float)
        if xy.size:
            pts.append(ln.get_transform().transform(xy))
    for c in ax.collections:
        if isinstance(c, PathCollection) and len(c.get_offsets()):
            pts.append(c.get_offset_transform().transform(c.get_offsets()))
    for p in ax.patches:
        if isinstance(p, Rectangle) and p.get_height() != 0:
            x, y, w, h = p.get_x(), p.get_y(), p.get_width(), p.get_height()
            pts.append(ax.transData.transform([[x + w / 2, y + h]]))
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def _numeric(text: str) -> bool:
    t = text.replace("\u2212", "-").strip("$").replace("\\mathdefault{", "").replace("}", "")
    try:
        float(t.replace("^", "e").replace("{", "")) if "^" not in t else float(t.split("^")[0] or "1")
        return True
    except ValueError:
        return False


def _check_axes(ax) -> None:
    log = {"x": ax.get_xscale() == "log", "y": ax.get_yscale() == "log"}
    for axis, lim in (("x", ax.get_xlim()), ("y", ax.get_ylim())):
        assert np.isfinite(lim).all() and lim[0] != lim[1], (axis, lim)
    for name, ticks in (("x", ax.get_xticklabels()), ("y", ax.get_yticklabels())):
        label = ax.get_xlabel() if name == "x" else ax.get_ylabel()
        texts = [t.get_text() for t in ticks if t.get_visible() and t.get_text()]
        if any(_numeric(t) for t in texts):          # a numeric axis needs its label and unit
            assert label and UNIT.search(label), f"axis label without unit: {label!r} ({ax.get_title()!r})"
        elif texts:                                   # a categorical one its label
            assert label, f"categorical axis without label ({ax.get_title()!r})"
    for ln in ax.lines:
        x, y = np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)
        assert not np.isnan(x).any() and not np.isnan(y).any(), ln.get_label()
        if x.size and ln.get_transform() == ax.transData:
            assert _inside(x, ax.get_xlim(), log["x"]) and _inside(y, ax.get_ylim(), log["y"]), \
                f"curve {ln.get_label()!r} clipped in {ax.get_title()!r}"
    for c in ax.collections:
        if isinstance(c, PolyCollection):
            for path in c.get_paths():
                v = path.vertices
                assert np.isfinite(v).all()
                assert _inside(v[:, 1], ax.get_ylim(), log["y"]), f"band clipped in {ax.get_title()!r}"
    for p in ax.patches:
        if isinstance(p, Rectangle) and p.get_height() != 0:
            assert _inside([p.get_y(), p.get_y() + p.get_height()], ax.get_ylim(), log["y"])
    for im in ax.images:
        if isinstance(im, AxesImage):
            assert np.isfinite(np.asarray(im.get_array(), float)).all()
    leg = ax.get_legend()
    if leg is not None:
        box = leg.get_window_extent()
        pts = _drawn_points(ax)
        hidden = pts[(pts[:, 0] > box.x0) & (pts[:, 0] < box.x1) & (pts[:, 1] > box.y0) & (pts[:, 1] < box.y1)]
        assert len(hidden) == 0, f"the legend of {ax.get_title()!r} covers {len(hidden)} data points"


def check_figure(fig, tmp_path, name: str, n_axes: int) -> list:
    """The structural checks; returns the data axes."""
    assert isinstance(fig, Figure)
    paths = save_figure(fig, tmp_path / name)          # draws the figure (legend boxes, layout)
    assert paths[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and paths[1].read_bytes()[:5] == b"%PDF-"
    axes = data_axes(fig)
    assert len(axes) == n_axes, [a.get_title() for a in axes]
    assert fig.get_suptitle() or all(a.get_title() for a in axes)
    for ax in axes:
        _check_axes(ax)
    _check_text_inside(fig)
    return axes


def _check_text_inside(fig) -> None:
    """Titles, labels and legends lie inside the figure (nothing cut off at the edges)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    r = canvas.get_renderer()
    W, H = fig.bbox.width, fig.bbox.height
    items = [fig._suptitle] if fig._suptitle is not None else []
    items += list(fig.legends)
    for ax in fig.axes:
        items += [ax.title, ax._left_title, ax.xaxis.label, ax.yaxis.label]
    for it in items:
        if not it.get_visible() or (hasattr(it, "get_text") and not it.get_text().strip()):
            continue
        b = it.get_window_extent(r)
        assert b.x0 >= -1 and b.y0 >= -1 and b.x1 <= W + 1 and b.y1 <= H + 1, \
            f"cut off at the figure edge: {getattr(it, 'get_text', lambda: 'legend')()!r}"


def _texts(fig) -> str:
    out = [fig.get_suptitle()] + [t.get_text() for lg in fig.legends for t in lg.get_texts()]
    for ax in fig.axes:
        out += [ax.get_title(), ax.get_title(loc="left"), ax.get_xlabel(), ax.get_ylabel()]
        out += [t.get_text() for t in ax.texts]
        if ax.get_legend():
            out += [t.get_text() for t in ax.get_legend().get_texts()]
    return "\n".join(out)


# -- the paper studies -------------------------------------------------------------------------

def test_fig4_figure_and_headline_statistics(tmp_path):
    """Figure 4: (a) family, (b) energy on a log axis, (c) error; medians inside their IQR."""
    o = {**STUDIES["fig4_manipulators"].defaults, "samples": 400, "ns": [2, 3, 7]}
    out = fig4.run(o)
    s = out.study
    for q in ("energy", "accel_error"):
        for m, per_n in s[f"{q}_median"].items():
            for n, med in per_n.items():
                lo, hi = s[f"{q}_iqr"][m][n]
                assert 0 < lo <= med <= hi
                assert s[f"{q}_mean"][m][n] > 0
    axes = check_figure(out.figures["fig4"], tmp_path, "fig4", 3)
    assert axes[1].get_yscale() == "log"
    assert "N$^2$ m$^2$" in axes[1].get_ylabel() and "m/s$^2$" in axes[2].get_ylabel()
    assert all(f"n = {n}" in _texts(out.figures["fig4"]) for n in o["ns"])


def test_fig4_statistics_are_those_of_each_database_drawn_in_turn():
    """figure4_statistics against a loop written here: for each n in turn from one generator,
    the database (sample_batch), one noise draw shared by every method, and numpy's
    percentiles and mean of each method's energy and error; the same numbers."""
    from hocp.baselines import KINEMATIC, METHODS, energy_and_error, sample_batch
    ns, size = [3, 4], 300
    a = fig4.figure4_statistics(np.random.default_rng(7), ns, size, 0.1, delta=0.01, jdot="compensate")
    rng = np.random.default_rng(7)
    for i, n in enumerate(ns):
        batch = sample_batch(n, size, rng)
        eps = rng.standard_normal((size, n))
        for m in METHODS:
            opts = {"delta": 0.01, "jdot": "compensate"} if m in KINEMATIC else {}
            r = energy_and_error(m, batch, 0.1, eps=eps, **opts)
            for q, v in (("energy", r.energy), ("accel_error", r.error)):
                np.testing.assert_allclose([a[q][st][m][i] for st in ("q25", "median", "q75", "mean")],
                                           [*np.percentile(v, [25, 50, 75]), v.mean()], rtol=1e-12)


def test_fig5_figure(tmp_path):
    o = {**STUDIES["fig5_adaptation"].defaults, "steps": 60, "dt": 0.005, "targets": 3, "optimum_random_starts": 1}
    out = fig5.run(o)
    fig = out.figures["fig5"]
    axes = check_figure(fig, tmp_path, "fig5", 3)
    assert "paper 23%" in fig.get_suptitle() and "87%" in fig.get_suptitle()
    assert f"disagreed on {out.study['optimum_starts']['targets_disagreeing']} of 3" in fig.get_suptitle()
    assert [len(a.patches) for a in axes[2:]] == [9]        # 3 controllers x 3 reaches


def _fig6_inputs(n_t=3, N=10, R=4, seed=0):
    """Synthetic inputs restricted to the keys the fig6 figures promise to rely on."""
    rng = np.random.default_rng(seed)
    p0 = np.array([0.0, 0.45])
    ang = 2 * np.pi * np.arange(n_t) / n_t
    targets = p0 + 0.15 * np.column_stack([np.cos(ang), np.sin(ang)])
    s = np.linspace(0, 1, N + 1)[:, None]
    arrays = {"t": 0.05 * np.arange(N + 1), "targets": targets, "start_hand": p0}
    C = fig6_figures.CONTROLLERS
    for c in C:
        hand = p0 + s[None] * (targets - p0)[:, None, :]
        arrays[f"{c}/hand"] = hand
        arrays[f"{c}/hand_noisy"] = hand[:, None] + 0.005 * rng.standard_normal((n_t, R, N + 1, 2))
        arrays[f"{c}/u"] = rng.uniform(0, 1, (n_t, N, 6))
        arrays[f"{c}/x"] = np.zeros((n_t, N + 1, 10))
    cost = {c: list(rng.uniform(1e-6, 5e-5, n_t)) for c in C}
    study = {"cost": {c: float(np.mean(v)) for c, v in cost.items()},
             "cost_noisy": {c: 2 * float(np.mean(v)) for c, v in cost.items()},
             "cost_per_target": cost, "cost_noisy_per_target": {c: [2 * v for v in cost[c]] for c in C},
             "gap": {c: 0.5 for c in C[:2]}, "gap_noisy": {c: 0.7 for c in C[:2]},
             "gap_per_target": {c: [0.5] * n_t for c in C[:2]}, "gap_noisy_per_target": {c: [0.7] * n_t for c in C[:2]},
             "activation_similarity": {c: 0.5 for c in C[:2]}, "n_targets": n_t, "dt": 0.05, "r": 1e-5,
             "noise_sigma": 1.0, "start_hand": p0.tolist(), "targets": targets.tolist()}
    return study, arrays


def test_fig6_figures_on_the_stable_inputs(tmp_path):
    """Figure 6 (b, c): 3 path panels + 6 muscles x 3 controllers, a colour bar per muscle
    row, muscle names, no internal controller names; the cost figure: 2 panels."""
    from hocp.plants.arm import MUSCLES
    study, arrays = _fig6_inputs()
    fig = fig6_figures.paths_and_maps(study, arrays, n_plot=2)
    check_figure(fig, tmp_path, "fig6", 3 + 6 * 3)
    assert sum(hasattr(a, "_colorbar") for a in fig.axes) == 6
    text = _texts(fig)
    for m in MUSCLES:
        assert f"{fig6_figures.MUSCLE_NAMES[m]} ({m})" in text
    assert "y_p" not in text and "p_pd" not in text
    costs = fig6_figures.cost_figure(study)
    check_figure(costs, tmp_path, "fig6_costs", 2)
    assert "y_p" not in _texts(costs)


def test_fig7_figure(tmp_path):
    o = {**STUDIES["fig7_synergies"].defaults, "horizon": 0.5, "rollouts": 3, "cost_targets": 2, "dt_sweep": []}
    out = fig7.run(o)
    fig = out.figures["fig7"]
    check_figure(fig, tmp_path, "fig7", 5)
    assert "(a) telescopic arm" in _texts(fig)


# -- the figures of a controller study ---------------------------------------------------------

@pytest.fixture(scope="module")
def minimal_intervention():
    from pathlib import Path
    spec = Path(__file__).resolve().parent.parent / "problems" / "minimal_intervention.yaml"
    study = hocp.load_study(spec, ["noise.rollouts=40"])
    return study, hocp.run_study(study)


def test_comparison_and_ucm_of_figure_2(minimal_intervention, tmp_path):
    """The hierarchy and the optimum coincide here (gap 0): the figures say so, and the
    hierarchy keeps its own style (drawn underneath, wider) instead of vanishing."""
    study, result = minimal_intervention
    figs = run_figures(study, result)
    assert set(figs) == {"comparison", "states", "ucm"}          # one target: no suffix
    axes = check_figure(figs["comparison"], tmp_path, "comparison", 3)
    assert "hierarchical = optimal coincide in every panel" in figs["comparison"].get_suptitle()
    assert not any("coincide" in a.get_title(loc="left") for a in axes)       # said once, not per panel
    styles = {ln.get_label(): (ln.get_linestyle(), ln.get_linewidth()) for ln in axes[0].lines}
    assert styles["hierarchical"] != styles["optimal"] and styles["hierarchical"][1] > styles["optimal"][1]
    ucm = check_figure(figs["ucm"], tmp_path, "ucm", 2)
    assert ucm[0].get_xlabel() == "x1 (a.u.)" and ucm[1].get_yscale() == "log"
    assert "hierarchical = optimal coincide" in ucm[1].get_title()


def test_no_ucm_without_redundancy_and_a_missing_signal_is_named(tmp_path):
    """Point mass, y = p: one state, one output, nothing redundant, so no ucm figure; a
    controller without an output of the main task is named in the panel, not a KeyError."""
    prob = point_mass_problem()
    assert ucm_setup(prob, signal_units(prob.plant, prob.task)) is None
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task))
    ro = hocp.simulate(prob, hocp.design_reduced_lq(ll, R_v=[[1.0]]), label="hier")
    other = hocp.simulate(prob, hocp.design_state_lq(prob, Q=np.zeros((2, 2)), QN=100 * np.eye(2),
                                                     x_target=[1.0, 0.0], label="lq"), label="lq")
    other = type(other)(**{**other.__dict__, "output_names": ("other",)})
    fig = plot_comparison({"hier": ro, "lq": other}, ["pos", "f"], units=signal_units(prob.plant, prob.task))
    axes = check_figure(fig, tmp_path, "comparison", 2)
    assert "not a signal of lq" in axes[0].get_title(loc="left")
    assert axes[0].get_ylabel() == "pos (m)" and axes[1].get_ylabel() == "f (N)"
    assert plot_ucm({"hier": ro}, prob) is None


def _arm_problem(n: int, outputs: str):
    pl = make_plant("planar_manipulator", {}, extra_params=None) if n == 2 else \
        hocp.plants.planar_manipulator(n)
    sig = pl.signals
    y = [sig["hand_x"], sig["hand_y"]] + ([sig["hand_vx"], sig["hand_vy"]] if outputs == "p_pd" else [])
    task = hocp.Task(pl, ca.vertcat(*y))
    cost = hocp.Cost(pl.sym, task=task, terminal_y=ca.sumsqr(task.y[:2] - ca.DM([0.3, 0.5])), R=1e-3)
    x0 = np.r_[np.linspace(0.6, 0.3, n), np.zeros(n)]
    return hocp.Problem(pl, task, cost, dt=0.01, steps=20, x0=x0)


def test_ucm_on_the_task_jacobian_of_arms(tmp_path):
    """Arms: the UCM uses the joint angles and the hand-position rows (J = dp/dq), never
    angles and angular velocities mixed. Two links: no redundancy; three: one null direction."""
    two = _arm_problem(2, "p_pd")
    assert ucm_setup(two, signal_units(two.plant, two.task)) is None
    three = _arm_problem(3, "p_pd")
    units = signal_units(three.plant, three.task)
    info = ucm_setup(three, units)
    assert info["names"] == ["q1", "q2", "q3"] and info["rank"] == 2 and info["unit"] == "rad"
    ll = hocp.LowLevelController(three, hocp.HighLevelModel.point_mass(three.task))
    ro = hocp.simulate(three, hocp.design_reduced_lq(ll), sigma=0.3, rollouts=12,
                       rng=np.random.default_rng(0), label="hierarchical")
    fig = plot_ucm({"hierarchical": ro}, three, units=units)
    axes = check_figure(fig, tmp_path, "ucm_arm", 1)
    assert "(rad)$^2$" in axes[0].get_ylabel()


#: the bundled planar 4-link reach, two of its targets, a short horizon, few rollouts
PLANAR = ["targets=[{tx: 0.43571, ty: 0.73489}, {tx: 0.28571, ty: 0.88489}]", "horizon.steps=30",
          "horizon.dt=0.01", "noise.rollouts=6", "noise.sigma=0.05", "analysis.ucm=true",
          "controllers=[{type: hierarchical, label: hierarchical, design: trajopt, trajopt: {max_iter: 40}}, "
          "{type: optimal, label: optimal, starts: none, noise_aware: false}]"]


@pytest.fixture(scope="module")
def planar_two_targets():
    from pathlib import Path
    study = hocp.load_study(Path(__file__).resolve().parent.parent / "problems" / "planar_arm_reach.yaml", PLANAR)
    return study, hocp.run_study(study)


def _columns(axes) -> int:
    return len({round(a.get_position().x0, 3) for a in axes})


def test_run_figures_for_every_target(planar_two_targets, tmp_path):
    """Several targets: comparison, states and ucm per target (file names say which), the
    target's index and parameters in every title, units on every axis, a grid of panels that
    share the time axis (labelled under the lowest panel of each column), the output targets
    as dotted lines, and one figure with every target's task-space paths."""
    study, result = planar_two_targets
    figs = run_figures(study, result)
    assert set(figs) == {f"{k}_target{i}" for k in ("comparison", "states", "ucm") for i in (0, 1)} | {"paths"}
    for i, params in enumerate(("tx = 0.43571, ty = 0.73489", "tx = 0.28571, ty = 0.88489")):
        head = f"planar_arm_reach, target {i} of targets 0-1 ({params})"
        comp = check_figure(figs[f"comparison_target{i}"], tmp_path, f"c{i}", 8)
        assert figs[f"comparison_target{i}"].get_suptitle().startswith(head)
        assert _columns(comp) == 4                 # px py vx vy / tau1 ... tau4
        assert [a.get_ylabel() for a in comp] == ["px (m)", "py (m)", "vx (m/s)", "vy (m/s)",
                                                  "tau1 (N m)", "tau2 (N m)", "tau3 (N m)", "tau4 (N m)"]
        assert [a.get_xlabel() for a in comp] == [""] * 4 + ["time (s)"] * 4
        dotted = [ln for ln in comp[0].lines if ln.get_label() == "target"]
        assert len(dotted) == 1 and dotted[0].get_ydata()[0] == pytest.approx(study.y_target[i][0])
        legend = [t.get_text() for t in figs[f"comparison_target{i}"].legends[0].get_texts()]
        assert legend == ["hierarchical", "optimal", "target"]
        states = check_figure(figs[f"states_target{i}"], tmp_path, f"s{i}", 8)
        assert [a.get_ylabel() for a in states][::4] == ["q1 (rad)", "dq1 (rad/s)"] and _columns(states) == 4
        assert figs[f"states_target{i}"].get_suptitle().startswith(head)
        check_figure(figs[f"ucm_target{i}"], tmp_path, f"u{i}", 1)
        assert f"target {i} of targets 0-1 ({params})" in figs[f"ucm_target{i}"].get_suptitle()
    paths = check_figure(figs["paths"], tmp_path, "paths", 1)
    assert (paths[0].get_xlabel(), paths[0].get_ylabel()) == ("px (m)", "py (m)")
    marks = [ln for ln in paths[0].lines if ln.get_marker() == "x"]
    np.testing.assert_allclose([(m.get_xdata()[0], m.get_ydata()[0]) for m in marks], [(0.43571, 0.73489),
                                                                                        (0.28571, 0.88489)])
    assert [t.get_text() for t in paths[0].texts] == ["0", "1"]
    first = next(ln for ln in paths[0].lines if ln.get_label() == "hierarchical")     # target 0's path
    np.testing.assert_allclose((first.get_xdata()[-1], first.get_ydata()[-1]), result.rollouts[0]["hierarchical"].y[0, -1, :2])


def test_paths_leave_out_a_diverged_rollout_and_say_so(planar_two_targets, tmp_path):
    """A deterministic rollout that diverged (recorded in its divergence) is not drawn, the
    title names it, and its controller is still in the legend from the other target."""
    import dataclasses
    study, result = planar_two_targets
    bad = dataclasses.replace(result.rollouts[0]["optimal"], divergence=({"rollout": 0, "step": 3},))
    hurt = dataclasses.replace(result, rollouts=[{**result.rollouts[0], "optimal": bad}, result.rollouts[1]])
    fig = run_figures(study, hurt)["paths"]
    axes = check_figure(fig, tmp_path, "paths_gone", 1)
    assert "diverged, not drawn: optimal (target 0)" in fig.get_suptitle()
    drawn = [ln for ln in axes[0].lines if ln.get_color() == "C3" and len(ln.get_xdata()) > 1]
    assert len(drawn) == 1                        # optimal's path to target 1 only
    assert "optimal" in [t.get_text() for t in fig.legends[0].get_texts()]


class _Stub:
    """Rollouts-like: named signals, R = 3 rollouts of 11 samples."""

    def __init__(self, label, outputs, controls, k):
        self.label, self.t, self.sigma = label, np.linspace(0, 1, 11), 0.1
        self.output_names, self.control_names, self.state_names = tuple(outputs), tuple(controls), ()
        self.n_rollouts = 3
        self._k = k

    def signal(self, name):
        names = self.output_names + self.control_names
        i = names.index(name)
        n = 10 if name in self.control_names else 11
        base = np.sin(np.linspace(0, 6, n) + i) * (i + 1)        # signed: linear axes
        return base + self._k * 0.1 + np.arange(3)[:, None] * 0.01


def test_many_signals_make_a_compact_grid(tmp_path):
    """A 7-joint arm: 6 outputs and 7 torques in 3 columns (the outputs' rows, then the
    torques' rows), every panel with its unit and all on one time axis."""
    outputs = ["px", "py", "pz", "vx", "vy", "vz"]
    controls = [f"tau_j{i}" for i in range(1, 8)]
    units = {**{o: "m" if o[0] == "p" else "m/s" for o in outputs}, **{c: "N m" for c in controls}}
    runs = {lab: _Stub(lab, outputs, controls, k) for k, lab in enumerate(["hier_lq", "hier_trajopt", "optimal"])}
    fig = plot_comparison(runs, [outputs, controls], units=units, title="arm7: outputs and controls")
    axes = check_figure(fig, tmp_path, "grid", 13)
    assert _columns(axes) == 3
    rows = sorted({round(a.get_position().y0, 3) for a in axes}, reverse=True)
    assert len(rows) == 5                          # 2 rows of outputs, 3 of torques (7 = 3 + 3 + 1)
    assert [round(a.get_position().y0, 3) for a in axes[6:9]] == [rows[2]] * 3   # torques start a new row
    assert all(a.get_shared_x_axes().joined(a, axes[0]) for a in axes)
    assert [a.get_xlabel() for a in axes].count("time (s)") == 3
    assert axes[-1].get_ylabel() == "tau_j7 (N m)" and axes[0].get_ylabel() == "px (m)"
    assert fig.get_size_inches()[1] < 12          # not 13 stacked panels
    assert [t.get_text() for t in fig.legends[0].get_texts()] == list(runs)
    from hocp.plotting import grid_columns
    assert [grid_columns(s) for s in ([6, 7], [7, 7], [4, 4], [3], 4, [2, 2, 6], [4, 6])] == [3, 4, 4, 1, 1, 2, 2]
    with pytest.raises(ValueError, match="scale must be"):
        plot_comparison(runs, outputs, scale="log")
    twin = _Stub("twin", outputs, controls, 0)
    twin.signal = lambda name: runs["hier_lq"].signal(name) + (0.5 if name in outputs else 0.0)
    fig = plot_comparison({**runs, "twin": twin}, [outputs, controls], units=units, title="twin")
    axes = check_figure(fig, tmp_path, "twin", 13)
    assert ["hier_lq = twin coincide" in a.get_title(loc="left") for a in axes] == [False] * 6 + [True] * 7
    assert "every panel" not in fig.get_suptitle()


def test_cli_writes_png_and_pdf(tmp_path):
    from pathlib import Path
    from hocp.cli import main
    spec = Path(__file__).resolve().parent.parent / "problems" / "minimal_intervention.yaml"
    out = tmp_path / "mi"
    assert main(["run", str(spec), "--out", str(out), "--quiet", "--set", "noise.rollouts=20"]) == 0
    for name in ("comparison", "ucm"):
        assert (out / f"{name}.png").stat().st_size > 10_000
        assert (out / f"{name}.pdf").read_bytes()[:5] == b"%PDF-"


# -- helpers -----------------------------------------------------------------------------------

def test_set_scale_and_coincidences():
    fig = Figure()
    ax = fig.subplots()
    assert set_scale(ax, [np.array([1e-3, 1.0, 10.0])]) == "log"
    assert set_scale(ax, [np.array([1.0, 5.0])]) == "linear"
    assert set_scale(ax, [np.array([-300.0, 300.0]), np.array([-1.0, 1.0])]) == "symlog"

    class R:
        def __init__(self, y):
            self.t, self.y = np.arange(5.0), y
            self.state_names, self.control_names, self.output_names = (), (), ("s",)

        def signal(self, name):
            if name != "s":
                raise KeyError(name)
            return self.y

    a = np.ones((3, 5))
    groups = coincidences({"a": R(a), "b": R(a + 1e-9), "c": R(2 * a)}, "s")
    assert [g for g, _ in groups] == [["a", "b"]] and groups[0][1] == pytest.approx(1e-9)
    assert coincidences({"a": R(a), "c": R(2 * a)}, "s") == []


def test_signal_units():
    prob = point_mass_problem()
    u = signal_units(prob.plant, prob.task)
    assert u["pos"] == "m" and u["p"] == "m" and u["v"] == "m/s" and u["f"] == "N"
    S = hocp.symbols(["z"], ["w"])
    pl = hocp.Plant(S, -S.x, ca.DM(1.0))
    assert signal_units(pl, hocp.Task(pl, 2 * S.x))["y0"] == "spec units"
    arm = hocp.plants.planar_manipulator(4)
    u = signal_units(arm, hocp.Task(arm, ca.vertcat(arm.signals["hand_x"], arm.signals["hand_vy"]), outputs=["px", "vy"]))
    assert (u["q4"], u["dq1"], u["tau3"], u["px"], u["vy"]) == ("rad", "rad/s", "N m", "m", "m/s")


def test_signal_units_of_a_urdf_plant_and_its_task():
    """A URDF robot: q_<joint> rad, dq_<joint> rad/s, tau_<joint> N m, <frame>_x m ... and
    the task outputs that equal them; every name of the bundled 7-DOF arm spec has a unit."""
    from pathlib import Path
    spec = Path(__file__).resolve().parent.parent / "problems" / "arm7_reach.yaml"
    prob = hocp.load_study(spec).problems[0]
    u = signal_units(prob.plant, prob.task)
    assert [k for k, v in u.items() if v == "spec units"] == []
    assert (u["q_j7"], u["dq_j1"], u["tau_j4"], u["ee_z"], u["pz"], u["vx"]) == ("rad", "rad/s", "N m", "m", "m", "m/s")
    with pytest.raises(hocp.plants.modelfile.ModelFileError, match="not states, controls or signals"):
        type(prob.plant)(prob.plant.sym, prob.plant.a_expr, prob.plant.B_expr, x_lb=prob.plant.x_lb,
                         x_ub=prob.plant.x_ub, source="x.urdf", joints=(), units={"q_nope": "rad"})
