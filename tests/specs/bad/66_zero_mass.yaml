# expect: 2 plant
plant: {builtin: point_mass, params: {mass: 0}}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
