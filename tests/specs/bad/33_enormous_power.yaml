# expect: 2 plant.params.mass
plant: {builtin: point_mass, params: {mass: 1.0e+400}}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
