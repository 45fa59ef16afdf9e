"""Result objects plot their named signals."""
import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402

import hocp  # noqa: E402
from conftest import redundant_sum_problem  # noqa: E402


def test_rollouts_plot_and_named_signals():
    prob = redundant_sum_problem()
    ctrl = hocp.design_reduced_lq(hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task)))
    ro = hocp.simulate(prob, ctrl, sigma=0.5, rollouts=5, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(ro.signal("x1"), ro.x[:, :, 0])
    np.testing.assert_array_equal(ro.signal("u2"), ro.u[:, :, 1])
    np.testing.assert_allclose(ro.signal("s"), ro.x[:, :, 0] + ro.x[:, :, 1], atol=1e-12)
    fig = hocp.plot_rollouts(ro)
    assert [a.get_ylabel() for a in fig.axes] == ["s (spec units)", "u1 (spec units)", "u2 (spec units)"]
    assert fig.axes[-1].get_xlabel() == "time (s)"
    fig = hocp.plot_rollouts(ro, signals=["x1"])
    assert len(fig.axes) == 1 and len(fig.axes[0].lines) == 1
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), ro.x[:, :, 0].mean(axis=0))
    res = hocp.OptimalControl(prob).solve()
    assert len(res.plot().axes) == 2
    s = ro.summary()
    np.testing.assert_allclose(s["cost_total"], s["cost_state"] + s["cost_control"] + s["cost_terminal"])
