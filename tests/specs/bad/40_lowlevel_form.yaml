# expect: 2 task.lowlevel.form
plant: {builtin: point_mass}
task: {h: {pos: p}, lowlevel: {form: magic}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
