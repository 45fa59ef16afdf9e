# expect: 2 controllers[1].model.fitted.base
plant: {builtin: point_mass}
task: {h: {pos: p, vel: v}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
controllers:
  - hierarchical
  - {type: hierarchical, label: fit, model: {fitted: {v_tilde: [f], data: hierarchical, base: {point_mass: 1}}}}
