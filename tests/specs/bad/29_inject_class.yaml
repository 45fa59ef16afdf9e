# expect: 2 task.h.pos
plant: {builtin: point_mass}
task: {h: {pos: "().__class__.__bases__[0]"}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
