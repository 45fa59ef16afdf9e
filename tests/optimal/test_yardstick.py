"""The reference optimum against independent truth: the multiplicative-noise Riccati recursion
in closed form, exact second-moment propagation, Monte Carlo on the arm, and a small arm whose
zero-start NLP stops in a worse local optimum (issue: a true yardstick)."""
import casadi as ca
import numpy as np
import pytest

import hocp
from hocp.noise import ControlNoise
from hocp.optimal import NoiseAwareILQG, OptimalControl, noise_aware_reference, search_optimum
from hocp.optimal.noise import PREDICTED_GATE
from hocp.optimal.search import rest_controls

A_, B_, Q_, R_, QN_, SIG, N_, DT = 1.02, 0.5, 1.0, 0.3, 5.0, 0.6, 30, 0.1


def _scalar_problem():
    """x+ = a x + b u (discrete, unbounded u), J = sum dt (q x^2 / 2 + r u^2 / 2) + qN x^2 / 2."""
    S = hocp.symbols(states=["x"], controls=["u"], params={})
    # Euler with dt: x+ = x + dt (a' x + b' u) = A_ x + B_ u
    plant = hocp.Plant(S, a=(A_ - 1) / DT * S["x"], B=B_ / DT)
    task = hocp.Task(plant, h=S["x"])
    cost = hocp.Cost(S, q=0.5 * Q_ * S["x"] ** 2, R=R_, terminal=0.5 * QN_ * S["x"] ** 2)
    return hocp.Problem(plant, task, cost, dt=DT, steps=N_, x0=[1.0])


def _riccati():
    """Optimal gains of the LQ problem with multiplicative noise u (1 + sigma eps): the
    noise-augmented Riccati recursion (Todorov & Li 2005, eq. 5 with C = sigma b), and the
    optimal expected cost P_0 x0^2 / 2."""
    P, K = QN_, np.zeros(N_)
    q, r = DT * Q_, DT * R_
    for k in range(N_ - 1, -1, -1):
        h = r + B_ ** 2 * P * (1 + SIG ** 2)
        K[k] = A_ * B_ * P / h          # u = -K x
        P = q + A_ ** 2 * P - (A_ * B_ * P) ** 2 / h
    return K, 0.5 * P


def test_ilqg_gains_equal_the_multiplicative_noise_riccati_recursion():
    pr = _scalar_problem()
    il = NoiseAwareILQG(pr, ControlNoise.for_plant(pr.plant, SIG), tol=1e-12, max_iter=200)
    res = il.solve(np.zeros((N_, 1)))
    K, J = _riccati()
    np.testing.assert_allclose(-res.K[:, 0, 0], K, rtol=1e-8)
    # the optimal policy is linear in x: the nominal is -K times the mean trajectory
    np.testing.assert_allclose(res.u[:, 0], -K * res.x[:-1, 0], rtol=1e-7, atol=1e-12)
    assert res.expected_cost == pytest.approx(J, rel=1e-8)


def test_predicted_cost_equals_exact_second_moments_for_any_linear_policy():
    """E[J] of u = u_bar + K (x - x_bar) by exact propagation of E[x], E[x^2] under the
    multiplicative noise, against the iLQG model's policy evaluation."""
    pr = _scalar_problem()
    il = NoiseAwareILQG(pr, ControlNoise.for_plant(pr.plant, SIG))
    rng = np.random.default_rng(0)
    u_bar = rng.normal(0, 0.5, (N_, 1))
    x_bar = il.model.rollout(u_bar)
    Kg = rng.normal(-0.8, 0.3, (N_, 1, 1))
    m, s2, J = 1.0, 1.0, 0.0            # E[x], E[x^2]
    for k in range(N_):
        k0, kk = u_bar[k, 0] - Kg[k, 0, 0] * x_bar[k, 0], Kg[k, 0, 0]      # u = k0 + kk x
        Eu, Eu2 = k0 + kk * m, k0 ** 2 + 2 * k0 * kk * m + kk ** 2 * s2
        Exu = k0 * m + kk * s2
        J += DT * 0.5 * (Q_ * s2 + R_ * Eu2)
        m, s2 = A_ * m + B_ * Eu, A_ ** 2 * s2 + 2 * A_ * B_ * Exu + B_ ** 2 * (1 + SIG ** 2) * Eu2
    J += 0.5 * QN_ * s2
    assert il.expected_cost(x_bar, u_bar, Kg) == pytest.approx(J, rel=1e-10)


def test_predicted_cost_matches_monte_carlo_with_clipping():
    """A bounded double integrator under 100% clipped noise: the model's E[J] of the chosen
    policy within the Monte Carlo estimate's error band (2000 rollouts)."""
    S = hocp.symbols(states=["p", "v"], controls=["f1", "f2"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], -0.5 * S["v"]), B=ca.horzcat(ca.vertcat(0, 1), ca.vertcat(0, -0.6)),
                       u_lb=[0, 0], u_ub=[1, 1])
    task = hocp.Task(plant, h=S["p"])
    cost = hocp.Cost(S, q=10 * (S["p"] - 0.3) ** 2, R=[0.05, 0.05], terminal=(S["p"] - 0.3) ** 2 + S["v"] ** 2)
    pr = hocp.Problem(plant, task, cost, dt=0.05, steps=40, x0=[0.0, 0.0])
    nz = ControlNoise.for_plant(plant, 1.0)
    opt = OptimalControl(pr).solve()
    il = NoiseAwareILQG(pr, nz)
    res = il.solve(opt.u)
    ro = hocp.simulate(pr, il.controller(res), sigma=1.0, rollouts=2000, rng=np.random.default_rng(3))
    mc, se = ro.cost_total.mean(), ro.cost_total.std() / np.sqrt(2000)
    assert abs(res.expected_cost - mc) < max(3 * se, 0.05 * mc), (res.expected_cost, mc, se)
    # and the noise-aware policy beats the deterministic optimum's TVLQR on the same draws
    tv = hocp.simulate(pr, hocp.optimal.optimal_feedback(pr, opt), sigma=1.0, rollouts=2000,
                       rng=np.random.default_rng(3))
    assert mc < tv.cost_total.mean()


