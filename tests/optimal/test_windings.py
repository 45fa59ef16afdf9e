"""Winding starts (hocp.optimal.windings): which states are angles, the starts in the other
winding classes, and the basin they reach on a planar 4-link reach whose best optimum turns a
link a full revolution."""
import casadi as ca
import numpy as np
import pytest

import hocp
from hocp.optimal import OptimalControl, search_optimum
from hocp.optimal.nlp import OK_STATUSES
from hocp.optimal.windings import TURN, periodic_states, winding_starts

from test_yardstick import _arm

#: the best optimum an outside search of about 100 starts found for the 4-link 90 deg reach at
#: R = 1e-3 (kept outside the project; its final joints turn q3 by -2 pi and q4 by +2 pi)
BEST_90 = 1.1202e-05


def _trajectory(pr, seed=0):
    rng = np.random.default_rng(seed)
    u = 0.05 * rng.standard_normal((pr.steps, pr.plant.n_u))
    x = [pr.x0]
    for k in range(pr.steps):
        x.append(np.array(pr.F(x[-1], u[k], pr.p), float).ravel())
    return np.array(x), u


def test_the_planar_arms_joints_are_periodic_with_their_velocities():
    pr = _arm(4, np.pi / 2)
    x, u = _trajectory(pr)
    found = periodic_states(pr, x, u)
    assert [(p.name, p.velocity) for p in found] == [("q1", 4), ("q2", 5), ("q3", 6), ("q4", 7)]


def test_a_posture_cost_a_linear_plant_and_the_muscle_arm_are_not_periodic():
    """A cost on q2 itself (not its sine and cosine) makes q2 no angle; a point mass has none;
    the six-muscle arm's muscle lengths are linear in the joint angles, so it has none."""
    pl = hocp.plants.make_plant("planar_manipulator", {"n": 3})
    S, sig = pl.sym, pl.signals
    task = hocp.Task(pl, ca.vertcat(sig["hand_x"], sig["hand_y"]), outputs=["px", "py"])
    cost = hocp.Cost(S, task=task, q=(S["q2"] - 0.5) ** 2, R=1e-3)
    pr = hocp.Problem(pl, task, cost, dt=0.005, steps=40, x0=np.r_[0.3, 0.9, 0.9, 0, 0, 0])
    assert [p.name for p in periodic_states(pr, *_trajectory(pr))] == ["q1", "q3"]

    pm = hocp.plants.make_plant("point_mass", {})
    task = hocp.Task(pm, pm.sym.x[:1], outputs=["p"])
    pr = hocp.Problem(pm, task, hocp.Cost(pm.sym, task=task, q_y=task.y[0] ** 2, R=1.0), dt=0.01, steps=20,
                      x0=np.ones(pm.n_x))
    assert periodic_states(pr, *_trajectory(pr)) == []

    from hocp.studies import fig6
    setup = fig6.reaching_setup({"q_start": [0.5236, 1.5708], "rest_activation": 0.05, "s_start": 0.4, "r": 1e-5,
                                 "dt": 0.01, "n_targets": 8, "radius": 0.1, "duration": 0.5})
    pr = fig6._problem(setup, "y_p", setup["targets"][0])
    x = np.tile(pr.x0, (pr.steps + 1, 1))
    assert periodic_states(pr, x, np.full((pr.steps, 6), 0.1)) == []


def test_winding_starts_turn_the_joints_and_match_the_velocity_dynamics():
    """Each start ends a turn away on its wound joints (the others as given), starts at x0,
    and its controls satisfy the velocity rows of the Euler step exactly (the step is affine
    in u, so one Gauss-Newton step solves them); the position rows follow the ramp's rate."""
    pr = _arm(4, np.pi / 2)
    x, u = _trajectory(pr)
    per = periodic_states(pr, x, u)
    starts = winding_starts(pr, x, u, per, limit=100)
    assert len(starts) == 4 * 2 + 6 * 2
    assert [s.guess_cost for s in starts] == sorted(s.guess_cost for s in starts)
    by = {s.name: s for s in starts}
    w = by["wind q3- q4+"]
    np.testing.assert_allclose(w.x[-1, :4] - x[-1, :4], [0, 0, -TURN, TURN], atol=1e-12)
    np.testing.assert_allclose(w.x[0], pr.x0, atol=0)
    for s in (w, by["wind q1+"]):
        nxt = np.array([np.array(pr.F(s.x[k], s.u[k], pr.p), float).ravel() for k in range(pr.steps)])
        np.testing.assert_allclose(nxt[:, 4:], s.x[1:, 4:], rtol=0, atol=1e-8 * np.abs(s.x[:, 4:]).max())
    assert [s.name for s in winding_starts(pr, x, u, per, limit=3)] == [s.name for s in starts[:3]]


