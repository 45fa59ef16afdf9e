name: fig5_adaptation
description: Figure 5 - adapting the high-level dynamics of a 2-link arm reaching under gravity (Section 5.1, eq. 57-59)
study:
  type: fig5_adaptation
  steps: 500                # T = 500 time steps ...
  dt: 0.001                 # ... of 1 ms: 0.5 s movements (Euler, eq. 16)
  w: 1.0e-4                 # eq. 57: |p(T) - p*|^2 + w dt sum |tau|^2  (hocp: terminal cost, R = 2 w)
  gravity: 9.81             # m/s^2 along -y (downward in the figure)
  targets: 8                # equally spaced directions, 0 = +x
  target_distance: 0.3      # m from the start hand position
  start_posture: [0.7853981633974483, 1.9198621771937625]  # (pi/4, 11 pi/18 = 110 deg): not given in the paper; hand 0.574 m
                            # from the shoulder; the elbow angle nearest hocp's earlier 120 deg (5 deg steps) that keeps
                            # all eight targets inside the joint ranges (120 deg puts the 270 deg target at 154 deg elbow flexion)
  iterations: 1             # fits of the Section 3.4 loop (the paper: one)
  affine: true              # fit pdd = F y + f0 + G v~ (false: the literal eq. 58 without f0)
  compute_optimum: true     # full-NLP optimum per target (IPOPT) for the gaps
  joint_limits: true        # the NLP keeps shoulder and elbow inside the AAOS ranges (docs/plants.md)
  optimum_random_starts: 4  # seeded random NLP starts per target, besides the zero start ...
  optimum_hierarchy_starts: true  # ... and the trivial and adapted trajectories; the lowest cost wins
  seed: 2005                # seeds the random starts (the rest of the study is deterministic)
