name: manipulator_fit_trajopt
description: 2-link arm with gravity - trivial LQ, fitted high level (eq. 58), implicit trajopt (eq. 37), optimum
plant: {builtin: planar_manipulator, params: {n: 2, gravity: 9.81}}
parameters: {tx: 0.55, ty: 0.45}
task:
  h: {px: hand_x, py: hand_y, vx: hand_vx, vy: hand_vy}
  target: [tx, ty, 0, 0]
  model: point_mass
cost:
  terminal: 10 * ((px - tx)**2 + (py - ty)**2) + 0.1 * (vx**2 + vy**2)
  R: 0.0002
horizon: {steps: 100, dt: 0.005}
x0: [0.7853981633974483, 2.0943951023931953, 0, 0]

controllers:
  - {type: hierarchical, label: trivial, R_v: [[0.0002, 0], [0, 0.0002]]}
  - type: hierarchical
    label: adapted
    model: {fitted: {v_tilde: [tau1, tau2], rows: [vx, vy], base: point_mass, data: trivial, source: noisy}}
  - type: hierarchical
    label: implicit
    model: {implicit: {G: [[0, 0], [0, 0], [1, 0], [0, 1]]}}   # eq. 37 with v = hand acceleration
    design: trajopt
    trajopt: {max_iter: 30}
  - type: hierarchical
    label: implicit_ilqg            # the same, with gains designed for the noise below (iLQG)
    model: {implicit: {G: [[0, 0], [0, 0], [1, 0], [0, 1]]}}
    design: trajopt
    trajopt: {max_iter: 30}
    noise_aware: true
  - {type: optimal, label: optimal, init: implicit, noise_aware: true,
     search: {random: 0, hops: 0}}    # the built-in starts and the other controllers only: a quick test spec
# The optimal path folds the elbow through q2 = pi (2.09 -> 4.72 rad), where J is singular: the
# y = [p; pd] hierarchies' low level u = M J^-1 v is ill-conditioned there, and under noise some
# rollouts swing far off (at 50% noise 1-3 of 200 diverged); the optimum's TVLQR does not.
noise: {sigma: 0.3, rollouts: 20, seed: 0}
