"""Figure 6 / Section 5.2: hierarchical (y = p, y = [p; pd]) vs optimal reaching with the
six-muscle arm. A reduced study (2 targets, dt = 0.02 s, 8 rollouts; ~10 s) is checked
against independent references: eq. 60 evaluated by hand from the hand path (numpy forward
kinematics, PCSA of docs/plants.md, human_arm), the predictive B~ from scipy's expm, the rest
condition from the plant's own dynamics. The full-size claims are in the slow test."""
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

import hocp
from hocp.cli import main
from hocp.studies import STUDIES, fig6

ROOT = Path(__file__).resolve().parents[2]
PCSA = np.array([22.0, 12.0, 18.0, 14.0, 5.0, 10.0])     # cm^2, docs/plants.md, human_arm
L1, L2 = 0.30, 0.33                                       # m, docs/plants.md, human_arm
SMALL = {"n_targets": 2, "dt": 0.02, "rollouts": 8, "noise_aware": False}   # the reference under noise: test_full_size_study, tests/optimal/test_yardstick.py


def _options(**kw):
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    o.update(kw)
    return o


@pytest.fixture(scope="module")
def small():
    out = fig6.run(_options(**SMALL))
    return out.study, out.arrays, out


def _hand(q):
    """Forward kinematics of the two-link arm, shoulder at the origin (numpy, not the plant)."""
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    return np.stack([L1 * np.cos(q1) + L2 * np.cos(q12), L1 * np.sin(q1) + L2 * np.sin(q12)], axis=-1)


def _hand_jacobian(q):
    q1, q12 = q[0], q[0] + q[1]
    return np.array([[-L1 * np.sin(q1) - L2 * np.sin(q12), -L2 * np.sin(q12)],
                     [L1 * np.cos(q1) + L2 * np.cos(q12), L2 * np.cos(q12)]])


def test_cost_is_eq60_computed_by_hand(small):
    """Section 5.2, eq. 60: sum over steps of s(t) ||p - p*||^2 + u^T R u, R = r diag(PCSA),
    s = 1 for t > 0.4 s, times dt (hocp's convention), including the state at t = T."""
    s, a, _ = small
    t, dt, r = a["t"], s["dt"], s["r"]
    w = (t > 0.4 + 1e-9).astype(float)
    assert w.sum() == round(0.1 / dt)              # the last 0.1 s, t = T included
    for c in fig6.CONTROLLERS:
        for i, target in enumerate(a["targets"]):
            p = _hand(a[f"{c}/x"][i][:, :2])
            np.testing.assert_allclose(p, a[f"{c}/hand"][i], atol=1e-12)
            u = a[f"{c}/u"][i]
            J = dt * (np.sum(w * np.sum((p - target) ** 2, axis=1)) + np.sum(u**2 @ (r * PCSA)))
            np.testing.assert_allclose(s["cost_per_target"][c][i], J, rtol=1e-10)
            np.testing.assert_allclose(fig6.eq60_cost(t, p, u, target, r, PCSA, dt, 0.4), J, rtol=1e-12)
    np.testing.assert_allclose(s["R_hocp"], 2 * s["r"] * PCSA, rtol=1e-15)


def test_targets_on_a_15cm_circle_and_start_at_rest(small):
    """Targets 15 cm around the start hand position; x0 = [pi/4, pi/2, 0, 0, a0] is an
    equilibrium with u = a0 > 0 (x' = a(x0) + B a0 = 0 on the plant itself)."""
    s, a, _ = small
    x0 = np.asarray(s["x0"])
    np.testing.assert_allclose(x0[:4], [np.pi / 4, np.pi / 2, 0, 0], atol=1e-15)
    np.testing.assert_allclose(s["start_hand"], _hand(x0[:2]), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(a["targets"] - _hand(x0[:2]), axis=1), 0.15, atol=1e-12)
    a0 = x0[4:]
    assert a0.min() > 1e-3
    pl = fig6.reaching_setup(_options(**SMALL))["plant"]
    xdot = np.array(pl.f(x0, a0, pl.sym.param_vector()), float).ravel()
    assert np.abs(xdot).max() < 1e-9


