# expect: 2 task.model
plant: {builtin: point_mass}
task: {h: {pos: p}, model: point_mass}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
