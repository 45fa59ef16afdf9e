"""The null-space commands w of the low level (``LowLevelController(nullspace=True)``, issue 20)
and the hierarchies built on them: the default design's refinement, under noise, saved and
read back. Independent references: the closed form of the equality-constrained QP (numpy), the
simulator replaying a saved controller."""
import casadi as ca
import numpy as np
import pytest

import hocp
import hocp.plants
from hocp.highlevel.lq import design_reduced_lq
from hocp.lowlevel import LowLevelController
from hocp.cli import main
from hocp.status import OK_STATUSES


def _arm(n=3):
    pl = hocp.plants.make_plant("planar_manipulator", {"n": n})
    sig = pl.signals
    task = hocp.Task(pl, ca.vertcat(sig["hand_x"], sig["hand_y"], sig["hand_vx"], sig["hand_vy"]),
                     outputs=["px", "py", "vx", "vy"])
    x0 = np.concatenate([[0.3, 0.9, 0.9][:n], np.zeros(n)])
    p0 = np.array(task.h(x0, pl.sym.param_vector())).ravel()[:2]
    tgt = p0 + [0.1, 0.05]
    y = task.y
    cost = hocp.Cost(pl.sym, task=task, terminal_y=10 * ((y[0] - tgt[0]) ** 2 + (y[1] - tgt[1]) ** 2)
                     + 0.1 * (y[2] ** 2 + y[3] ** 2), R=1e-3)
    return hocp.Problem(pl, task, cost, dt=0.01, steps=40, x0=x0)


def test_null_space_commands_add_N0_w_to_the_minimum_effort_control_at_x_ref():
    """At x_ref (W = R, no active bounds) the low level's u(v, w) is the minimum-effort u(v, 0)
    plus N0 w exactly (eq. 13 with d = -R N0 w), and X u = G v holds for every w; N0 is an
    orthonormal basis of the null space of X (numpy's closed form of the KKT system)."""
    pr = _arm()
    model = hocp.HighLevelModel.point_mass(pr.task)
    ll = LowLevelController(pr, model, form="qp", nullspace=True)
    assert ll.n_w == pr.plant.n_u - 2 == 1 and ll.n_v == model.n_v + 1
    rng = np.random.default_rng(0)
    v, w = rng.standard_normal(model.n_v), rng.standard_normal(ll.n_w)
    X, c, W, d, _, _ = (np.asarray(a, float) for a in ll.evaluate(np.concatenate([v, w]), pr.x0))
    N0 = ll.N0
    np.testing.assert_allclose(X @ N0, 0, atol=1e-12)
    np.testing.assert_allclose(N0.T @ N0, np.eye(ll.n_w), atol=1e-12)
    # the QP min 1/2 u'Wu + d'u s.t. X u = c in closed form
    K = np.block([[W, X.T], [X, np.zeros((X.shape[0], X.shape[0]))]])
    u_ref = np.linalg.solve(K, np.concatenate([-d.ravel(), c.ravel()]))[:pr.plant.n_u]
    u_vw = ll.step(np.concatenate([v, w]), pr.x0).u
    u_v0 = ll.step(np.concatenate([v, np.zeros(ll.n_w)]), pr.x0).u
    np.testing.assert_allclose(u_vw, u_ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(u_vw - u_v0, N0 @ w, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(X @ u_vw, c.ravel(), atol=1e-10)


def test_the_reduced_lq_on_a_null_space_low_level_commands_w_zero():
    """design_reduced_lq (eq. 59) on a low level with null-space commands: the same policy as
    on the plain low level, with zero rows for w (v_bar and K), so the two controllers' rollouts
    agree to round-off."""
    pr = _arm()
    model = hocp.HighLevelModel.point_mass(pr.task)
    plain = design_reduced_lq(LowLevelController(pr, model, form="qp"), label="plain")
    null = design_reduced_lq(LowLevelController(pr, model, form="qp", nullspace=True), label="null")
    n_v = model.n_v
    assert null.policy.K.shape == (pr.steps, n_v + 1, 4)
    np.testing.assert_array_equal(null.policy.K[:, n_v:], 0)
    np.testing.assert_array_equal(null.policy.v_bar[:, n_v:], 0)
    np.testing.assert_allclose(null.policy.K[:, :n_v], plain.policy.K, rtol=1e-12, atol=1e-15)
    a, b = hocp.simulate(pr, plain), hocp.simulate(pr, null)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-9, atol=1e-12)


SPEC = {"name": "arm3", "plant": {"builtin": "planar_manipulator", "params": {"n": 3}},
        "parameters": {"tx": 0.55, "ty": 0.75},
        "task": {"h": {"px": "hand_x", "py": "hand_y", "vx": "hand_vx", "vy": "hand_vy"},
                 "target": ["tx", "ty", 0, 0], "model": {"implicit": {"G": [[0, 0], [0, 0], [1, 0], [0, 1]]}}},
        "cost": {"terminal": "10 * ((px - tx)**2 + (py - ty)**2) + 0.1 * (vx**2 + vy**2)", "R": 1e-3},
        "horizon": {"steps": 40, "dt": 0.0125}, "x0": [0.3, 0.9, 0.9, 0, 0, 0],
        "controllers": [{"type": "hierarchical", "label": "hier"}],
        "noise": {"sigma": 0.2, "rollouts": 6, "seed": 3}, "outputs": {"figures": False}}


def test_the_default_design_with_null_space_commands_runs_under_noise_and_reloads(tmp_path):
    """The default design (auto) on a redundant arm keeps the null-space refinement, and under
    noise (its gain tuning, whose candidates include the reduced LQ) the entry is a result,
    not an error (it was: the LQ candidate evaluated the low level with v alone); the saved
    controller reads back and replays the deterministic rollout to the bit."""
    import yaml
    spec = tmp_path / "arm3.yaml"
    spec.write_text(yaml.safe_dump(SPEC))
    out = tmp_path / "out"
    assert main(["run", str(spec), "--out", str(out), "--quiet", "--save-controllers"]) == 0
    run = hocp.load_run(out)
    e = run.summary["controllers"]["hier"]
    assert e["status"] in OK_STATUSES, e["message"]
    assert "design auto: nullspace" in e["message"], e["message"]
    assert np.isfinite(e["noisy"]["cost_total"]) and "feedback gains chosen" in e["message"]
    ctrl = run.controller("hier")
    assert ctrl.lowlevel.n_w == 1
    np.testing.assert_array_equal(hocp.simulate(run.problem("hier"), ctrl).x[0], run["hier"].x)


if __name__ == "__main__":     # pragma: no cover
    pytest.main([__file__, "-q"])