def _arm(n=3, angle=np.pi / 4, R=1e-3):
    """The planar arm reach of benchmarks/hierarchy_vs_nlp.py (y = [p; pd], terminal cost)."""
    pl = hocp.plants.make_plant("planar_manipulator", {"n": n})
    S, sig = pl.sym, pl.signals
    task = hocp.Task(pl, ca.vertcat(sig["hand_x"], sig["hand_y"], sig["hand_vx"], sig["hand_vy"]),
                     outputs=["px", "py", "vx", "vy"])
    q0 = {3: (0.3, 0.9, 0.9), 4: (0.3, 0.6, 0.6, 0.6), 5: (0.3, 0.5, 0.5, 0.5, 0.5)}[n]
    x0 = np.concatenate([q0, np.zeros(n)])
    p0 = np.array(task.h(x0, S.param_vector())).ravel()[:2]
    tgt = p0 + 0.15 * np.array([np.cos(angle), np.sin(angle)])
    y = task.y
    cost = hocp.Cost(S, task=task, terminal_y=10 * ((y[0] - tgt[0]) ** 2 + (y[1] - tgt[1]) ** 2)
                     + 0.1 * (y[2] ** 2 + y[3] ** 2), R=R)
    return hocp.Problem(pl, task, cost, dt=0.005, steps=100, x0=x0)


def test_search_finds_a_better_optimum_than_the_zero_start():
    """On this 3-link reach IPOPT from zero stops at 9.05e-6, the continuation on R reaches
    4.10e-6 (measured; the zero start's Solve_Succeeded is a local optimum)."""
    pr = _arm()
    ocp = OptimalControl(pr)
    best = search_optimum(ocp)
    costs = {r.name: r.cost for r in best.starts}
    assert costs["zero"] > 1.8 * best.result.cost.total
    assert best.start == "continuation" and best.result.success
    assert best.result.cost.total == pytest.approx(min(costs.values()))
    # the result is a trajectory of the problem at its true cost (not the continuation's weight)
    assert best.result.cost.total == pytest.approx(pr.evaluate_cost(best.result.x, best.result.u).total, rel=1e-12)


class _StuckAtZero(OptimalControl):
    """An NLP whose every solve ends at the zero start's local optimum (as IPOPT may when it
    leaves a start's basin)."""

    def solve(self, init=None, *, r_scale=1.0):
        return super().solve(None)


def test_a_cheaper_feasible_start_is_never_lost():
    """A start that is itself a feasible trajectory cheaper than every solve is the optimum."""
    pr = _arm()
    good = search_optimum(OptimalControl(pr)).result
    best = search_optimum(_StuckAtZero(pr), {"given": (good.x, good.u)}, builtin=("zero",))
    assert best.start == "given (as given)"
    assert best.result.cost.total == pytest.approx(good.cost.total, rel=1e-12)


def test_rest_controls_hold_the_plant():
    """Gravity compensation of a 2-link arm: a(x0) + B(x0) u_rest = 0."""
    pl = hocp.plants.make_plant("planar_manipulator", {"n": 2, "gravity": 9.81})
    S = pl.sym
    task = hocp.Task(pl, ca.vertcat(pl.signals["hand_x"], pl.signals["hand_y"]))
    pr = hocp.Problem(pl, task, hocp.Cost(S, R=1.0), dt=0.01, steps=5, x0=[0.7, 0.4, 0, 0])
    u = rest_controls(pr)
    xdot = np.array(pl.f(pr.x0, u, pr.p)).ravel()
    assert np.abs(xdot).max() < 1e-8 and np.abs(u).max() > 1.0


def test_reference_chooses_on_training_draws_and_reports_its_prediction():
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 0), B=ca.vertcat(0, 1), u_lb=[-1], u_ub=[1])
    task = hocp.Task(plant, h=S["p"])
    pr = hocp.Problem(plant, task, hocp.Cost(S, q=(S["p"] - 0.5) ** 2, R=0.01), dt=0.05, steps=30, x0=[0, 0])
    opt = OptimalControl(pr).solve()
    nz = ControlNoise.for_plant(plant, 0.8)
    eps = nz.draws(np.random.default_rng(11), 40, pr.steps)
    ctrl, rec = noise_aware_reference(pr, nz, opt, {"other": opt.u * 0.5}, training_eps=eps)
    runs = ["ilqg_optimum", "ilqg_rest", "ilqg_other", "ilqg_so_optimum", "ilqg_so_rest", "ilqg_pe_optimum",
            "ilqg_pe_rest", "ilqg_sope_optimum", "ilqg_sope_rest"]
    assert set(rec.training_mean) == {"tvlqr"} | {f"{r}/{g}" for r in runs for g in ("clamped", "full")}
    assert rec.chosen == min(rec.training_mean, key=rec.training_mean.get)
    again = hocp.simulate(pr, ctrl, sigma=0.8, rollouts=40, eps=eps).cost_total.mean()
    assert again == pytest.approx(rec.training_mean[rec.chosen], rel=1e-12)
    if rec.chosen != "tvlqr":
        assert rec.predicted_cost == pytest.approx(again, rel=0.25)
    # the predicted merit's runs ran because the model merit's candidates mispredict
    model = [k for k in rec.model_expected if "_pe_" not in k and "_sope_" not in k]
    error = max(abs(rec.model_expected[k] / rec.training_mean[k] - 1) for k in model)
    assert rec.predicted_merit and rec.model_misprediction == pytest.approx(error, rel=1e-12)
    assert error > PREDICTED_GATE


