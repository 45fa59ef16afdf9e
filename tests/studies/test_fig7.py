"""Figure 7 / Section 5.3: optimal vs hierarchical control of the telescopic arm.

Independent references: scipy's DARE on the controllable block (the full 9-state DARE has
no stabilising solution: 'one' and 'p_star' are uncontrollable with eigenvalue 1), the
predictive B~ from scipy's expm, closed-form weighted pseudo-inverse and scalar DARE, the
plant's own CasADi Euler step, and the library's LowLevelController in implicit form.
"""
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are

from hocp.cli import main
from hocp.studies import STUDIES
from hocp.studies import fig7

ROOT = Path(__file__).resolve().parents[2]
DT, R = 0.01, 1e-5
C = slice(0, 7)                       # q1, q2, dq1, dq2, a1, a2, a3
Z = slice(7, 9)                       # one, p_star: uncontrollable, eigenvalue 1


@pytest.fixture(scope="module")
def lin():
    return fig7.telescopic_linear(DT)


@pytest.fixture(scope="module")
def opt(lin):
    return fig7._optimal(DT, R, 1e-12, lin)


@pytest.fixture(scope="module")
def study():
    o = dict(STUDIES["fig7_synergies"].defaults)
    o.update(rollouts=20, dt_sweep=[])
    return fig7.run(o)


def test_linear_model_is_the_plant(lin):
    """Ad x + Bd u equals the plant's own Euler step (hocp.model.discretize) for random x, u."""
    from hocp.model import discretize
    pl = lin["plant"]
    F = discretize(pl, DT, "euler")
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, u = rng.standard_normal(9), rng.standard_normal(3)
        ref = np.array(F(x, u, pl.sym.param_vector()), float).ravel()
        np.testing.assert_allclose(lin["Ad"] @ x + lin["Bd"] @ u, ref, rtol=1e-13, atol=1e-13)
    # passive rest: q1 = q2 = 0.2 (springs balance with one = 1), hand at 0.4
    np.testing.assert_allclose(lin["x_rest"][:7], [0.2, 0.2, 0, 0, 0, 0, 0], atol=1e-14)


def test_riccati_gain_solves_the_dare(lin, opt):
    """The converged recursion satisfies the DARE on the controllable block (residual to
    1e-8 relative) and reproduces scipy's DARE gain there; the columns on (one, p*) match the
    stationary solution P12 = (I - Acl^T)^-1 (Q12 + Acl^T P11 A12) derived in the module notes."""
    A, B, H = lin["Ad"], lin["Bd"], lin["H"]
    Q, Rm = np.outer(H, H), R * np.eye(3)
    A11, A12, B1 = A[C, C], A[C, Z], B[C]
    P11 = opt["P"][C, C]
    S = Rm + B1.T @ P11 @ B1
    resid = Q[C, C] + A11.T @ P11 @ A11 - A11.T @ P11 @ B1 @ np.linalg.solve(S, B1.T @ P11 @ A11) - P11
    assert np.abs(resid).max() <= 1e-8 * np.abs(P11).max()
    P_ref = solve_discrete_are(A11, B1, Q[C, C], Rm)
    np.testing.assert_allclose(P11, P_ref, rtol=1e-8, atol=1e-10 * np.abs(P_ref).max())
    L1 = -np.linalg.solve(Rm + B1.T @ P_ref @ B1, B1.T @ P_ref @ A11)
    Acl = A11 + B1 @ L1
    P12 = np.linalg.solve(np.eye(7) - Acl.T, Q[C, Z] + Acl.T @ P_ref @ A12)
    L2 = -np.linalg.solve(Rm + B1.T @ P_ref @ B1, B1.T @ (P_ref @ A12 + P12))
    L_ref = np.hstack([L1, L2])
    np.testing.assert_allclose(opt["L"], L_ref, rtol=0, atol=1e-8 * np.abs(L_ref).max())
    assert opt["change"] <= 1e-12


def test_optimal_gain_is_rank_two_with_a_force_free_null_direction(lin, opt):
    """Section 5.3 reports (447.6, 1.9, 0): essentially rank one, third exactly zero. The
    null direction u ~ (1, 1, -1) drives activations with F1 - F2 = a1 - a2 = 0 on E and
    F2 + F3 = a2 + a3 = 0 on H: no net force on either mass, so it costs and achieves nothing."""
    s = np.linalg.svd(opt["L"], compute_uv=False)
    assert s[2] <= 1e-8 * s[0]
    assert s[1] < 0.01 * s[0]                         # paper's ratio 1.9 / 447.6 = 0.004; ours 0.0077
    w = np.array([1.0, 1.0, -1.0]) / np.sqrt(3.0)
    A = lin["A"]
    # analytic: activations along w reach neither acceleration row, at any power of A
    v = lin["B"] @ w
    for _ in range(6):
        np.testing.assert_allclose(v[:4], 0.0, atol=1e-12)
        v = A @ v
    assert np.abs(w @ opt["L"]).max() <= 1e-8 * s[0]
    syn = fig7._signed_synergies(opt["L"], lin["H"])
    np.testing.assert_allclose(syn["null"], w, atol=1e-8)
    # measured (docstring of the study): Euler dt = 0.01 gives (489.32, 3.791, ~0)
    np.testing.assert_allclose(s[:2], [489.32, 3.791], rtol=2e-4)


