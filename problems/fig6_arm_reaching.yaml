name: fig6_arm_reaching
description: Figure 6 - hierarchical (y = p, y = [p; pd]) vs optimal reaching with the six-muscle human arm (Section 5.2)
study:
  type: fig6_arm_reaching
  n_targets: 8            # targets on a circle around the start hand position, 0 deg = +x, counter-clockwise
  radius: 0.15            # m
  q_start: [0.7853981633974483, 1.5707963267948966]   # (q1, q2) = (pi/4, pi/2), at rest
  rest_activation: 0.05   # x0 holds the arm at rest with the co-contraction nearest 0.05 of zero torque (a = 0 gives H B~ = 0)
  duration: 0.5           # s
  dt: 0.01                # s, Euler (eq. 16); 1/5 of the activation time constant
  s_start: 0.4            # s(t) = 1 for t > 0.4 s (eq. 60)
  r: 1.0e-5               # paper's R = r diag(PCSA [cm^2]); hocp's R_h = 2 r diag(PCSA) (running cost dt [q + 1/2 u^T R_h u])
  noise_sigma: 1.0        # 100% control-multiplicative noise, applied controls clipped to [0, 1]
  rollouts: 40            # noisy rollouts per controller and target (common random numbers)
  tuning_rollouts: 20     # training rollouts (other seeds) choosing each controller's gains for the noise
  seed: 2005
  noise_aware: true       # optimum's feedback for the noise: gains for sigma in 0, 0.5, 1, 2 and the iLQG nominal, best on training rollouts
  noise_aware_hierarchy: true   # the hierarchies' high-level gains the same way (sigma in 0, 0.5, 1, 2)
  lowlevel_p: qp          # y = p: bounded QP (eq. 7), exact; eq. 15 with hard bounds where infeasible
  lowlevel_p_pd: qp       # y = [p; pd]: the same; the implied position rows (p' = pd, eq. 52) are left out
  G_p_pd: acceleration    # G = [0; I]: v is a 2-D hand-acceleration command (eq. 51); identity: G = I (4 v)
  trajopt_max_iter: 100   # iLQR steps on v through the augmented plant (hocp.highlevel.trajopt)
  trajopt_ftol: 1.0e-3    # stop after two steps decreasing J by less than 1e-3 of J (relative)
  optimum_restarts: true  # re-solve the NLP from each hierarchy's trajectory, keep the lowest cost
  cross_starts: true      # re-optimise each hierarchy from the other's controls, keep the lower cost
  warm_start_check: true  # also optimise each hierarchy from the optimum's controls (cost_warm)
  noisy_design_floors: [] # e.g. [0.05, 0.1]: under noise also try each hierarchy designed with every command >= the floor (y_p_pd noisy gap +198% -> +140%, 2.8x the time)
  noisy_design_recruitment: [0.1] # under noise also try each hierarchy designed on a low level with the recruitment floor a_min = 0.1 (eq. 12; []: none)
  noisy_design_effort: 3  # ... with the control cost r times this (y_p_pd noisy gap +198% -> +72%, docs/reproduction.md section 5)
  plot_rollouts: 5        # noisy paths drawn per target
  figures: true
