name: point_mass
description: Section 3.2 - point mass, y = p (dynamic compatibility via B~, H B~ = dt/2) vs y = [p; pd] vs the optimum
plant:
  builtin: point_mass             # x = [p; v], v' = f / mass
  params: {mass: 1.0}
parameters:
  target: 1.0
task:
  h: {pos: p}                     # y = p: H B = 0, so the low level uses a~, B~ (auto)
  target: [target]
  model: integrator               # y' = v: v is a desired velocity
  lowlevel: {form: explicit, predictive: auto}
cost:
  terminal: 100 * (pos - target)**2
  R: 0.01
horizon: {steps: 100, dt: 0.01}
x0: [0.0, 0.0]
controllers:
  # y = p. R_v prices the velocity command; the default (eq. 34 at x0) prices a velocity
  # *change* made within one step, R / (dt/2)^2, far too high for y = p. Note the internal
  # dynamics: the predictive step matches the mean velocity over a step, so the velocity
  # itself oscillates around the command - y = p is a poor choice here, as Section 5.2 finds.
  - {type: hierarchical, label: hier_p, design: lq, R_v: [[1.0]]}   # the paper's reduced LQ (eq. 59)
  # y = [p; pd] with pdd = v (eq. 51): here the hierarchy is exact (no redundancy)
  - type: hierarchical
    label: hier_p_pd
    design: lq
    task: {h: {pos: p, vel: v}, model: point_mass}
  - {type: optimal, label: optimal, init: hier_p_pd}
noise: {sigma: 0.1, rollouts: 100, seed: 0}