def test_predictive_lowlevel_gain(lin):
    """H B = 0 (third order), H B~ from scipy's expm; K solves H B~ K = 1 (eq. 11) and is the
    R-weighted minimum-norm solution; the library's implicit low level returns the same u."""
    A, B, H = lin["A"], lin["B"], lin["H"]
    np.testing.assert_allclose(lin["HB"], 0.0, atol=1e-15)
    E = expm(np.block([[DT * A, np.eye(9)], [np.zeros((9, 18))]]))
    HBt = H @ E[:9, 9:] @ B                           # phi_1(dt A) = T(dt A), eq. 25
    np.testing.assert_allclose(lin["HB_tilde"].ravel(), HBt, rtol=1e-10)
    K = fig7.lowlevel_gain(lin, R)
    np.testing.assert_allclose(HBt @ K, 1.0, rtol=1e-12)
    np.testing.assert_allclose(K, HBt / (HBt @ HBt), rtol=1e-10)   # R^-1 X^T (X R^-1 X^T)^-1, R ~ I
    null = np.linalg.svd(HBt[None, :])[2][1:]
    rng = np.random.default_rng(1)
    for _ in range(5):
        other = K + null.T @ rng.standard_normal(2)
        assert other @ other > K @ K
    import hocp
    from hocp.highlevel import HighLevelModel
    from hocp.lowlevel import LowLevelController
    task = lin["task"]
    cost = hocp.Cost(task.plant.sym, task=task, q_y=task.y[0] ** 2, R=R)
    prob = hocp.Problem(task.plant, task, cost, dt=DT, steps=10, x0=lin["x_rest"])
    ll = LowLevelController(prob, HighLevelModel.implicit_model(task), form="explicit", predictive="always")
    np.testing.assert_allclose(ll.step([1.0], lin["x_rest"]).u, K, rtol=1e-9)


def test_scalar_lq_gain_matches_the_closed_form():
    """y+ = y + dt v, cost dt (y^2 + r v^2): p^2 b^2 - q b^2 p - q r = 0, g = -p b / (r + p b^2)."""
    for r_v in (0.1, 36.8, 1000.0):
        b, q, r = DT, DT, DT * r_v
        p = (q * b**2 + np.sqrt(q**2 * b**4 + 4 * b**2 * q * r)) / (2 * b**2)
        assert fig7.scalar_lq_gain(DT, r_v) == pytest.approx(-p * b / (r + p * b**2), rel=1e-10)


def test_synergies_match(study):
    """Section 5.3: 'the similarity in both cases is striking'. Measured at dt = 0.01:
    cos_H = 0.99815, cos_K = 0.97618 (K from eq. 11 puts ~2% of its weight on u1, K° 19%);
    the thresholds leave a margin of a quarter of the measured gap to 1."""
    s = study.study
    assert s["cos_H"] > 0.998 and s["cos_K"] > 0.97
    assert s["sign_consistent"]
    assert s["constraint_residual"] < 1e-12
    assert len(s["singular_values"]) == 3
    # the hierarchical rank-one gain has the same scale as the optimal leading singular value
    assert 0.8 < s["L_singular_value"] / s["singular_values"][0] < 1.25
    L = np.asarray(s["L"])
    np.testing.assert_allclose(L, s["g"] * np.outer(s["K"], s["H"]), rtol=1e-14)


def test_closed_loops_are_stable_and_track(study):
    """Both loops are (mean-square) stable on the controllable states; the hand tracks the
    target (RMS error < 10% of its excursion) while the elbow varies more than the hand."""
    s = study.study
    for k in ("optimal", "hierarchical"):
        assert s["spectral_radius"][k] < 1.0 and s["ms_spectral_radius"][k] < 1.0
        assert s["hand_rms_error"][k] < 0.1 * s["target"]["excursion"]
        assert s["elbow_std"][k] > s["hand_std"][k]
        assert s["elbow_std_exact"][k] > s["hand_std_exact"][k]
    assert s["g_critical"] < s["g"] < 0


