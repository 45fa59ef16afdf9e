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
  start_posture: [0.7853981633974483, 2.0943951023931953]  # (pi/4, 2 pi/3): not given in the paper; hand 0.5 m from the shoulder
  iterations: 1             # fits of the Section 3.4 loop (the paper: one)
  affine: true              # fit pdd = F y + f0 + G v~ (false: the literal eq. 58 without f0)
  compute_optimum: true     # full-NLP optimum per target (IPOPT) for the gaps
  seed: 2005                # the study is deterministic; recorded only
