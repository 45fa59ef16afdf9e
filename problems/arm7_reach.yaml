name: arm7_reach
description: 7-DOF arm (iiwa-like URDF) reaching in 3-D, y = hand position and velocity - hierarchy (bounded torques) vs optimum, uncontrolled manifold
plant:
  urdf: models/arm7.urdf          # relative to this file; parameters and sources in docs/plants.md
  joints: [j1, j2, j3, j4, j5, j6, j7]
  frame: ee                       # the tool flange: signals ee_x, ee_y, ee_z, ee_vx, ee_vy, ee_vz
  gravity: [0, 0, -9.81]
  armature: 0.5                   # kg m^2 reflected rotor inertia per joint (not in URDF; see docs/plants.md)
  # damping, torque limits (+-320 ... +-40 N m) and joint ranges come from the URDF; the ranges
  # and velocity limits are the optimum's state bounds and the hierarchy's low level keeps them
  # one step ahead (task.lowlevel.state_bounds; joint_limits: false turns both off)
parameters: {tx: 0.577, ty: 0.2, tz: 0.404}
targets:                          # 0.2 m from the start hand position (0.577, 0, 0.404)
  - {tx: 0.577, ty: 0.2, tz: 0.404}
  - {tx: 0.577, ty: -0.2, tz: 0.404}
  - {tx: 0.577, ty: 0.0, tz: 0.604}
  - {tx: 0.377, ty: 0.0, tz: 0.404}
task:
  h: {px: ee_x, py: ee_y, pz: ee_z, vx: ee_vx, vy: ee_vy, vz: ee_vz}   # 6 outputs, 14 states: 4 redundant joints
  target: [tx, ty, tz, null, null, null]   # the velocities are outputs (fed back) the cost leaves free at the end
  model: point_mass               # v = hand acceleration (eq. 51)
  lowlevel: {form: qp, predictive: never}   # the bounded QP (eq. 7) with the URDF's torque limits and (state_bounds:
                                  # auto, the default) its joint ranges and velocity limits as one-step-ahead rows
                                  # (docs/spec.md); H B has full rank on the velocity rows, the position rows hold
                                  # by eq. 47 (eq. 52)
  g: "1.0e-4 * kinetic_energy"    # null-space potential (eq. 12): d = B^T grad g = 1e-4 qd, joint damping
                                  # in the redundant directions (without it the null space drifts and spins)
cost:                             # eq. 60 with torques: hold the target for the last 0.1 s
  q: "if_else(t > 0.4, 1000, 0) * ((px - tx)**2 + (py - ty)**2 + (pz - tz)**2)"
  R: 1.0e-5
horizon: {steps: 50, dt: 0.01}    # 0.5 s, Euler (eq. 16)
x0: [0, 0.5, 0, -1.6, 0, 0.8, 0,  0, 0, 0, 0, 0, 0, 0]   # at rest, elbow bent
controllers:
  - {type: hierarchical, label: hier_lq, design: lq}        # reduced LQ on the point mass (eq. 59)
  - {type: hierarchical, label: hier_trajopt, design: trajopt, trajopt: {max_iter: 30}}
  - type: optimal                 # full NLP (IPOPT) + TVLQR feedback under the hierarchy's constraints: the
    label: optimal_limits         # torque limits and the URDF's joint ranges and velocity limits; the reference
    init: hier_trajopt            # of every gap
  - type: optimal                 # the same without state bounds (what the limits cost)
    label: optimal
    init: hier_trajopt
    x_lb: -1.0e+6
    x_ub: 1.0e+6
noise: {sigma: 0.2, rollouts: 20, seed: 13}
analysis: {ucm: true}