def test_optimal_law_wins_on_the_model_it_was_designed_for(lin, opt):
    """L° is the certainty-equivalent LQG law for a Brownian target without multiplicative
    noise; there it beats the hierarchical law clearly (measured: 0.0067 vs 0.017 over 16
    targets). On smoothed targets under 100% noise the order depends on the realisation."""
    rng = np.random.default_rng(5)
    targets = np.array([fig7.make_target(rng, 500, DT, 0.4, 0.1, 0.0) for _ in range(16)])
    x0 = lin["x_rest"].copy()
    x0[8] = 0.4
    K = fig7.lowlevel_gain(lin, R)
    L = fig7.scalar_lq_gain(DT, K @ (R * K)) * np.outer(K, lin["H"])
    J_opt = fig7.expected_moments(lin, opt["L"], x0, targets, 0.0, R)["cost"].mean()
    J_hier = fig7.expected_moments(lin, L, x0, targets, 0.0, R)["cost"].mean()
    assert J_opt < 0.7 * J_hier


def test_moments_match_monte_carlo(lin, opt):
    """Exact moment recursion vs rollouts: identical means without noise; with 100% noise the
    across-rollout variances of hand and elbow agree within sampling error (400 rollouts)."""
    rng = np.random.default_rng(3)
    steps = 300
    target = fig7.make_target(rng, steps, DT, 0.4, 0.1, 0.1)
    x0 = lin["x_rest"].copy()
    x0[8] = target[0]
    L = opt["L"]
    ex0 = fig7.expected_moments(lin, L, x0, target, 0.0, R)
    sim0 = fig7.simulate_rollouts(lin, L, x0, target, np.zeros((steps, 1, 3)), 0.0, R)
    np.testing.assert_allclose(sim0["x"][0], ex0["mean"], atol=1e-12)
    assert sim0["cost"][0] == pytest.approx(ex0["cost"], rel=1e-10)
    ex = fig7.expected_moments(lin, L, x0, target, 1.0, R)
    sim = fig7.simulate_rollouts(lin, L, x0, target, rng.standard_normal((steps, 400, 3)), 1.0, R)
    X = sim["x"]
    for var, sig in ((ex["var_hand"], X[:, :, 0] + X[:, :, 1]), (ex["var_elbow"], X[:, :, 0])):
        assert np.mean(sig.var(axis=0, ddof=1)) == pytest.approx(np.mean(var), rel=0.1)
    assert sim["cost"].mean() == pytest.approx(ex["cost"], rel=0.05)
    np.testing.assert_allclose(X.mean(axis=0)[:, :2], ex["mean"][:, :2], atol=5 * np.sqrt(ex["var_elbow"].max() / 400))


def test_min_cost_gain_is_no_worse_than_scalar_lq(lin):
    rng = np.random.default_rng(4)
    targets = np.array([fig7.make_target(rng, 200, DT, 0.4, 0.1, 0.1) for _ in range(4)])
    x0 = lin["x_rest"].copy()
    x0[8] = 0.4
    K = fig7.lowlevel_gain(lin, R)
    g_lq = fig7.scalar_lq_gain(DT, K @ (R * K))
    g, J, g_crit = fig7.min_cost_gain(lin, K, x0, targets, 1.0, R)
    assert g_crit < g < 0 and g_crit < g_lq
    J_lq = fig7.expected_moments(lin, g_lq * np.outer(K, lin["H"]), x0, targets, 1.0, R)["cost"].mean()
    assert J <= J_lq * (1 + 1e-9)
    assert fig7.ms_spectral_radius(lin, g_crit * 1.01 * np.outer(K, lin["H"]), 1.0) > 1.0


def test_cli_run_writes_outputs(tmp_path, capsys):
    out = tmp_path / "f7"
    code = main(["run", str(ROOT / "problems" / "fig7_synergies.yaml"), "--out", str(out), "--quiet",
                 "--set", "study.rollouts=6", "--set", "study.cost_targets=4"])
    assert code == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())["study"]
    for key in ("singular_values", "cos_H", "cos_K", "g", "K", "H_opt", "K_opt", "hand_rms_error",
                "elbow_std", "hand_std", "dt"):
        assert key in s
    assert set(s["hand_rms_error"]) == {"optimal", "hierarchical"}
    assert (out / "fig7.png").stat().st_size > 10_000
    z = np.load(out / "trajectories.npz")
    assert z["optimal/x"].shape == (6, 501, 9) and z["target"].shape == (501,)


@pytest.mark.parametrize("line, key", [("dt: 0.1", "study.dt"), ("gain_method: pid", "study.gain_method"),
                                       ("rollouts: 0", "study.rollouts"), ("R: -1.0", "study.R"),
                                       ("noise: 1.0", "study.noise")])
def test_spec_errors_have_key_paths(tmp_path, capsys, line, key):
    spec = tmp_path / "s.yaml"
    spec.write_text(f"study:\n  type: fig7_synergies\n  {line}\n")
    assert main(["validate", str(spec)]) == 2 and key in capsys.readouterr().err