def test_joint_ranges_shorter_than_a_turn_rule_the_windings_out():
    pr = _arm(4, np.pi / 2)
    x, u = _trajectory(pr)
    per = periodic_states(pr, x, u)
    lb = np.r_[-np.inf, -np.inf, -3.0, -3.0, np.full(4, -np.inf)]
    starts = winding_starts(pr, x, u, per, x_bounds=(lb, -lb), limit=100)
    assert starts and not any("q3" in s.name or "q4" in s.name for s in starts)
    assert {s.name for s in starts} == {"wind q1+", "wind q1-", "wind q2+", "wind q2-",
                                        "wind q1+ q2-", "wind q1- q2+"}


def test_a_winding_start_reaches_the_whirl_basin_of_a_4_link_reach():
    """The 90 deg reach of the 4-link arm (R = 1e-3): IPOPT from zero stops at 4.0x the best
    optimum known; from the zero start's optimum wound q3 -2 pi, q4 +2 pi it reaches it."""
    pr = _arm(4, np.pi / 2, R=1e-3)
    ocp = OptimalControl(pr)
    zero = ocp.solve(None)
    assert zero.status in OK_STATUSES and zero.cost.total > 3.5 * BEST_90
    per = periodic_states(pr, zero.x, zero.u)
    w = {s.name: s for s in winding_starts(pr, zero.x, zero.u, per, limit=100)}["wind q3- q4+"]
    res = ocp.solve((w.x, w.u))
    assert res.status in OK_STATUSES
    assert res.cost.total == pytest.approx(BEST_90, rel=1e-3)
    turned = res.x[-1, :4] - zero.x[-1, :4]
    assert abs(turned[2] + TURN) < 1.0 and abs(turned[3] - TURN) < 1.0


@pytest.mark.slow
def test_the_search_with_windings_finds_the_whirl_basin():
    """search_optimum with the winding starts alone (no random starts, no hops) names the
    winning winding and keeps its optimum; without them the zero start stays 4x above."""
    pr = _arm(4, np.pi / 2, R=1e-3)
    ocp = OptimalControl(pr)
    a = search_optimum(ocp, builtin=("zero",), windings=30)
    assert a.start.startswith("wind ") and a.result.cost.total == pytest.approx(BEST_90, rel=1e-3)
    assert sum(s.name.startswith("wind ") for s in a.starts) == 20
    b = search_optimum(ocp, builtin=("zero",))
    assert b.result.cost.total > 3.5 * BEST_90


def test_the_spec_key_sets_the_number_of_winding_starts(tmp_path):
    """``search.windings`` reaches the search (default WINDINGS; 0 turns them off; starts:
    none tries none)."""
    from hocp.optimal.windings import WINDINGS
    from hocp.optimum_runs import optimum_starts
    spec = tmp_path / "s.yaml"
    base = ("plant: {builtin: planar_manipulator, params: {n: 2}}\ntask: {h: {px: hand_x, py: hand_y}}\n"
            "horizon: {steps: 10, dt: 0.01}\nx0: [0.3, 0.9, 0, 0]\ncost: {terminal: 'px**2 + py**2'}\n")
    for ctrl, want in (("{type: optimal}", WINDINGS), ("{type: optimal, search: {windings: 0}}", 0),
                       ("{type: optimal, search: {windings: 7, random: 1}}", 7), ("{type: optimal, starts: none}", 0)):
        spec.write_text(base + f"controllers: [{ctrl}]\n")
        st = hocp.load_study(spec)
        assert optimum_starts(st.controllers[0], st, {})[2]["windings"] == want
