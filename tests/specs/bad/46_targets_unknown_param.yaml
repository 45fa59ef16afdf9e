# expect: 2 targets[1].goal
plant: {builtin: point_mass}
parameters: {target: 1.0}
targets: [{target: 1.0}, {goal: 2.0}]
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