def test_each_gain_variant_reports_its_own_prediction():
    """The reference's predicted E[J] of a full-gain candidate is the policy evaluation of its own
    gains K_full, not the clamped policy's (they differ where a bound is held; the evaluation
    itself is checked against exact second moments above)."""
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 0), B=ca.vertcat(0, 1), u_lb=[-1], u_ub=[1])
    pr = hocp.Problem(plant, hocp.Task(plant, h=S["p"]), hocp.Cost(S, q=(S["p"] - 0.5) ** 2, R=0.01),
                      dt=0.05, steps=30, x0=[0, 0])
    opt = OptimalControl(pr).solve()
    nz = ControlNoise.for_plant(plant, 0.8)
    _, rec = noise_aware_reference(pr, nz, opt, training_eps=nz.draws(np.random.default_rng(11), 40, pr.steps))
    il = NoiseAwareILQG(pr, nz)
    res = il.solve(opt.u, start="optimum")
    held = np.any(np.all(res.K == 0, axis=2) & np.any(res.K_full != 0, axis=2))
    assert held                                     # the case where the two variants differ
    full, clamped = rec.predicted["ilqg_optimum/full"], rec.predicted["ilqg_optimum/clamped"]
    assert clamped == pytest.approx(res.expected_cost, rel=1e-12)
    assert full == pytest.approx(il.expected_cost(res.x, res.u, res.K_full), rel=1e-12)
    assert abs(full / clamped - 1) > 1e-6
    # the gate asks the optimiser's own model, the run's expected_cost, for both variants
    assert rec.model_expected["ilqg_optimum/full"] == pytest.approx(res.expected_cost, rel=1e-12)


def test_predicted_merit_runs_skipped_where_the_model_predicts_its_candidates():
    """Bounds the noise rarely reaches: the model merit's E[J] matches the training means within
    PREDICTED_GATE, and the reference has no predicted-merit runs (they cost ten times as much)."""
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 0), B=ca.vertcat(0, 1), u_lb=[-50], u_ub=[50])
    pr = hocp.Problem(plant, hocp.Task(plant, h=S["p"]), hocp.Cost(S, q=(S["p"] - 0.5) ** 2, R=0.01),
                      dt=0.05, steps=30, x0=[0, 0])
    nz = ControlNoise.for_plant(plant, 0.2)
    assert nz.clipped
    _, rec = noise_aware_reference(pr, nz, OptimalControl(pr).solve(), training_eps=nz.draws(np.random.default_rng(1), 200, 30))
    assert rec.model_misprediction is not None and rec.model_misprediction < PREDICTED_GATE
    assert not rec.predicted_merit
    assert rec.training_mean and not any("_pe_" in k or "_sope_" in k for k in rec.training_mean)
    assert "ilqg_so_rest/full" in rec.training_mean


def test_noise_aware_high_level_recovers_the_riccati_gains():
    """The high level's iLQG over v (hocp.highlevel.noisy) on a plant whose low level is an
    exact inverse (u = v / (H B), eq. 11) is the multiplicative-noise LQ problem itself: its
    gains through the low level are the closed-form Riccati gains."""
    from hocp.highlevel.noisy import NoiseAwareHighLevel
    from hocp.highlevel.trajopt import HighLevelTrajOpt
    pr = _scalar_problem()
    model = hocp.HighLevelModel.implicit_model(pr.task)
    ll = hocp.LowLevelController(pr, model, form="explicit")
    opt = HighLevelTrajOpt(ll, tol=1e-12)
    det = opt.solve()
    res = NoiseAwareHighLevel(opt, ControlNoise.for_plant(pr.plant, SIG), tol=1e-12).solve(det.v)
    K, _ = _riccati()
    Sv = DT / B_                      # du/dv of u = v / (H B) with H B = B_ / DT
    np.testing.assert_allclose(-Sv * res.K_x[:, 0, 0], K, rtol=1e-7)
    np.testing.assert_allclose(res.u[:, 0], -K * res.x[:-1, 0], rtol=1e-6, atol=1e-12)


def test_compiled_line_search_equals_its_stepwise_twin():
    """The batched, compiled rollouts of the iLQG's line search against the numpy loop, with
    clipping (bounded controls) and a random policy."""
    S = hocp.symbols(states=["p", "v", "a"], controls=["f1", "f2"], params={"k": 2.0})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], S["a"] - S["k"] * S["v"], -10 * S["a"]),
                       B=ca.horzcat(ca.vertcat(0, 0, 10), ca.vertcat(0, 0, -8)), u_lb=[0, 0], u_ub=[1, 1])
    task = hocp.Task(plant, h=S["p"])
    cost = hocp.Cost(S, q=ca.if_else(S.t > 0.5, 1.0, 0.0) * (S["p"] - 0.2) ** 2, R=[0.01, 0.02],
                     terminal=(S["p"] - 0.2) ** 2)
    pr = hocp.Problem(plant, task, cost, dt=0.02, steps=40, x0=[0, 0, 0])
    il = NoiseAwareILQG(pr, ControlNoise.for_plant(plant, 1.0))
    rng = np.random.default_rng(2)
    u = rng.uniform(0, 1, (40, 2))
    x = il.model.rollout(u)
    args = (x, u, rng.normal(0, 0.3, (40, 2)), rng.normal(0, 2, (40, 2, 3)), rng.uniform(0, 1, (40, 2)))
    a, b = il.model.forward(*args), il.model.forward_stepwise(*args)
    for p, q in zip(a, b):
        np.testing.assert_allclose(p, q, rtol=1e-12, atol=1e-14)


