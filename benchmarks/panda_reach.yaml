name: panda_reach
description: Panda reaching 0.2 m in 0.5 s, y = [p; pd], no armature (the issue 20 measurement of joint speeds under the hierarchy; benchmarks/state_limits.py)
plant:
  urdf: {package: example-robot-data, file: robots/panda_description/urdf/panda.urdf}
  joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  frame: panda_hand_tcp
  gravity: [0, 0, -9.81]
  armature: 0.0
parameters: {tx: 0.307, ty: 0.2, tz: 0.487}
targets:
  - {tx: 0.307, ty: 0.2, tz: 0.487}
  - {tx: 0.307, ty: -0.2, tz: 0.487}
  - {tx: 0.507, ty: 0.0, tz: 0.487}
task:
  h: {px: panda_hand_tcp_x, py: panda_hand_tcp_y, pz: panda_hand_tcp_z, vx: panda_hand_tcp_vx, vy: panda_hand_tcp_vy, vz: panda_hand_tcp_vz}
  target: [tx, ty, tz, 0, 0, 0]
  model: point_mass
  lowlevel: {form: qp, predictive: never}
  g: "1.0e-4 * kinetic_energy"
cost:
  q: "if_else(t > 0.4, 1000, 0) * ((px - tx)**2 + (py - ty)**2 + (pz - tz)**2)"
  R: 1.0e-5
horizon: {steps: 50, dt: 0.01}
x0: [0, -0.785, 0, -2.356, 0, 1.571, 0.785, 0, 0, 0, 0, 0, 0, 0]
controllers:
  - {type: hierarchical, label: hier_lq, design: lq}
  - {type: hierarchical, label: hier_trajopt, design: trajopt, trajopt: {max_iter: 30}}
noise: {sigma: 0.2, rollouts: 10, seed: 13}
