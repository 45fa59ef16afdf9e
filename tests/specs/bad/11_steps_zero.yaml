# expect: 2 horizon.steps
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 0, dt: 0.1}
x0: [0, 0]