LOCAL = __import__("pathlib").Path(__file__).parents[1] / "specs" / "good" / "planar3_local_optimum.yaml"


def test_run_searches_the_optimum_and_warns_when_a_controller_beats_it():
    """hocp's runner: by default the optimum is searched (zero, rest, continuation, the
    hierarchy's rollout) and no controller ends below it; with starts: none (the zero start
    alone) the hierarchy beats it at 180 degrees and both entries say so."""
    from hocp.runner import run_study
    auto = run_study(hocp.load_study(LOCAL)).summary["targets"]
    for t in auto:
        c = t["controllers"]
        assert c["hierarchical"]["cost_total"] >= c["optimal"]["cost_total"]
        assert {"zero", "continuation", "hierarchical"} <= set(c["optimal"]["optimum"]["starts"])
        assert "warnings" not in c["optimal"]
    assert auto[0]["controllers"]["optimal"]["optimum"]["start"] == "continuation"
    assert auto[0]["controllers"]["optimal"]["cost_total"] < 0.5 * auto[0]["controllers"]["optimal"]["optimum"][
        "starts"]["zero"]["cost"]
    none = run_study(hocp.load_study(LOCAL, ["controllers[1].starts=none"])).summary["targets"]
    c = none[1]["controllers"]
    assert list(c["optimal"]["optimum"]["starts"]) == ["zero"] and c["hierarchical"]["gap"] < -0.2
    for e in (c["hierarchical"], c["optimal"]):
        assert any("'hierarchical' ends below the optimum 'optimal'" in w for w in e["warnings"])


def test_design_order_puts_an_optimum_after_what_does_not_need_it():
    from hocp.runner import design_order
    from hocp.spec.loader import ControllerSpec

    def spec(typ, label, **o):
        return ControllerSpec(typ, label, o, f"controllers[{label}]")
    cs = [spec("optimal", "opt"), spec("hierarchical", "h1"), spec("optimal", "opt2", init="h1"),
          spec("hierarchical", "h2")]
    assert [cs[i].label for i in design_order(cs)] == ["h1", "h2", "opt", "opt2"]
    cs[3] = spec("hierarchical", "h2")
    cs[3].fitted = type("F", (), {"data": "opt"})()    # fitted on the optimum's data
    # h2 needs opt's rollouts: opt comes first, then h2 (ready, not an optimum), then opt2
    assert [cs[i].label for i in design_order(cs)] == ["h1", "opt", "h2", "opt2"]


def test_compiled_monte_carlo_equals_simulate_for_both_gain_variants():
    """hocp.optimal.montecarlo.feedback_costs against hocp.simulate on the same draws: clipped
    noise on a bounded plant, gains held at the bounds or one-sided (full), and the saved
    controller keeps which."""
    from hocp.optimal.montecarlo import feedback_costs
    from hocp.persist import controller_payload, write_payload, load_controller
    S = hocp.symbols(states=["p", "v"], controls=["f1", "f2"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], -0.5 * S["v"]), B=ca.horzcat(ca.vertcat(0, 1), ca.vertcat(0, -0.6)),
                       u_lb=[0, 0], u_ub=[1, 1])
    task = hocp.Task(plant, h=S["p"])
    cost = hocp.Cost(S, q=10 * (S["p"] - 0.3) ** 2, R=[0.05, 0.05], terminal=(S["p"] - 0.3) ** 2)
    pr = hocp.Problem(plant, task, cost, dt=0.05, steps=30, x0=[0.0, 0.0])
    nz = ControlNoise.for_plant(plant, 1.0)
    il = NoiseAwareILQG(pr, nz)
    res = il.solve(OptimalControl(pr).solve().u)
    eps = nz.draws(np.random.default_rng(4), 25, pr.steps)
    for gains in ("clamped", "full"):
        ctrl = il.controller(res, gains=gains)
        ro = hocp.simulate(pr, ctrl, sigma=1.0, rollouts=25, eps=eps)
        np.testing.assert_allclose(feedback_costs(pr, ctrl, nz, eps), ro.cost_total, rtol=1e-12)
    full = il.controller(res, gains="full")
    assert not full.hold_at_bounds and (np.abs(full.K) > 0).sum() > (np.abs(il.controller(res).K) > 0).sum()
    import tempfile, pathlib
    with tempfile.TemporaryDirectory() as d:
        path = write_payload(controller_payload(full, pr), pathlib.Path(d) / "c.npz")
        assert load_controller(path, pr).hold_at_bounds is False


