# expect: 2 noise.sigma
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
noise: {sigma: -0.1}
