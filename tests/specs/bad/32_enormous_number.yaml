# expect: 2 cost.terminal
plant: {builtin: point_mass}
task: {h: {pos: p}}
cost: {terminal: "1e999 * pos"}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