@pytest.mark.slow     # moved from the default suite to keep it under 5 minutes (2026-12-25)
def test_basin_hops_find_the_better_optimum_of_a_4_link_reach():
    """A planar 4-link reach (315 degrees, the style of problems/planar_arm_reach.yaml) whose
    zero start, continuation and rest stop at 2.5x the best optimum an outside search of 101
    starts found (3.2180e-07); the search's random starts and hops reach it."""
    pr = _arm(4, np.radians(315), R=2e-4)
    a = search_optimum(OptimalControl(pr), random=2, hops=4, seed=3)
    builtin = {s.name: s.cost for s in a.starts if s.name in ("zero", "rest", "continuation")}
    assert {"zero", "continuation"} <= set(builtin) and min(builtin.values()) > 2.0 * 3.2180e-07
    assert a.result.cost.total <= 1.01 * 3.2180e-07 and a.result.success
    assert a.start.startswith(("random_", "hop_"))


def test_a_seeded_search_repeats_to_the_bit():
    """The random starts and hops are seeded: the same search twice gives the same starts,
    costs and controls to the last bit; another seed draws other starts."""
    ocp = OptimalControl(_arm())
    a, b, c = (search_optimum(ocp, random=2, hops=2, seed=s) for s in (3, 3, 4))
    assert [(s.name, s.cost) for s in a.starts] == [(s.name, s.cost) for s in b.starts]
    assert np.array_equal(a.result.u, b.result.u) and a.start == b.start
    assert [s.cost for s in a.starts if s.name.startswith("random_")] != \
        [s.cost for s in c.starts if s.name.startswith("random_")]


def test_cross_targets_hands_one_target_the_basin_another_found():
    """hocp.optimum_runs.cross_targets: of two targets (here the same reach), one searched into
    the better basin (the continuation) and one left in the zero start's; the pass solves the
    second from the first's optimum and keeps it, naming the start."""
    from hocp.optimum_runs import cross_targets
    from hocp.spec.loader import ControllerSpec
    pr = _arm()
    spec = ControllerSpec("optimal", "optimal", {}, "controllers[0]")
    ocp = OptimalControl(pr)
    good, bad = search_optimum(ocp), search_optimum(ocp, builtin=("zero",))
    assert bad.result.cost.total > 2 * good.result.cost.total
    out = cross_targets(spec, [pr, pr], [good, bad])
    assert out[1].result.cost.total == pytest.approx(good.result.cost.total, rel=1e-6)
    assert out[1].start == "target 0" and out[1].starts[-1].name == "target 0"
    assert out[0].result.cost.total == good.result.cost.total        # nothing better for the first
    none = ControllerSpec("optimal", "optimal", {"starts": "none"}, "controllers[0]")
    assert cross_targets(none, [pr, pr], [good, bad])[1] is bad      # starts: none searches nothing


def test_the_automatic_model_cancels_what_the_low_level_can():
    """HighLevelModel.automatic: on a torque-driven arm (H B full rank on the velocity rows)
    the kinematic model f = [pd; 0], G = [0; I] (the point mass of eq. 51); on the muscle arm
    (H B = 0, prediction needed) the implicit model with the same G."""
    pr = _arm()
    m = hocp.HighLevelModel.automatic(pr.task, pr.dt, pr.x0, pr.p)
    pm = hocp.HighLevelModel.point_mass(pr.task)
    assert not m.implicit and "kinematic" in m.name
    for a, b in ((m.f_expr, pm.f_expr), (m.G_expr, pm.G_expr)):
        assert ca.is_equal(ca.simplify(a - b), ca.SX.zeros(*a.shape), 2)
    from hocp.studies import STUDIES, fig6
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    setup = fig6.reaching_setup(o)
    arm = fig6._problem(setup, "y_p_pd", setup["targets"][0])
    mi = hocp.HighLevelModel.automatic(arm.task, arm.dt, arm.x0, arm.p)
    assert mi.implicit and mi.n_v == 2 and "implicit" in mi.name


def test_an_improvement_is_judged_the_same_way_for_negative_costs():
    """hocp.optimal.search.lower: a cost counts as lower than the best only when it is below it
    by the tolerance of the best's magnitude, whatever its sign (``best (1 - rtol)`` let a
    slightly worse solve replace a negative optimum)."""
    from hocp.optimal.search import lower
    assert lower(-1.1, -1.0, 1e-9) and lower(0.9, 1.0, 1e-9)
    assert not lower(-1.0 + 5e-10, -1.0, 1e-9)          # worse: was an "improvement" under best (1 - rtol)
    assert (-1.0 + 5e-10) < -1.0 * (1 - 1e-9)            # the old rule's mistake, for the record
    assert not lower(-1.0 - 5e-10, -1.0, 1e-9) and not lower(1.0 - 5e-10, 1.0, 1e-9)   # within the tolerance


def _clipped_double_integrator():
    S = hocp.symbols(states=["p", "v"], controls=["f1", "f2"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], -0.5 * S["v"]), B=ca.horzcat(ca.vertcat(0, 1), ca.vertcat(0, -0.6)),
                       u_lb=[0, 0], u_ub=[1, 1])
    task = hocp.Task(plant, h=S["p"])
    cost = hocp.Cost(S, q=10 * (S["p"] - 0.3) ** 2, R=[0.05, 0.05], terminal=(S["p"] - 0.3) ** 2 + S["v"] ** 2)
    return hocp.Problem(plant, task, cost, dt=0.05, steps=40, x0=[0.0, 0.0])


