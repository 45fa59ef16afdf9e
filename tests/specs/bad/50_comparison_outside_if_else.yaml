# expect: 2 cost.q
plant: {builtin: point_mass}
task: {h: {pos: p}}
cost: {q: "(t > 0.4) * pos**2"}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
