name: ur5_reach
description: Universal Robots UR5 (example-robot-data) reaching 0.2 m in 0.5 s with the tool flange, y = tool position and velocity - the default hierarchy vs the optimum within the URDF's joint limits
plant:
  urdf: {package: example-robot-data, file: robots/ur_description/urdf/ur5_robot.urdf}   # pip install "hocp[robots]"
  joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint]
  frame: tool0
  gravity: [0, 0, -9.81]
  armature: 0.5                   # kg m^2 reflected rotor inertia per joint (not in URDF; docs/robots.md)
  # effort limits (150 / 28 N m) are the torque bounds; joint ranges and velocity limits (3.15 /
  # 3.2 rad/s) bound the optimum and the low level (one step ahead) and are checked on every result
parameters: {tx: 0.487, ty: 0.309, tz: 0.432}
targets:                          # 0.2 m from the start tool position (0.487, 0.109, 0.432) m
  - {tx: 0.487, ty: 0.309, tz: 0.432}
  - {tx: 0.487, ty: -0.091, tz: 0.432}
  - {tx: 0.487, ty: 0.109, tz: 0.632}
  - {tx: 0.287, ty: 0.109, tz: 0.432}
task:
  h: {px: tool0_x, py: tool0_y, pz: tool0_z, vx: tool0_vx, vy: tool0_vy, vz: tool0_vz}
  target: [tx, ty, tz, 0, 0, 0]
  g: "1.0e-4 * kinetic_energy"    # null-space potential (eq. 12): joint damping in the redundant directions
cost:                             # hold the target for the last 0.1 s, arrive at rest
  q: "if_else(t > 0.4, 1000, 0) * ((px - tx)**2 + (py - ty)**2 + (pz - tz)**2)"
  terminal: "0.01 * (dq_shoulder_pan_joint**2 + dq_shoulder_lift_joint**2 + dq_elbow_joint**2 + dq_wrist_1_joint**2 + dq_wrist_2_joint**2 + dq_wrist_3_joint**2)"
  R: 1.0e-5
horizon: {steps: 50, dt: 0.01}
x0: [0, -1.57, 1.57, -1.57, -1.57, 0,  0, 0, 0, 0, 0, 0]   # elbow up, tool down, at rest
controllers:
  - {type: hierarchical, label: hierarchical}   # the default design (auto) and model
  - {type: optimal, label: optimal}             # the full NLP within the URDF's limits
noise: {sigma: 0.2, rollouts: 20, seed: 13}