@pytest.mark.parametrize("second_order", [False, True])
def test_batched_policy_evaluation_equals_one_at_a_time(second_order):
    """The line search's batched E[J] of B policies equals B single evaluations (the 6-muscle
    arm's step: clipped activations, a plant with curvature for the second-order term)."""
    from hocp.studies.fig6 import _problem, reaching_setup
    from hocp.studies import STUDIES
    o = dict(STUDIES["fig6_arm_reaching"].defaults, dt=0.05, duration=0.5)
    setup = reaching_setup(o)
    pr = _problem(setup, "y_p", setup["targets"][3])
    il = NoiseAwareILQG(pr, ControlNoise.for_plant(pr.plant, 1.0), second_order=second_order)
    rng = np.random.default_rng(4)
    B = 3
    u = np.clip(rng.uniform(0, 0.8, (B, pr.steps, 6)), 0, 1)
    x = np.array([il.model.rollout(ub) for ub in u])
    K = rng.normal(0, 0.3, (B, pr.steps, 6, pr.plant.n_x))
    batch = il.expected_costs(x, u, K)
    single = [il.expected_cost(x[b], u[b], K[b]) for b in range(B)]
    np.testing.assert_allclose(batch, single, rtol=1e-12)
    assert len(set(np.round(batch, 14))) == B


def test_predicted_merit_lowers_its_prediction_and_matches_monte_carlo():
    """merit="predicted": every accepted step lowers the policy's own E[J], the result predicts
    below its start's (the start's open loop), and the prediction holds against 2000 Monte
    Carlo rollouts of the clipped double integrator (as the model merit's does above)."""
    pr = _clipped_double_integrator()
    nz = ControlNoise.for_plant(pr.plant, 1.0)
    opt = OptimalControl(pr).solve()
    for so in (False, True):
        il = NoiseAwareILQG(pr, nz, merit="predicted", tol=1e-6, second_order=so)
        res = il.solve(opt.u)
        h = np.array(res.history)
        assert res.iterations > 2 and np.all(np.diff(h) < 0)
        x0 = il.model.rollout(opt.u)
        assert res.expected_cost < il.expected_cost(x0, opt.u, np.zeros((pr.steps, 2, 2)))
        ro = hocp.simulate(pr, il.controller(res, gains="full"), sigma=1.0, rollouts=2000, rng=np.random.default_rng(3))
        mc, se = ro.cost_total.mean(), ro.cost_total.std() / np.sqrt(2000)
        assert abs(res.expected_cost - mc) < max(3 * se, 0.05 * mc), (so, res.expected_cost, mc, se)


def test_compiled_ilqg_equals_the_vm_and_falls_back(tmp_path, monkeypatch):
    """codegen=True (rollouts, derivatives, costs and the second-order term in C) gives the
    VM's iterations, trajectory and gains to the bit, for both merits; libraries are cached
    (another noise level compiles at most its line-search rollout); without a compiler it warns
    and uses the VM."""
    from hocp import _codegen
    monkeypatch.setenv("HOCP_CACHE_DIR", str(tmp_path))
    pr = _clipped_double_integrator()
    nz = ControlNoise.for_plant(pr.plant, 1.0)
    u0 = OptimalControl(pr).solve().u
    runs = [dict(merit="model", second_order=False), dict(merit="predicted", tol=1e-6, second_order=True)]
    vm = [NoiseAwareILQG(pr, nz, **kw).solve(u0) for kw in runs]
    if _codegen.compiler() is not None:
        for kw, a in zip(runs, vm):
            b = NoiseAwareILQG(pr, nz, codegen=True, **kw).solve(u0)
            assert a.iterations == b.iterations > 2 and a.expected_cost == b.expected_cost
            assert np.array_equal(a.x, b.x) and np.array_equal(a.K, b.K) and np.array_equal(a.K_full, b.K_full)
        libs = sorted(tmp_path.glob("*.so"))
        assert len(libs) >= 5
        NoiseAwareILQG(pr, ControlNoise.for_plant(pr.plant, 0.5), codegen=True, **runs[1]).solve(u0)
        # sigma is data of every compiled Function but the line search's rollout (the noise's moments)
        assert len(sorted(tmp_path.glob("*.so"))) <= len(libs) + 1
    # another sigma: a line-search rollout not built yet, so its build meets the missing compiler
    monkeypatch.setattr(_codegen, "compiler", lambda: None)
    with pytest.warns(UserWarning, match="no C compiler"):
        c = NoiseAwareILQG(pr, ControlNoise.for_plant(pr.plant, 0.7), codegen=True, **runs[0]).solve(u0)
    ref = NoiseAwareILQG(pr, ControlNoise.for_plant(pr.plant, 0.7), **runs[0]).solve(u0)
    assert c.expected_cost == ref.expected_cost


def test_predicted_merit_runs_only_where_clipping_acts():
    """Unclipped noise (no finite bound): the reference's candidates have no predicted-merit runs."""
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 0), B=ca.vertcat(0, 1))
    pr = hocp.Problem(plant, hocp.Task(plant, h=S["p"]), hocp.Cost(S, q=(S["p"] - 0.5) ** 2, R=0.01),
                      dt=0.05, steps=30, x0=[0, 0])
    nz = ControlNoise.for_plant(plant, 0.5)
    assert not nz.clipped
    _, rec = noise_aware_reference(pr, nz, OptimalControl(pr).solve(), training_eps=nz.draws(np.random.default_rng(1), 10, 30))
    assert rec.training_mean and not any("_pe_" in k or "_sope_" in k for k in rec.training_mean)


