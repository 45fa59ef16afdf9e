# expect: 2 horizon.dt
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 10, dt: -0.1}
x0: [0, 0]
