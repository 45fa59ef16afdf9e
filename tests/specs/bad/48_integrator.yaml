# expect: 2 integrator
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
integrator: leapfrog
x0: [0, 0]