def test_reference_under_noise_keeps_the_optimums_state_bounds():
    """A position bound the optimum is held to (p <= 0.3 while the cost pulls p to 0.5): the
    iLQG, which knows only the control bounds, moves its mean trajectory past it; such
    candidates are left out (named in ``failed``), and the reference's nominal stays inside.
    Without the bounds the same run chooses a candidate beyond them."""
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 0), B=ca.vertcat(0, 1), u_lb=[-1], u_ub=[1])
    pr = hocp.Problem(plant, hocp.Task(plant, h=S["p"]), hocp.Cost(S, q=(S["p"] - 0.5) ** 2, R=0.01),
                      dt=0.05, steps=30, x0=[0, 0])
    ub = [0.3, np.inf]
    opt = OptimalControl(pr, x_ub=ub).solve()
    assert opt.status == "optimal" and opt.x[:, 0].max() <= 0.3 + 1e-6 and opt.x[:, 0].max() > 0.29
    nz = ControlNoise.for_plant(plant, 0.3)
    eps = nz.draws(np.random.default_rng(2), 40, pr.steps)
    ctrl, rec = noise_aware_reference(pr, nz, opt, training_eps=eps, x_bounds=(-np.inf, ub))
    left_out = {k: v for k, v in rec.failed.items() if "leaves the state bounds" in v}
    assert left_out and all("state 'p'" in v for v in left_out.values())
    assert not any(k.split("/")[0] in left_out for k in rec.training_mean)
    assert ctrl.x_bar[:, 0].max() <= 0.3 * (1 + 1e-6) + 1e-6
    _, free = noise_aware_reference(pr, nz, opt, training_eps=eps)
    assert free.chosen != "tvlqr" and free.chosen.split("/")[0] in left_out


def test_no_predicted_merit_runs_when_no_model_candidate_keeps_the_state_bounds():
    """Every model-merit iLQG candidate leaves the optimum's state bounds (the bound at the
    start pose, p <= 0.001): nothing measures the model's misprediction, and the predicted merit's
    runs (the same model, the same starts) are not tried; TVLQR remains."""
    S = hocp.symbols(states=["p", "v"], controls=["f"], params={})
    plant = hocp.Plant(S, a=ca.vertcat(S["v"], 0), B=ca.vertcat(0, 1), u_lb=[-1], u_ub=[1])
    pr = hocp.Problem(plant, hocp.Task(plant, h=S["p"]), hocp.Cost(S, q=(S["p"] - 0.5) ** 2, R=0.01),
                      dt=0.05, steps=30, x0=[0, 0])
    ub = [1e-3, np.inf]
    opt = OptimalControl(pr, x_ub=ub).solve()
    nz = ControlNoise.for_plant(plant, 0.3)
    _, rec = noise_aware_reference(pr, nz, opt, training_eps=nz.draws(np.random.default_rng(2), 40, pr.steps),
                                   x_bounds=(-np.inf, ub))
    assert rec.chosen == "tvlqr" and set(rec.training_mean) == {"tvlqr"}
    assert rec.model_misprediction is None and not rec.predicted_merit
    assert not any("_pe_" in k or "_sope_" in k for k in rec.failed)


def test_an_optimum_of_other_state_bounds_gets_no_gap():
    """Two optima, the second with a velocity bound the first does not have (v <= 1.2 on the
    point mass's 1 m reach): the second solves another problem, costs more than the first and is
    not given a gap to it (``gap_note`` says why); the hierarchy is compared with the first."""
    from hocp.runner import run_study
    spec = __import__("pathlib").Path(__file__).parents[2] / "problems" / "point_mass.yaml"
    st = hocp.load_study(spec, ["noise.rollouts=0", "controllers=[{type: hierarchical, label: h, design: lq, "
                                "R_v: [[1.0]]}, {type: optimal, label: optimal}, {type: optimal, label: bounded, "
                                "x_ub: [.inf, 1.2]}]"])
    c = run_study(st).summary["controllers"]
    assert c["bounded"]["cost_total"] > c["optimal"]["cost_total"]
    assert "gap" not in c["bounded"] and "state bounds differ" in c["bounded"]["gap_note"]
    assert c["h"]["gap"] == pytest.approx(c["h"]["cost_total"] / c["optimal"]["cost_total"] - 1)


def test_prediction_error_and_its_standard_error_against_a_bootstrap():
    """hocp.analysis.prediction_error: predicted / mean - 1, and a standard error equal to the
    spread of that error over bootstrap resamples of the costs (an independent estimate), on
    skewed (lognormal) costs like a clipped arm's; the edge cases give (None, None)."""
    from hocp.analysis import prediction_error
    rng = np.random.default_rng(3)
    c = rng.lognormal(mean=-11.0, sigma=0.4, size=400)
    pred = 1.1 * c.mean()
    err, se = prediction_error(pred, np.r_[c, np.nan])          # the non-finite cost left out
    assert err == pytest.approx(0.1, rel=1e-12)
    boot = np.array([pred / rng.choice(c, c.size).mean() - 1 for _ in range(4000)])
    assert se == pytest.approx(boot.std(), rel=0.1)
    for bad in ((np.nan, c), (None, c), (pred, c[:1]), (pred, -c)):
        assert prediction_error(*bad) == (None, None)


def _prediction_entry(predicted, costs):
    from hocp.verdicts import noisy_prediction
    ro = type("R", (), {"cost_total": np.asarray(costs, float)})()
    entry, warnings = {"noisy": {}}, []
    noisy_prediction(entry, ro, {"chosen": "c", "predicted_cost": {"c": predicted},
                                 "training_mean_cost": {"c": 0.95}}, "optimal", warnings)
    return entry["noisy"], warnings


