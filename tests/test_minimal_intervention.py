"""Figure 2 / Section 2.1: minimal intervention on the redundant sum task x1 + x2 = T."""
import numpy as np

import hocp
from conftest import redundant_sum_problem


def _controllers(prob):
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(prob.task))
    hier = hocp.design_reduced_lq(ll)
    T = prob.p[prob.plant.sym.params.index("target")]
    half = hocp.design_state_lq(prob, Q=np.zeros((2, 2)), QN=200 * np.eye(2), x_target=[T / 2, T / 2],
                                label="drive_to_half")
    return hier, half


def test_hierarchical_variance_is_larger_along_redundant_direction():
    prob = redundant_sum_problem()
    hier, half = _controllers(prob)
    ro = hocp.simulate(prob, hier, sigma=1.0, rollouts=400, rng=np.random.default_rng(3))
    var = hocp.ucm_variance(ro, np.array([[1.0, 1.0]]))
    # at the end of the movement, and on average over it
    assert var["redundant"][-1] > 5 * var["task"][-1]
    assert var["redundant"][1:].mean() > var["task"][1:].mean()
    # direct check of the two directions, independent of ucm_variance
    xf = ro.x[:, -1, :]
    assert np.var(xf[:, 0] - xf[:, 1]) > 5 * np.var(xf[:, 0] + xf[:, 1])


def test_hierarchical_uses_less_energy_than_driving_both_to_half():
    prob = redundant_sum_problem()
    hier, half = _controllers(prob)
    det_h, det_half = hocp.simulate(prob, hier), hocp.simulate(prob, half)
    assert det_h.cost_control[0] < det_half.cost_control[0]
    # both reach the task: x1 + x2 close to T
    assert abs(det_h.y[0, -1, 0] - 1.0) < 0.01 and abs(det_half.y[0, -1, 0] - 1.0) < 0.01
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    noisy_h = hocp.simulate(prob, hier, sigma=1.0, rollouts=200, rng=rng1)
    noisy_half = hocp.simulate(prob, half, sigma=1.0, rollouts=200, rng=rng2)
    assert noisy_h.cost_control.mean() < noisy_half.cost_control.mean()
    # and the hierarchical command is u = [v, v] / 2: the controls are equal (Section 2.1)
    np.testing.assert_allclose(det_h.u[0, :, 0], det_h.u[0, :, 1], atol=1e-12)


def test_reduced_lq_matches_closed_form_for_exact_model():
    """With condition 35 exact (H a = f(y)), the hierarchy's y trajectory is the LQ optimum
    of the scalar system y+ = y + dt v with cost 1/2 dt R_v v^2 summed + w (y_N - T)^2;
    here R_v = G^T (H B R^-1 B^T H^T)^-1 G = 1/2. Closed form for the scalar finite-horizon
    LQ: the deterministic control is constant, v = (T - y0) / (N dt + R_v/(2 w dt) * dt)..."""
    prob = redundant_sum_problem(steps=50)
    hier, _ = _controllers(prob)
    ro = hocp.simulate(prob, hier)
    w, dt, N, Rv = 100.0, prob.dt, prob.steps, 0.5
    y0, T = 0.4, 1.0
    # minimise sum_k 1/2 dt Rv v_k^2 + w (y0 + dt sum v_k - T)^2 -> all v_k equal:
    #   dt Rv v = 2 w dt (T - y0 - N dt v)  =>  v = 2 w (T - y0) / (Rv + 2 w N dt)
    v = 2 * w * (T - y0) / (Rv + 2 * w * N * dt)
    np.testing.assert_allclose(np.diff(ro.y[0, :, 0]) / dt, v, rtol=1e-10)
