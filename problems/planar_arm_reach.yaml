name: planar_arm_reach
description: a user-written redundant arm - planar 4-link arm (no gravity) reaching 15 cm in 8 directions, y = [p; pd], the default hierarchical design vs the optimum
plant: {builtin: planar_manipulator, params: {n: 4}}   # 1 m, 1 kg, four equal links (docs/plants.md)
parameters: {tx: 0.43571, ty: 0.73489}
targets:                          # 15 cm from the start hand position (0.28571, 0.73489) m
  - {tx: 0.43571, ty: 0.73489}
  - {tx: 0.39178, ty: 0.84095}
  - {tx: 0.28571, ty: 0.88489}
  - {tx: 0.17964, ty: 0.84095}
  - {tx: 0.13571, ty: 0.73489}
  - {tx: 0.17964, ty: 0.62882}
  - {tx: 0.28571, ty: 0.58489}
  - {tx: 0.39178, ty: 0.62882}
task:
  h: {px: hand_x, py: hand_y, vx: hand_vx, vy: hand_vy}   # 4 outputs, 8 states: two redundant joints
  target: [tx, ty, 0, 0]
  model: {implicit: {G: [[0, 0], [0, 0], [1, 0], [0, 1]]}}   # eq. 37, v = hand acceleration
cost:
  terminal: 10 * ((px - tx)**2 + (py - ty)**2) + 0.1 * (vx**2 + vy**2)
  R: 0.0002
horizon: {steps: 100, dt: 0.005}  # 0.5 s, Euler (eq. 16)
x0: [0.3, 0.6, 0.6, 0.6, 0, 0, 0, 0]   # relative joint angles (rad), at rest
controllers:
  - {type: hierarchical, label: hierarchical, design: trajopt}   # every option at its default
  - {type: optimal, label: optimal}                              # IPOPT from zero + TVLQR feedback
noise: {sigma: 0.2, rollouts: 20, seed: 4}
