# expect: 2 targets
plant: {builtin: point_mass}
parameters: {target: 1.0}
targets: []
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
