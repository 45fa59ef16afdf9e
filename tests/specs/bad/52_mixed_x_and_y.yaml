# expect: 2 cost.terminal
plant: {builtin: point_mass}
task: {h: {pos: p}}
cost: {terminal: "pos**2 + v**2"}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
