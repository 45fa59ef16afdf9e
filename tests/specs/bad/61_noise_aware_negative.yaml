# expect: 2 controllers[0].noise_aware
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
controllers: [{type: hierarchical, design: trajopt, noise_aware: -0.5}]
