# expect: 2 controllers[0].trajopt.max_iters
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
controllers: [{type: hierarchical, design: trajopt, trajopt: {max_iters: 5}}]
