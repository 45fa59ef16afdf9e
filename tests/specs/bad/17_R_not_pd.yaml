# expect: 2 cost.R
plant:
  states: [a, b]
  controls: [u1, u2]
  a: [0, 0]
  B: [[1, 0], [0, 1]]
task: {h: {s: a + b}}
cost: {R: [[1, 2], [2, 1]]}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
