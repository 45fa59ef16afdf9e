# expect: 2 controllers[0].search.windings
plant: {builtin: point_mass}
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
controllers: [{type: optimal, search: {windings: 201}}]
