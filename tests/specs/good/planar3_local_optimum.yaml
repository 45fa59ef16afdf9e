name: planar3_local_optimum
description: 3-link reaches whose zero-start NLP stops at local optima - 2.2x the searched optimum at 45 degrees, above the hierarchy at 180 (tests/test_yardstick.py)
plant: {builtin: planar_manipulator, params: {n: 3}}
parameters: {tx: 0.3770154, ty: 0.8029889}
targets:                          # 15 cm at 45 and 180 degrees from the start hand position (0.27095, 0.69692)
  - {tx: 0.3770154, ty: 0.8029889}
  - {tx: 0.1209494, ty: 0.6969229}
task:
  h: {px: hand_x, py: hand_y, vx: hand_vx, vy: hand_vy}
  target: [tx, ty, 0, 0]
  model: {implicit: {G: [[0, 0], [0, 0], [1, 0], [0, 1]]}}
cost:
  terminal: 10 * ((px - tx)**2 + (py - ty)**2) + 0.1 * (vx**2 + vy**2)
  R: 0.001
horizon: {steps: 100, dt: 0.005}
x0: [0.3, 0.9, 0.9, 0, 0, 0]
controllers:
  - {type: hierarchical, label: hierarchical, design: trajopt}
  - {type: optimal, label: optimal}
