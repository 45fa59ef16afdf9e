name: point_mass_custom
description: the builtin point mass written as a custom plant
plant:
  states: [p, v]
  controls: [f]
  params: {mass: 1.0}
  a: [v, 0]
  B: [[0], [1 / mass]]
parameters: {target: 1.0}
task:
  h: {pos: p}
  target: [target]
  model: integrator
  lowlevel: {form: explicit, predictive: auto}
cost:
  terminal: 100 * (pos - target)**2
  R: 0.01
horizon: {steps: 100, dt: 0.01}
x0: [0.0, 0.0]
controllers:
  - {type: hierarchical, label: hierarchical, design: lq, R_v: [[1.0]]}
noise: {sigma: 0.1, rollouts: 20, seed: 0}
