name: ur5_reach
description: UR5 reaching 0.2 m in 0.5 s, y = [p; pd], no armature (the issue 20 measurement; benchmarks/state_limits.py)
plant:
  urdf: {package: example-robot-data, file: robots/ur_description/urdf/ur5_robot.urdf}
  joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint]
  frame: tool0
  gravity: [0, 0, -9.81]
  armature: 0.0
parameters: {tx: 0.487, ty: 0.309, tz: 0.432}
targets:
  - {tx: 0.487, ty: 0.309, tz: 0.432}
  - {tx: 0.487, ty: -0.091, tz: 0.432}
  - {tx: 0.687, ty: 0.109, tz: 0.432}
task:
  h: {px: tool0_x, py: tool0_y, pz: tool0_z, vx: tool0_vx, vy: tool0_vy, vz: tool0_vz}
  target: [tx, ty, tz, 0, 0, 0]
  model: point_mass
  lowlevel: {form: qp, predictive: never}
  g: "1.0e-4 * kinetic_energy"
cost:
  q: "if_else(t > 0.4, 1000, 0) * ((px - tx)**2 + (py - ty)**2 + (pz - tz)**2)"
  R: 1.0e-5
horizon: {steps: 50, dt: 0.01}
x0: [0, -1.57, 1.57, -1.57, -1.57, 0, 0, 0, 0, 0, 0, 0]
controllers:
  - {type: hierarchical, label: hier_lq, design: lq}
  - {type: hierarchical, label: hier_trajopt, design: trajopt, trajopt: {max_iter: 30}}
noise: {sigma: 0.2, rollouts: 10, seed: 13}
