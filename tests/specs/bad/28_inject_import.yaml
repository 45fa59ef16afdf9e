# expect: 2 plant.a[0]
plant:
  states: [p, v]
  controls: [f]
  a: ["__import__('os').system('touch /tmp/hocp_pwned')", 0]
  B: [[0], [1]]
task: {h: {pos: p}}
horizon: {steps: 10, dt: 0.1}
x0: [0, 0]
