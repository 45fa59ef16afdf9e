# expect: 2 cost.R
plant: {builtin: point_mass}
task: {h: {pos: p}}
cost: {R: -1}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
