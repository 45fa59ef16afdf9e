name: point_mass
description: Section 3.2 - point mass with y = p, dynamic compatibility through the predictive B~ (H B~ = dt/2)
plant:
  builtin: point_mass             # x = [p; v], v' = f / mass
  params: {mass: 1.0}
parameters:
  target: 1.0
task:
  h: {pos: p}
  target: [target]
  model: integrator               # y' = v (y = p, v is a desired velocity)
  lowlevel: {form: explicit, predictive: auto}   # auto -> predictive, since H B = 0
cost:
  terminal: 100 * (pos - target)**2
  R: 0.01
horizon: {steps: 100, dt: 0.01}
x0: [0.0, 0.0]
controllers:
  # R_v prices the high-level velocity command. The default (eq. 34 at x0) prices a velocity
  # *change* made within one step, G^T (H B~ R^-1 B~^T H^T)^-1 G = R / (dt/2)^2, which is
  # far too expensive for y = p and makes the reach fall short; 1.0 reaches the target.
  - {type: hierarchical, label: hierarchical, R_v: [[1.0]]}
noise: {sigma: 0.1, rollouts: 100, seed: 0}
