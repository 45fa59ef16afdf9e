# expect: 2 cost.terminal
plant: {builtin: point_mass}
task: {h: {pos: p}, model: integrator}
cost: {terminal: "pos**2 + v**2"}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
controllers: [{type: hierarchical, design: lq}]   # the reduced LQ needs the costs on y (design: auto does not)
