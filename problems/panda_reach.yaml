name: panda_reach
description: Franka Panda (example-robot-data) reaching 0.2 m in 0.5 s with the hand, y = hand position and velocity - the default hierarchy vs the optimum within the URDF's joint limits
plant:
  urdf: {package: example-robot-data, file: robots/panda_description/urdf/panda.urdf}   # pip install "hocp[robots]"
  joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  frame: panda_hand_tcp           # the prismatic fingers are not listed: held fixed (docs/plants.md)
  gravity: [0, 0, -9.81]
  armature: 0.5                   # kg m^2 reflected rotor inertia per joint (not in URDF; docs/robots.md)
  # effort limits (87 / 12 N m) are the torque bounds; joint ranges and velocity limits (2.175 /
  # 2.61 rad/s) bound the optimum and are checked on every result (limits_exceeded)
parameters: {tx: 0.307, ty: 0.2, tz: 0.487}
targets:                          # 0.2 m from the start hand position (0.307, 0, 0.487) m
  - {tx: 0.307, ty: 0.2, tz: 0.487}
  - {tx: 0.307, ty: -0.2, tz: 0.487}
  - {tx: 0.307, ty: 0.0, tz: 0.687}
  - {tx: 0.507, ty: 0.0, tz: 0.487}
task:
  h: {px: panda_hand_tcp_x, py: panda_hand_tcp_y, pz: panda_hand_tcp_z,
      vx: panda_hand_tcp_vx, vy: panda_hand_tcp_vy, vz: panda_hand_tcp_vz}
  target: [tx, ty, tz, 0, 0, 0]
  # no model named: the implicit model (eq. 37) on the velocity rows, v = hand acceleration
  g: "1.0e-4 * kinetic_energy"    # null-space potential (eq. 12): joint damping in the redundant directions
cost:                             # hold the target for the last 0.1 s, arrive at rest
  q: "if_else(t > 0.4, 1000, 0) * ((px - tx)**2 + (py - ty)**2 + (pz - tz)**2)"
  terminal: "0.01 * (dq_panda_joint1**2 + dq_panda_joint2**2 + dq_panda_joint3**2 + dq_panda_joint4**2 + dq_panda_joint5**2 + dq_panda_joint6**2 + dq_panda_joint7**2)"
  R: 1.0e-5
horizon: {steps: 50, dt: 0.01}    # 0.5 s, Euler (eq. 16)
x0: [0, -0.785, 0, -2.356, 0, 1.571, 0.785,  0, 0, 0, 0, 0, 0, 0]   # the Panda's ready pose, at rest
controllers:
  - {type: hierarchical, label: hierarchical}   # the default design (auto) and model
  - {type: optimal, label: optimal}             # the full NLP within the URDF's limits
noise: {sigma: 0.2, rollouts: 20, seed: 13}
