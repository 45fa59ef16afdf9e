"""Figure 6's designs for the noise (``noisy_design_recruitment``, ``noisy_design_effort``, and the
co-contraction floors of ``noisy_design_floors``, opt-in and unused by the bundled spec: its
test is marked slow): a file of its own so that the parallel test run can place it beside
tests/studies/test_fig6.py."""
import numpy as np
import pytest

import hocp
from hocp.studies import STUDIES, fig6

SMALL = {"n_targets": 1, "dt": 0.025, "rollouts": 4, "noise_aware": False}


def _options(**kw):
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    o.update(kw)
    return o


@pytest.mark.slow
def test_noisy_design_floors_extend_the_noise_candidates_only():
    """``noisy_design_floors``: the floored setup raises the commands' lower bound and nothing
    else (its dynamics equal the plant's at random points), and the study with a floor has the
    same deterministic rollouts, bit for bit, as without one, while its noisy controller is the
    lowest training cost among the candidates of both nominals (the floored ones named
    floor_F/...); a step of the floored low level never commands below the floor."""
    o = _options(**{**SMALL, "trajopt_max_iter": 5, "tuning_rollouts": 4, "warm_start_check": False,
                    "cross_starts": False, "optimum_restarts": False, "figures": False})
    setup = fig6.reaching_setup(o)
    low = fig6.floored(setup, 0.05)
    pl, plf = setup["plant"], low["plant"]
    assert np.all(plf.u_lb == 0.05) and np.all(plf.u_ub == pl.u_ub)
    rng = np.random.default_rng(3)
    for _ in range(3):
        x, u = rng.uniform(0.1, 1.0, pl.n_x), rng.uniform(0, 1, pl.n_u)
        np.testing.assert_array_equal(np.array(plf.f(x, u, plf.sym.param_vector())),
                                      np.array(pl.f(x, u, pl.sym.param_vector())))
    of = {**o, "noisy_design_floors": [0.1]}
    sv = fig6.build_solvers(of, setup)                     # one build serves both runs
    floor = fig6.reach_target(of, 0, setup, sv)
    base = fig6.reach_target(o, 0, setup, {**sv, "floors": {}})
    sf, svf = sv["floors"][0.1]
    ll = svf["lowlevel"]["y_p_pd"].bind(fig6._problem(sf, "y_p_pd", sf["targets"][0]))
    for v in rng.normal(0, 2.0, (5, 2)):         # every command of a floored design is such a step
        assert ll.step(v, sf["x0"]).u.min() >= 0.1 - 1e-9
    for c in fig6.HIERARCHIES:
        assert floor.runs[c].cost == base.runs[c].cost
        np.testing.assert_array_equal(floor.runs[c].u, base.runs[c].u)
        costs = floor.hier[c].tuning["mean_cost"]
        own = {k: v for k, v in costs.items() if "/" not in k}
        assert own == base.hier[c].tuning["mean_cost"]
        assert any(k.startswith("floor_0.1/") for k in costs)
        assert floor.hier[c].tuning["chosen"] == min(costs, key=costs.get)
    # a floored nominal won somewhere: the deterministic rollouts above did not just coincide
    assert any(floor.hier[c].tuning["chosen"].startswith("floor_") for c in fig6.HIERARCHIES)
    with pytest.raises(hocp.SpecError, match="noisy_design_floors"):
        STUDIES["fig6_arm_reaching"].validate({**o, "noisy_design_floors": [0.0]})


def test_noisy_design_recruitment_extends_the_noise_candidates_only():
    """``noisy_design_recruitment``: each hierarchy is designed again on a low level whose
    recruitment potential holds a_min (eq. 12) instead of 0.01; its nominal differs from the
    design's, its gains join the noise candidates (named recruitment_A/...) and the choice is
    the lowest training cost, while the deterministic rollouts stay bit for bit those without."""
    o = _options(**{**SMALL, "trajopt_max_iter": 5, "tuning_rollouts": 4, "warm_start_check": False,
                    "cross_starts": False, "optimum_restarts": False, "figures": False})
    setup = fig6.reaching_setup(o)
    orc = {**o, "noisy_design_recruitment": [0.1]}
    sv = fig6.build_solvers(orc, setup)
    assert sv["floors"] == {} and list(sv["recruitment"]) == [0.1]
    _, svr = sv["recruitment"][0.1]
    with_rc = fig6.reach_target(orc, 0, setup, sv)
    base = fig6.reach_target(o, 0, setup, {**sv, "recruitment": {}})
    for c in fig6.HIERARCHIES:
        assert svr["lowlevel"][c].recruitment == 0.1 and sv["lowlevel"][c].recruitment == 0.01
        assert with_rc.runs[c].cost == base.runs[c].cost
        np.testing.assert_array_equal(with_rc.runs[c].u, base.runs[c].u)
        costs = with_rc.hier[c].tuning["mean_cost"]
        own = base.hier[c].tuning["mean_cost"]
        extra = {k: v for k, v in costs.items() if k.startswith("recruitment_0.1/")}
        assert extra and set(costs) == set(own) | set(extra)
        assert all(costs[k] == own[k] for k in own)          # the design's own candidates unchanged
        assert with_rc.hier[c].tuning["chosen"] == min(costs, key=costs.get)
        # its own nominal: a design on the a_min = 0.1 low level is not the design's
        d = fig6._designs(svr, setup, setup["targets"][0], orc)[c]
        assert np.abs(d.res.u - base.hier[c].res.u).max() > 1e-3
        assert not set(extra.values()) & set(own.values())
    with pytest.raises(hocp.SpecError, match="noisy_design_recruitment"):
        STUDIES["fig6_arm_reaching"].validate({**o, "noisy_design_recruitment": [1.0]})


def test_noisy_design_effort_scales_only_the_recruitment_designs_control_cost():
    """``noisy_design_effort``: the recruitment designs' reach is the same reach (start, targets,
    dynamics, state cost) with the control-cost weight r times the effort; effort 1 uses the
    study's own setup object; the value is checked at validation."""
    o = _options(**{**SMALL, "noisy_design_recruitment": [0.1], "figures": False})
    setup = fig6.reaching_setup(o)
    same = fig6.build_solvers(o, setup)["recruitment"][0.1][0]
    assert same is setup
    sr = fig6.build_solvers({**o, "noisy_design_effort": 3.0}, setup)["recruitment"][0.1][0]
    np.testing.assert_array_equal(sr["targets"], setup["targets"])
    np.testing.assert_array_equal(sr["x0"], setup["x0"])
    x, p = setup["x0"], setup["plant"].sym.param_vector()
    R = np.diag(np.array(setup["cost"].R(x, p), float))
    Rr = np.diag(np.array(sr["cost"].R(x, p), float))
    np.testing.assert_allclose(Rr, 3.0 * R, rtol=1e-15)
    np.testing.assert_allclose(R, 2 * o["r"] * setup["pcsa"], rtol=1e-15)
    for bad in (0.5, 101.0):
        with pytest.raises(hocp.SpecError, match="noisy_design_effort"):
            STUDIES["fig6_arm_reaching"].validate({**o, "noisy_design_effort": bad})
