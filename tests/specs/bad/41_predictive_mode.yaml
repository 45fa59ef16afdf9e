# expect: 2 task.lowlevel.predictive
plant: {builtin: point_mass}
task: {h: {pos: p}, lowlevel: {predictive: sometimes}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
