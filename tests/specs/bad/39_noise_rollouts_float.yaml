# expect: 2 noise.rollouts
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
noise: {sigma: 0.1, rollouts: 2.5}
