# expect: 2 plant.B[1][0]
plant:
  states: [p, v]
  controls: [f]
  a: [v, 0]
  B: [[0], [vv]]
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
