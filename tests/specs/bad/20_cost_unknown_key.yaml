# expect: 2 cost.Q
plant: {builtin: point_mass}
task: {h: {pos: p}}
cost: {Q: 1}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
