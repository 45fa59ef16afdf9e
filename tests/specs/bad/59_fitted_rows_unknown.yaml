# expect: 2 controllers[1].model.fitted.rows
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
controllers:
  - {type: hierarchical, label: a}
  - {type: hierarchical, label: b, model: {fitted: {v_tilde: [f], data: a, rows: [vel], base: integrator}}}
