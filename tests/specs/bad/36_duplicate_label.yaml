# expect: 2 controllers[1].label
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
controllers: [{type: hierarchical, label: a}, {type: state_lq, label: a}]
