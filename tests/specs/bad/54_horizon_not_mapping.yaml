# expect: 2 horizon
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: 10
x0: [0, 0]
