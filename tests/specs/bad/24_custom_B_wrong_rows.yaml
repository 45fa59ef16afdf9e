# expect: 2 plant.B
plant:
  states: [p, v]
  controls: [f]
  a: [v, 0]
  B: [[1]]
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
