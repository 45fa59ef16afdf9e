# expect: 2 task.model.prescribed.G[0][0]
plant: {builtin: point_mass}
task:
  h: {pos: p}
  model: {prescribed: {f: [0], G: [[v]]}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
