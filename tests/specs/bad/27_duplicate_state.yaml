# expect: 2 plant
plant:
  states: [p, p]
  controls: [f]
  a: [0, 0]
  B: [[0], [1]]
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
