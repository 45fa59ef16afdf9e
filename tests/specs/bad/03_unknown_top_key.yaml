# expect: 2 horizn
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizn: {steps: 10, dt: 0.1}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
