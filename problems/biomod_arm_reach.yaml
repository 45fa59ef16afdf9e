name: biomod_arm_reach
description: six-muscle arm from a bioMod file (biorbd Hill-DeGroote muscles) reaching 15 cm - hierarchy (y = [p; pd]) vs optimum, like Figure 6
plant:
  biomod: models/arm6.bioMod      # skeleton of Section 5.2, straight-line muscle paths (docs/plants.md)
  tau: 0.05                       # s, activation time constant: ad = (u - a) / tau
  damping: [[0.05, 0.025], [0.025, 0.05]]   # N m s/rad joint viscosity (the paper's model)
  markers: [hand]                 # signals hand_x, hand_y, hand_z, hand_vx, hand_vy, hand_vz
parameters: {tx: 0.1288, ty: 0.4455}
targets:                          # 15 cm from the start hand position (-0.0212, 0.4455) at 0, 90, 180, 270 deg
  - {tx: 0.1288, ty: 0.4455}
  - {tx: -0.0212, ty: 0.5955}
  - {tx: -0.1712, ty: 0.4455}
  - {tx: -0.0212, ty: 0.2955}
task:
  h: {px: hand_x, py: hand_y, vx: hand_vx, vy: hand_vy}
  target: [tx, ty, null, null]   # eq. 60 asks for the position only: the velocities have no target
  tolerance: 0.1                  # the unreached check: with r = 1e-3 the optimum of eq. 60 itself ends 9 mm
                                  # (6% of the 15 cm reach) from the 180 deg target; 10% (15 mm) is a reach
  model: {implicit: {G: [[0, 0], [0, 0], [1, 0], [0, 1]]}}   # eq. 37, v = hand acceleration (as fig6_arm_reaching)
  lowlevel: {form: qp}            # bounded QP (eq. 7) on the velocity rows (the implied p' = pd rows are left
                                  # out, eq. 52), with the recruitment potential (eq. 12) of activation plants
cost:                             # eq. 60: s(t) |p - p*|^2 + u^T R u, R = r diag(PCSA cm^2)
  q: "if_else(t > 0.4, 1, 0) * ((px - tx)**2 + (py - ty)**2)"
  # hocp's R_h = 2 r PCSA with r = 1e-3, 100 x the fig6 study's 1e-5: biorbd's muscles are linear in the
  # activation (Virtual Muscle's A(a, l) ~ a^2.1 at small a), so with r = 1e-5 the optimum uses
  # excitations below 0.1 and the control cost is negligible (docs/plants.md)
  R: [4.4e-2, 2.4e-2, 3.6e-2, 2.8e-2, 1.0e-2, 2.0e-2]
horizon: {steps: 50, dt: 0.01}    # 0.5 s, Euler
x0: [0.7853981633974483, 1.5707963267948966, 0, 0, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01]
# (pi/4, pi/2), at rest, activations at the low level's recruitment floor a_min = 0.01 (its potential
# -log a needs a > 0; the passive plus 1% active joint torques are 0.22 / 0.07 N m)
controllers:
  - type: hierarchical            # v optimised through the augmented plant (hocp.highlevel.trajopt)
    label: hier_implicit
    design: trajopt
    trajopt: {max_iter: 60, ftol: 1.0e-4, cost_scale: 1.0e-5}   # tolerances relative to the cost's ~1e-5 scale
  - {type: optimal, label: optimal, init: hier_implicit}     # full NLP (IPOPT) + TVLQR, started from the hierarchy
  - {type: optimal, label: optimal_zero, init: zero}         # the same from u = 0: a check on the local optimum
noise: {sigma: 0.5, rollouts: 20, seed: 6}
