# expect: 2 plant.u_ub
plant:
  states: [p, v]
  controls: [f]
  a: [v, 0]
  B: [[0], [1]]
  u_ub: [1, 2]
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
