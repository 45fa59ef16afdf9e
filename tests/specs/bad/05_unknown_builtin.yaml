# expect: 2 plant.builtin
plant: {builtin: rocket}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
