# expect: 2 task.model.prescribed.f
plant: {builtin: point_mass}
task:
  h: {pos: p}
  model: {prescribed: {f: [0, 0], G: [[1]]}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
