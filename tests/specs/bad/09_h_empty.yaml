# expect: 2 task.h
plant: {builtin: point_mass}
task: {h: {}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
