# expect: 2 plant.a
plant:
  states: [p, v]
  controls: [f]
  a: [v]
  B: [[0], [1]]
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
