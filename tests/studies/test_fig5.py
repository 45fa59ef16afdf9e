"""Figure 5 / Section 5.1 (eq. 57-59): adapting the high-level dynamics of the 2-link arm.

The paper-size study (8 reaches x 500 steps, optimum included) runs once through the CLI;
its numbers are checked against independent references written here: the 2-link dynamics
and kinematics by hand (uniform cylinders, docs/plants.md, planar_manipulator), eq. 57 summed by hand, the
closed-form optimum of the discrete point mass (eq. 51, 59), and an exact fit at rest.
"""
import json
import math
from pathlib import Path

import numpy as np
import pytest

import hocp
from hocp.cli import main
from hocp.highlevel.fitting import fit_highlevel
from hocp.optimal import OptimalControl
from hocp.plants.manipulator import HUMAN_JOINT_RANGES, joint_range_bounds, joint_range_violation, two_link_ik
from hocp.studies import STUDIES, fig5

ROOT = Path(__file__).resolve().parents[2]
SPEC = ROOT / "problems" / "fig5_adaptation.yaml"
W, DT, N, GRAV = 1e-4, 0.001, 500, 9.81
L, M = 0.5, 0.5                                     # link length and mass (1 m, 1 kg, 2 links)
IC = M * (3 * 0.05**2 + L**2) / 12                  # centroidal inertia, radius 0.05 m


def fk(q):
    q = np.atleast_2d(q)
    return L * np.column_stack([np.cos(q[:, 0]) + np.cos(q[:, 0] + q[:, 1]),
                                np.sin(q[:, 0]) + np.sin(q[:, 0] + q[:, 1])])


def jacobian(q):
    s1, s12, c1, c12 = math.sin(q[0]), math.sin(q[0] + q[1]), math.cos(q[0]), math.cos(q[0] + q[1])
    return L * np.array([[-s1 - s12, -s12], [c1 + c12, c12]])


def mass_matrix(q):
    lc, c2 = L / 2, math.cos(q[1])
    m22 = IC + M * lc**2
    m12 = m22 + M * L * lc * c2
    m11 = 2 * IC + M * lc**2 + M * (L**2 + lc**2 + 2 * L * lc * c2)
    return np.array([[m11, m12], [m12, m22]])


