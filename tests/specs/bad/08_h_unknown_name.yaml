# expect: 2 task.h.pos
plant: {builtin: point_mass}
task: {h: {pos: pp}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
