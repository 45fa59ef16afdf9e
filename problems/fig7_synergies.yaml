name: fig7_synergies
description: Figure 7 - synergies of the optimal and hierarchical tracking controllers of the telescopic arm (Section 5.3)
study:
  type: fig7_synergies
  dt: 0.01                # Euler step; the paper gives none (docs/plants.md, telescopic_arm: 0.01 s gives the same structure)
  R: 1.0e-5               # control cost u^T R u; Q = H^T H, H = [1, 1, 0, 0, 0, 0, 0, 0, -1]
  horizon: 5.0            # s of noisy simulation, Figure 7(c, d)
  noise_sigma: 1.0        # 100% control-multiplicative noise u (1 + eps)
  rollouts: 20
  seed: 2005
  target_start: 0.4       # m; the hand's passive rest position (q1 = q2 = 0.2)
  target_sigma: 0.1       # m / sqrt(s); diffusion of the Brownian target p*
  target_smoothing: 0.1   # s; s.d. of the Gaussian kernel smoothing the Brownian path (0: raw)
  gain_method: scalar_lq  # high-level g: scalar LQ on y' = v with r_v = K^T R K (or min_cost)
  cost_targets: 16        # target realisations averaged in expected_cost (and by gain_method min_cost)
  riccati_tol: 1.0e-12    # relative gain change at which the Riccati iteration stops
  dt_sweep: [0.005, 0.02] # extra time steps at which the singular values of L° are reported
  plot_rollouts: 5