def test_a_prediction_off_beyond_its_sampling_error_is_warned_about():
    """The runner's check of the reference's own model: 20% off with a 1% standard error is
    warned about; 5% off (inside 10%) is not; 15% off with a 10% standard error (the sampling
    explains it) is not."""
    tight = 1.0 + 0.01 * np.sqrt(50) * np.tile([-1.0, 1.0], 25)          # mean 1, s.e. 1.0%
    rec, w = _prediction_entry(1.2, tight)
    assert rec["prediction_error"] == pytest.approx(0.2) and rec["training_cost"] == 0.95
    assert rec["prediction_error_se"] == pytest.approx(1.2 * 0.01 * np.sqrt(50 / 49), rel=1e-9)
    assert len(w) == 1 and "+20.0% off its Monte Carlo mean" in w[0]
    assert _prediction_entry(1.05, tight)[1] == []
    wide = 1.0 + 0.1 * np.sqrt(50) * np.tile([-0.5, 0.5], 25) * 2        # s.e. 10%
    assert _prediction_entry(1.15, wide)[1] == []


def test_runner_reports_the_references_prediction_beside_monte_carlo(tmp_path):
    """The clipped double integrator (two one-sided actuators in [0, 1]) under 100% noise, as a
    YAML spec run as a user would: the optimal entry's noisy record holds the chosen iLQG
    candidate's predicted E[J] and training mean from its reference record, and the prediction
    error is that prediction against the entry's own Monte Carlo mean, with the standard error
    of that mean; the warning is given exactly when the error passes both thresholds."""
    import yaml
    from hocp.runner import run_study
    doc = {"name": "clipped_di", "plant": {"states": ["p", "v"], "controls": ["f1", "f2"], "a": ["v", "-0.5 * v"],
                                           "B": [[0, 0], [1, -0.6]], "u_lb": [0, 0], "u_ub": [1, 1]},
           "task": {"h": {"pos": "p"}, "target": [0.3], "model": "integrator"},
           "cost": {"q": "10 * (p - 0.3)**2", "R": [0.05, 0.05], "terminal": "(p - 0.3)**2 + v**2"},
           "horizon": {"steps": 40, "dt": 0.05}, "x0": [0.0, 0.0],
           "controllers": [{"type": "optimal", "label": "optimal"}],
           "noise": {"sigma": 1.0, "rollouts": 40, "seed": 0}}
    path = tmp_path / "clipped_di.yaml"
    path.write_text(yaml.safe_dump(doc))
    e = run_study(hocp.load_study(path)).summary["controllers"]["optimal"]      # one target
    n, ref = e["noisy"], e["noisy_reference"]
    assert ref["chosen"].startswith("ilqg")
    assert n["predicted_cost"] == ref["predicted_cost"][ref["chosen"]]
    assert n["training_cost"] == ref["training_mean_cost"][ref["chosen"]]
    R = n["rollouts"]
    assert n["prediction_error"] == pytest.approx(n["predicted_cost"] / n["cost_total"] - 1, rel=1e-9)
    se = n["predicted_cost"] / n["cost_total"] * n["cost_total_std"] * np.sqrt(R / (R - 1)) / (np.sqrt(R) * n["cost_total"])
    assert n["prediction_error_se"] == pytest.approx(se, rel=1e-9)
    warned = any("its model of the noise" in w for w in e.get("warnings", []))
    assert warned == (abs(n["prediction_error"]) > 0.1 and abs(n["prediction_error"]) > 3 * se)


def test_a_pruned_predicted_merit_run_is_the_unpruned_one_cut_short(monkeypatch):
    """``prune=(steps, level)``: a predicted-merit run above ``level`` after ``steps`` accepted
    steps stops there with status ``pruned`` and its first steps are the unpruned run's to the
    bit; below the level it runs on unchanged. In the reference the level is PRUNE_RATIO times
    the model merit's lowest E[J]: with the ratio at 0 every predicted-merit run that reaches
    PRUNE_STEPS steps is pruned, and the candidates stay."""
    from hocp.optimal import noise as nzmod
    pr = _clipped_double_integrator()
    nz = ControlNoise.for_plant(pr.plant, 1.0)
    u0 = np.full((pr.steps, 2), 0.2)
    il = NoiseAwareILQG(pr, nz, merit="predicted", tol=1e-6)
    full = il.solve(u0)
    assert full.iterations > 4 and full.status == "optimal"
    cut = il.solve(u0, prune=(3, 0.0))
    assert cut.status == "pruned" and cut.iterations == 3
    assert cut.history == full.history[:3]
    kept = il.solve(u0, prune=(3, np.inf))
    assert kept.status == full.status and kept.history == full.history and np.array_equal(kept.u, full.u)
    monkeypatch.setattr(nzmod, "PRUNE_RATIO", 0.0)
    monkeypatch.setattr(nzmod, "PRUNE_STEPS", 3)       # these runs take 8-9 steps unpruned
    opt = OptimalControl(pr).solve()
    eps = nz.draws(np.random.default_rng(5), 40, pr.steps)
    _, rec = noise_aware_reference(pr, nz, opt, training_eps=eps)
    pe = [k for k in rec.statuses if "_pe_" in k or "_sope_" in k]
    assert rec.predicted_merit and len(pe) == 4
    for k in pe:
        assert rec.statuses[k] == "pruned" and rec.iterations[k] == 3 and f"{k}/clamped" in rec.training_mean
    assert all(rec.statuses[k] == "optimal" for k in rec.statuses if k not in pe)   # the model merit's are not