def _predictive_X(pl, task, x, dt):
    """H B~ with B~ = phi_1(dt A) B from scipy's expm of [[dt A, I], [0, 0]] (eq. 25-27)."""
    d = hocp.Derivation(task, dt, x_ref=x).at(x)
    n = 10
    E = expm(np.block([[dt * d["A"], np.eye(n)], [np.zeros((n, 2 * n))]]))
    Bt = E[:n, n:] @ np.array(pl.B(x, pl.sym.param_vector()), float)
    np.testing.assert_allclose(Bt, d["B_tilde"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d["H"][:2, :2], _hand_jacobian(x[:2]), atol=1e-12)
    return d["H"] @ Bt


def test_HB_tilde_structure_rank_two_and_zero_at_rest():
    """The two facts behind the study's choices: (1) at a = 0, dA/da = 0 so H B~ = 0 for the
    hand task; (2) with one activation time constant H B~ = L(x) D(x), D the 2x6 map
    dqdd/da: for y = [p; pd] it has rank 2 < 4 and the same row space as for y = p, so both
    hierarchies realise the same controls u = argmin u^T R u s.t. D u = w."""
    setup = fig6.reaching_setup(_options(**SMALL))
    pl, tasks, dt = setup["plant"], setup["tasks"], 0.01
    x_rest0 = np.concatenate([setup["x0"][:4], np.zeros(6)])
    Xp = _predictive_X(pl, tasks["y_p"], x_rest0, dt)
    assert np.abs(Xp).max() < 1e-12
    rng = np.random.default_rng(0)
    for x in [setup["x0"]] + [setup["x0"] + np.concatenate([0.2 * rng.standard_normal(4), rng.uniform(0, 0.3, 6)])
                              for _ in range(3)]:
        Xp = _predictive_X(pl, tasks["y_p"], x, dt)
        Xpd = _predictive_X(pl, tasks["y_p_pd"], x, dt)
        np.testing.assert_allclose(Xpd[:2], Xp, rtol=1e-10, atol=1e-15)
        s = np.linalg.svd(Xpd, compute_uv=False)
        assert s[2] < 1e-12 * s[0] and s[1] > 1e-3 * s[0]
        s_both = np.linalg.svd(np.vstack([Xp / s[0], Xpd / s[0]]), compute_uv=False)
        assert s_both[2] < 1e-10
        # the p rows are about dt/3 times the pd rows seen through J (Taylor terms of phi_1)
        ratio = np.linalg.norm(Xp) / np.linalg.norm(Xpd[2:])
        assert 0.5 * dt / 3 < ratio < 2 * dt / 3, ratio


def test_optimum_is_never_worse_and_bounds_hold(small):
    """The optimum (best NLP over its starts) is at least as good as either hierarchy on the
    deterministic cost of every target; every commanded and applied control lies in [0, 1]."""
    s, a, _ = small
    for c in fig6.HIERARCHIES:
        assert all(ho >= oo * (1 - 1e-9) for ho, oo in zip(s["cost_per_target"][c], s["cost_per_target"]["optimal"]))
        assert s["gap"][c] >= 0
    for c in fig6.CONTROLLERS:
        lo, hi = s["u_range"][c]
        assert lo >= 0.0 and hi <= 1.0
        assert a[f"{c}/u"].min() >= 0 and a[f"{c}/u"].max() <= 1
    assert s["final_error"]["optimal"] < 0.01
    assert set(s["optimal_nlp"]["best_statuses"]) <= {"optimal", "inaccurate"}


def test_noisy_gap_of_y_p_pd_is_smaller(small):
    """Section 5.2: y = [p; pd] is much closer to optimal than y = p. In hocp this holds under
    100% noise (the y = p high level feeds back position only: K_y = K_x H^+), not reliably
    deterministically (see the next test)."""
    s, _, _ = small
    assert s["gap_noisy"]["y_p_pd"] < s["gap_noisy"]["y_p"]
    assert s["final_error_noisy"]["y_p_pd"] < s["final_error_noisy"]["y_p"]


def test_hierarchies_are_near_optimal_and_the_family_reaches_the_optimum(small):
    """The independent designs (continuation on the control weight and the recruitment
    potential, hocp.highlevel.trajopt / hocp.lowlevel) end within 10% of the optimum on the
    reduced study, and re-optimised from the v that reproduces the optimum's controls within
    5%: the hierarchical family contains near-optimal controls for both task choices."""
    s, _, _ = small
    for c in fig6.HIERARCHIES:
        assert s["gap"][c] < 0.10, s["gap_per_target"]
        assert s["gap_warm"][c] < 0.05


def test_lowlevel_diagnostics(small):
    """Both hierarchies use the exact bounded QP of eq. 7; for y = [p; pd] the implied position
    rows (p' = pd) are left out, so the QP is feasible and no deterministic step falls back;
    the trajopt's rollouts are compiled (a few steps resumed stepwise at most)."""
    s, _, _ = small
    ll = s["lowlevel"]
    for c in fig6.HIERARCHIES:
        assert ll[c]["form"] == "qp" and ll[c]["steps"] == 2 * 25
        assert sum(ll[c]["deterministic_statuses"].values()) == 2 * 25
        assert not ll[c]["deterministic_fallbacks"]
        ro = ll[c]["trajopt_rollouts"]
        assert ro["stepwise"] <= 0.25 * ro["compiled"] and ro["resumed_steps"] <= 0.05 * 25 * ro["compiled"]
    t = s["timing"]
    assert len(t["optimal"]["solve_s"]) == 2 and all(v > 0 for v in t["y_p_pd"]["design_s"])


def test_activation_maps_and_figures(small):
    s, a, out = small
    assert a["optimal/u"].shape == (2, 25, 6)
    for c in fig6.HIERARCHIES:
        assert -1 <= s["activation_similarity"][c] <= 1
        assert set(s["activation_similarity_muscle"][c]) == {"SF", "SX", "EF", "EX", "BF", "BX"}
    same = fig6.activation_similarity(a["optimal/u"], a["optimal/u"])
    assert same["overall"] == pytest.approx(1.0) and same["temporal"] == pytest.approx(1.0)
    assert set(out.figures) == {"fig6", "fig6_costs", "fig6a"}


def test_cli_writes_outputs_and_rejects_bad_options(tmp_path, capsys):
    out = tmp_path / "f6"
    sets = ["study.n_targets=1", "study.dt=0.025", "study.rollouts=2", "study.warm_start_check=false",
            "study.tuning_rollouts=2", "study.noise_aware=false"]     # the outputs, not the reference
    args = ["run", str(ROOT / "problems" / "fig6_arm_reaching.yaml"), "--out", str(out), "--quiet"]
    assert main(args + [a for kv in sets for a in ("--set", kv)]) == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    st = summary["study"]
    assert summary["study_type"] == "fig6_arm_reaching" and not summary["failed"]
    for key in ("cost", "cost_noisy", "gap", "gap_noisy", "gap_noisy_per_target", "activation_similarity",
                "final_error", "lowlevel", "timing", "seconds"):
        assert key in st
    assert set(st["cost"]) == {"y_p", "y_p_pd", "optimal"} and st["steps"] == 20
    assert "cost_warm" not in st
    for f in ("fig6.png", "fig6_costs.png", "fig6a.png", "trajectories.npz"):
        assert (out / f).exists()
    spec = ROOT / "problems" / "fig6_arm_reaching.yaml"
    assert main(["validate", str(spec), "--set", "study.dt=0.03"]) == 2
    assert "study.dt" in capsys.readouterr().err
    assert main(["validate", str(spec), "--set", "study.G_p_pd=force"]) == 2
    assert "study.G_p_pd" in capsys.readouterr().err


@pytest.mark.slow
def test_full_size_study():
    """Default size (8 targets, dt = 0.01, 40 rollouts): optimum best on every target; both
    hierarchies within 5% of it deterministically (issue 10's target; measured +2.6% / +2.2%);
    y = [p; pd] closer to the optimum under noise (Section 5.2). The bundled spec's options,
    whose numbers docs/reproduction.md states."""
    o = {**hocp.load_study(ROOT / "problems" / "fig6_arm_reaching.yaml").options, "figures": False}
    assert o["noisy_design_recruitment"] == [0.1] and o["noisy_design_effort"] == 3
    s = fig6.run(o).study
    for c in fig6.HIERARCHIES:
        assert all(h >= o * (1 - 1e-9) for h, o in zip(s["cost_per_target"][c], s["cost_per_target"]["optimal"]))
        assert s["gap"][c] < 0.05
    assert s["gap_noisy"]["y_p_pd"] < s["gap_noisy"]["y_p"]
    assert s["final_error"]["optimal"] < 0.01
    # the reference's prediction against the evaluation's Monte Carlo mean and the training mean
    on = s["optimal_nlp"]
    np.testing.assert_allclose(on["prediction_error"], np.array(on["predicted_noisy_cost"])
                               / np.array(s["cost_noisy_per_target"]["optimal"]) - 1, rtol=1e-9)
    np.testing.assert_allclose(on["prediction_error_training"], np.array(on["predicted_noisy_cost"])
                               / np.array(on["training_noisy_cost"]) - 1, rtol=1e-12)
    assert all(0 < se < 0.5 for se in on["prediction_error_se"])
    # the numbers docs/reproduction.md states (its machine-readable block)
    import re
    import yaml
    doc = (ROOT / "docs" / "reproduction.md").read_text()
    ref = yaml.safe_load(re.findall(r"## Machine-readable values\s+```yaml\n(.*?)```", doc, re.S)[0])["fig6_arm_reaching"]
    for key in ("gap", "gap_noisy", "activation_similarity"):
        for c in fig6.HIERARCHIES:
            np.testing.assert_allclose(s[key][c], ref[key][c], rtol=2e-3, atol=1e-4)
    np.testing.assert_allclose(s["cost"]["optimal"], ref["cost_optimal"], rtol=1e-3)
