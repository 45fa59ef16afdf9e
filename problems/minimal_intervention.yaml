name: minimal_intervention
description: Figure 2 - two states, task x1 + x2 = target, control-multiplicative noise (minimal intervention)
plant:
  builtin: redundant_sum          # x_i' = -decay x_i + gain u_i
  params: {decay: 0.0, gain: 1.0}
parameters:
  target: 1.0                     # the task's T
task:
  h: {s: x1 + x2}                 # y = x1 + x2
  target: [target]
  model: integrator               # y' = v; exact here (condition 35 holds: H a = 0)
  lowlevel: {form: explicit, predictive: auto}
cost:
  terminal: 100 * (s - target)**2
  R: 1.0
horizon: {steps: 100, dt: 0.01}
x0: [0.8, -0.4]
controllers:
  - {type: hierarchical, label: hierarchical}
  - type: state_lq                # drive both states to T/2 (the gray circle of Figure 2)
    label: drive_to_half
    x_target: [0.5, 0.5]
    Q: [[0, 0], [0, 0]]
    QN: [[200, 0], [0, 200]]
  - {type: optimal, label: optimal, noise_aware: false}
noise: {sigma: 1.0, rollouts: 400, seed: 1}
analysis: {ucm: true}
