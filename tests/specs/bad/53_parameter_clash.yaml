# expect: 2 plant.params
plant: {builtin: point_mass}
parameters: {mass: 3.0}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