def gravity_torque(q, g=GRAV):
    q = np.atleast_2d(q)
    c1, c12 = np.cos(q[:, 0]), np.cos(q[:, 0] + q[:, 1])
    return np.column_stack([M * g * (L / 2) * c1 + M * g * (L * c1 + L / 2 * c12), M * g * (L / 2) * c12])


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """The paper-size study, exactly as `hocp run problems/fig5_adaptation.yaml` runs it."""
    out = tmp_path_factory.mktemp("fig5") / "out"
    assert main(["run", str(SPEC), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    return summary, dict(np.load(out / "trajectories.npz")), out


def test_hand_model_matches_the_plant():
    """The hand-written M(q) (docs/plants.md: M_11(0) = 0.333958) and g(q) equal the library's."""
    assert mass_matrix([0.0, 0.0])[0, 0] == pytest.approx(0.333958, abs=1e-6)
    fns = hocp.plants.manipulator_functions(2, gravity=GRAV)
    rng = np.random.default_rng(0)
    for q in rng.uniform(-np.pi, np.pi, (5, 2)):
        d = fns.batch(q[None], np.zeros((1, 2)))
        np.testing.assert_allclose(d["M"][0], mass_matrix(q), rtol=1e-12)
        np.testing.assert_allclose(d["bias"][0], gravity_torque(q)[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(d["J"][0], jacobian(q), rtol=1e-12, atol=1e-14)


def test_joint_ranges_and_inverse_kinematics():
    """AAOS ranges (Norkin & White, Table A.1): shoulder flexion 180, extension 60 deg from
    hanging (q1 = -90 deg), elbow 0..150 deg; the bounds cover q only; IK inverts fk."""
    assert np.degrees(HUMAN_JOINT_RANGES["q1"]) == pytest.approx([-150.0, 90.0])
    assert np.degrees(HUMAN_JOINT_RANGES["q2"]) == pytest.approx([0.0, 150.0])
    lb, ub = joint_range_bounds(2)
    assert np.all(np.isinf(lb[2:])) and np.all(np.isinf(ub[2:]))
    rng = np.random.default_rng(3)
    for q in rng.uniform([-2.5, 0.1], [1.5, 2.6], (20, 2)):
        np.testing.assert_allclose(two_link_ik(fk(q)[0]), q, atol=1e-10)
    assert joint_range_violation(np.array([[0.0, 2.0], [0.5, 3.0]]), lb, ub) == pytest.approx(3.0 - ub[1])
    assert joint_range_violation(np.array([[0.0, 2.0]]), lb, ub) == 0.0
    with pytest.raises(hocp.DimensionError):
        two_link_ik([1.2, 0.0])
    with pytest.raises(hocp.DimensionError):
        joint_range_bounds(2, {"q3": (0.0, 1.0)})


def test_cli_writes_outputs(full):
    summary, z, out = full
    s = summary["study"]
    assert summary["study_type"] == "fig5_adaptation" and summary["failed"] is False
    for key in ("r2_accel", "r2_accel_per_output", "r2_cost", "cost_trivial", "cost_adapted", "cost_optimal",
                "cost_reduction", "gap_trivial", "gap_adapted", "path_curvature", "per_target", "seconds",
                "fit", "gravity_cost", "hold_cost", "iteration_costs"):
        assert key in s, key
    assert s["samples"] == 4000 and set(s["path_curvature"]) == {"trivial", "adapted", "optimal"}
    assert len(s["per_target"]["cost_adapted"]) == 8
    for k in ("trivial", "adapted", "optimal"):
        assert z[f"{k}/x"].shape == (8, N + 1, 4) and z[f"{k}/u"].shape == (8, N, 2)
        assert z[f"{k}/hand"].shape == (8, N + 1, 2)
    assert z["targets"].shape == (8, 2)
    assert (out / "fig5.png").stat().st_size > 30_000 and (out / "fig5.pdf").read_bytes()[:5] == b"%PDF-"
    assert s["seconds"] < 90


def test_total_cost_is_eq57_by_hand(full):
    """hocp's cost (terminal (p - p*)^2, R = 2 w) of every stored trajectory equals eq. 57,
    ||p(T) - p*||^2 + w Delta sum ||tau||^2, from the hand-written kinematics."""
    summary, z, _ = full
    s, pt = summary["study"], summary["study"]["per_target"]
    start = fk(np.array(s["start_posture"]))[0]
    np.testing.assert_allclose(s["start_hand"], start, atol=1e-14)
    ang = np.radians(pt["direction_deg"])
    targets = start + 0.3 * np.column_stack([np.cos(ang), np.sin(ang)])
    np.testing.assert_allclose(z["targets"], targets, atol=1e-14)
    for k in ("trivial", "adapted", "optimal"):
        x, u = z[f"{k}/x"], z[f"{k}/u"]
        np.testing.assert_allclose(z[f"{k}/hand"], fk(x.reshape(-1, 4)[:, :2]).reshape(8, N + 1, 2), atol=1e-13)
        J = np.sum((fk(x[:, -1, :2]) - targets) ** 2, axis=1) + W * DT * np.sum(u**2, axis=(1, 2))
        np.testing.assert_allclose(pt[f"cost_{k}"], J, rtol=1e-10)
        assert s[f"cost_{k}"] == pytest.approx(J.mean(), rel=1e-10)
    assert s["cost_reduction"] == pytest.approx(1 - s["cost_adapted"] / s["cost_trivial"], rel=1e-12)
    assert s["gap_adapted"] == pytest.approx(s["cost_adapted"] / s["cost_optimal"] - 1, rel=1e-12)


def test_trivial_cost_model_is_w_dt(full):
    """Eq. 59 with R = w Delta I on the point mass (eq. 51): hocp's R_v = 2 w I. The discrete
    problem min |p_N - p*|^2 + rho sum |v_k|^2, p_N = p_0 + dt^2 sum_k (N-1-k) v_k, has the
    closed form v_k = c_k (p* - p_0) / (rho + sum c^2), c_k = dt^2 (N-1-k), rho = w dt; the
    reduced LQ's first command equals it, and the trivial reaches end where it predicts."""
    o = dict(STUDIES["fig5_adaptation"].defaults)
    setup = fig5.reaching_setup(o)
    c = DT**2 * (N - 1 - np.arange(N))
    rho = W * DT
    for pr, tg in list(zip(setup["problems"], setup["targets"]))[:3]:
        model = hocp.HighLevelModel.point_mass(setup["task"])
        ctrl = hocp.design_reduced_lq(hocp.LowLevelController(pr, model), R_v=fig5.trivial_R_v(W))
        y0 = np.array(pr.task.h(pr.x0, pr.p)).ravel()
        v0 = c[0] * (tg - setup["start"]) / (rho + c @ c)
        np.testing.assert_allclose(ctrl.policy(0, y0), v0, rtol=1e-8, atol=1e-10)
    err = np.asarray(full[0]["study"]["per_target"]["final_error_trivial"])
    np.testing.assert_allclose(err, 0.3 * rho / (rho + c @ c), rtol=0.15)   # 0.72 mm; measured 0.71-0.82


@pytest.mark.parametrize("gravity", [0.0, GRAV])
def test_fit_is_exact_at_rest(gravity):
    """At one posture with qd = 0 (no Coriolis terms) pdd = J M^-1 J^T v~ - J M^-1 g(q)
    exactly (v~ = J^-T tau), and r = w |tau|^2 = 1/2 v~^T (2 w J J^T) v~: the study's eq. 58
    fit explains all the variance and recovers G = J M^-1 J^T, R_v = 2 w J J^T and the
    gravity offset, whatever the torques."""
    o = {**STUDIES["fig5_adaptation"].defaults, "gravity": gravity, "targets": 1}
    setup = fig5.reaching_setup(o)
    pr, task = setup["problems"][0], setup["task"]
    q = np.array([0.3, 1.9])
    rng = np.random.default_rng(1)
    x = np.tile(np.r_[q, 0.0, 0.0], (300, 1))
    u = rng.normal(0.0, 2.0, (300, 2))
    base = hocp.HighLevelModel.point_mass(task)
    _, rep = fit_highlevel(pr, x, u, setup["v_tilde"], rows=["vx", "vy"], base=base)
    Jq, Mq = jacobian(q), mass_matrix(q)
    assert rep.variance_explained_pooled == pytest.approx(1.0, abs=1e-9)
    assert rep.variance_explained_cost == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(rep.G[2:], Jq @ np.linalg.solve(Mq, Jq.T), rtol=1e-8)
    np.testing.assert_allclose(rep.R_v, 2 * W * Jq @ Jq.T, rtol=1e-8)
    y = np.r_[fk(q)[0], 0.0, 0.0]
    offset = (rep.F @ y + rep.f0)[2:]
    np.testing.assert_allclose(offset, -Jq @ np.linalg.solve(Mq, gravity_torque(q, gravity)[0]),
                               atol=1e-8 * (1 + gravity))


def test_fit_and_cost_numbers(full):
    """Section 5.1: the fit explains 87% of pdd and 95% of r; adaptation cuts eq. 57 by 23%.
    Measured here (start posture (pi/4, 110 deg), ours): 84.1% (vx 85.8%, vy 82.4%), 90.8%,
    -18.6%; the paper's values are checked loosely (its start posture is not given)."""
    s = full[0]["study"]
    assert s["r2_accel"] == pytest.approx(0.8410, abs=1e-3)
    assert s["r2_accel_per_output"]["vx"] == pytest.approx(0.8576, abs=1e-3)
    assert s["r2_accel_per_output"]["vy"] == pytest.approx(0.8245, abs=1e-3)
    assert s["r2_cost"] == pytest.approx(0.9078, abs=1e-3)
    assert s["cost_reduction"] == pytest.approx(0.1858, abs=1e-3)
    assert 0.75 < s["r2_accel"] < 0.95 and 0.85 < s["r2_cost"] <= 1.0 and 0.10 < s["cost_reduction"] < 0.35
    fit = s["fit"]
    np.testing.assert_allclose(np.asarray(fit["F"])[:2], [[0, 0, 1, 0], [0, 0, 0, 1]])   # p' = pd kept
    np.testing.assert_allclose(np.asarray(fit["G"])[:2], 0.0)
    np.testing.assert_allclose(fit["R_paper"], DT * np.asarray(fit["R_v"]) / 2, rtol=1e-12)
    assert not fit["R_v_projected"] and np.linalg.eigvalsh(fit["R_v"]).min() > 0
    np.testing.assert_allclose(s["R_paper_trivial"], W * DT * np.eye(2), rtol=1e-12)


def test_paths_straight_before_curved_after(full):
    """Figure 5: straight paths before learning (the low level realises the point mass, up to
    the Euler step: < 0.5 mm off the line), curved after (> 4 mm for every target, measured
    4.3 mm at 315 deg and 10-98 mm elsewhere); the horizontal reaches bulge upward, as do the
    optimum's."""
    s = full[0]["study"]
    pt = s["per_target"]
    assert max(pt["curvature_trivial"]) < 5e-4
    assert min(pt["curvature_adapted"]) > 4e-3 and min(pt["curvature_optimal"]) > 4e-3
    for i, d in enumerate(pt["direction_deg"]):
        if d in (0.0, 180.0):
            assert pt["deviation_adapted"][i] > 0 and pt["deviation_optimal"][i] > 0
    assert s["path_curvature"]["adapted"] > 100 * s["path_curvature"]["trivial"]


def test_optimum_is_a_lower_bound(full):
    """The NLP optimum (same Euler step and cost, joint ranges as bounds) is never worse than
    either hierarchy (whose paths stay inside the ranges), and started from the trivial
    rollout alone it reaches the same cost."""
    summary, z, _ = full
    s, pt = summary["study"], summary["study"]["per_target"]
    assert s["optimal_status"] == ["optimal"] * 8
    opt = np.asarray(pt["cost_optimal"])
    assert np.all(opt <= np.minimum(pt["cost_trivial"], pt["cost_adapted"]) * (1 + 1e-9))
    assert s["gap_trivial"] > s["gap_adapted"] > 0
    assert s["gap_trivial"] == pytest.approx(0.5705, abs=1e-3)         # docs/reproduction.md, section 4
    assert s["gap_adapted"] == pytest.approx(0.2788, abs=1e-3)
    assert s["joint_range_violation"] == {"trivial": 0.0, "adapted": 0.0, "optimal": 0.0}
    lb, ub = joint_range_bounds(2)
    for k in ("trivial", "adapted", "optimal"):
        q = z[f"{k}/x"][..., :2]
        assert np.all(q >= lb[:2] - 1e-9) and np.all(q <= ub[:2] + 1e-9)
    pr = fig5.reaching_setup(dict(STUDIES["fig5_adaptation"].defaults))["problems"][0]
    res = OptimalControl(pr, x_lb=lb, x_ub=ub).solve(init=(z["trivial/x"][0], z["trivial/u"][0]))
    assert res.status == "optimal" and res.cost.total == pytest.approx(opt[0], rel=1e-6)


def test_multi_start_record(full):
    """The optimum is the best of the zero start, both hierarchies and 4 seeded random starts;
    within the joint ranges all 56 solves agree (measured: no start above the best by 1e-3)."""
    st = full[0]["study"]["optimum_starts"]
    assert st["names"] == ["zero", "trivial", "adapted", "random0", "random1", "random2", "random3"]
    assert st["solves"] == 56 and st["failed_solves"] == 0
    assert st["targets_disagreeing"] == 0 and st["solves_above_best"] == 0
    best = np.min(np.array([st["cost"][k] for k in st["names"]]), axis=0)
    np.testing.assert_allclose(best, full[0]["study"]["per_target"]["cost_optimal"], rtol=1e-12)


def test_without_joint_limits_the_zero_start_is_a_local_optimum():
    """Issue 11: without joint ranges the 180 deg reach has a cheaper optimum than the one the
    zero start finds, a swing that flexes the elbow far past its range (measured -25%, elbow
    leaving [0, 150] deg); with the ranges every start ends at the same cost."""
    o = {**STUDIES["fig5_adaptation"].defaults, "joint_limits": False}
    pr = fig5.reaching_setup(o)["problems"][4]
    free = OptimalControl(pr)
    zero = free.solve()
    rand = [free.solve(init=v) for v in fig5.random_starts(o, pr, 4).values()]
    best = min((r for r in rand if r.success), key=lambda r: r.cost.total)
    assert best.cost.total < 0.9 * zero.cost.total
    lb, ub = joint_range_bounds(2)
    assert joint_range_violation(best.x[:, :2], lb, ub) > 0.5
    lim = {**o, "joint_limits": True}
    bounded = OptimalControl(pr, x_lb=lb, x_ub=ub)
    costs = [bounded.solve(init=v).cost.total for v in [None, *fig5.random_starts(lim, pr, 4).values()]]
    np.testing.assert_allclose(costs, costs[0], rtol=1e-3)


def test_gravity_explains_most_of_the_reduction(full):
    """'Largely due to the adapted controller's ability to take advantage of gravity': the
    cost w dt sum |g(q_k)|^2 of the gravity torques along the paths (by hand) falls by more
    than half of the total reduction (measured: 78%); holding the start posture costs
    ~87% of the trivial total."""
    summary, z, _ = full
    s = summary["study"]
    gc = {k: np.mean([W * DT * np.sum(gravity_torque(x[:-1, :2]) ** 2) for x in z[f"{k}/x"]])
          for k in ("trivial", "adapted", "optimal")}
    for k, v in gc.items():
        assert s["gravity_cost"][k] == pytest.approx(v, rel=1e-10)
    hold = W * DT * N * np.sum(gravity_torque(np.array(s["start_posture"])) ** 2)
    assert s["hold_cost"] == pytest.approx(hold, rel=1e-10)
    assert 0.8 < hold / s["cost_trivial"] < 0.95
    share = (gc["trivial"] - gc["adapted"]) / (s["cost_trivial"] - s["cost_adapted"])
    assert share > 0.5


def test_iterated_design_section_34(full):
    """iterations = 2: the first round reproduces the one-fit study exactly; the second fit,
    on the adapted controller's data, explains more of pdd (measured 95.4%) and lowers the
    cost further (measured -29.1% from trivial)."""
    s = full[0]["study"]
    o = {**STUDIES["fig5_adaptation"].defaults, "iterations": 2, "compute_optimum": False}
    it = fig5.run(o).study
    np.testing.assert_allclose(it["iteration_costs"][:2], [s["cost_trivial"], s["cost_adapted"]], rtol=1e-10)
    assert it["r2_accel_by_iteration"][0] == pytest.approx(s["r2_accel"], rel=1e-10)
    assert it["r2_accel_by_iteration"][1] == pytest.approx(0.9539, abs=1e-3)
    assert it["cost_reduction"] == pytest.approx(0.2908, abs=1e-3)
    assert it["cost_optimal"] is None and it["gap_adapted"] is None


@pytest.mark.parametrize("line, key", [("targets: 0", "study.targets"), ("iterations: 0", "study.iterations"),
                                       ("start_posture: [0.0, 1.0]", "study.start_posture"),
                                       ("start_posture: [0.0, 2.6]", "study.start_posture"),
                                       ("start_posture: [0.7853981633974483, 2.0943951023931953]",
                                        "study.start_posture"),      # the 270 deg target needs 154 deg
                                       ("optimum_random_starts: -1", "study.optimum_random_starts"),
                                       ("w: -1.0", "study.w"), ("colour: red", "study.colour")])
def test_spec_errors_have_key_paths(tmp_path, capsys, line, key):
    spec = tmp_path / "s.yaml"
    spec.write_text(f"study:\n  type: fig5_adaptation\n  {line}\n")
    assert main(["validate", str(spec)]) == 2 and key in capsys.readouterr().err
