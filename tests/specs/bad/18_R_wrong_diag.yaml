# expect: 2 cost.R
plant: {builtin: redundant_sum}
task: {h: {s: x1 + x2}}
cost: {R: [1, 2, 3]}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
