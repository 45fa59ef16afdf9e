name: cart_pendulum
description: custom nonlinear plant written in YAML only - a pendulum on a cart, task = tip position
plant:
  states: [xc, th, dxc, dth]
  controls: [F]
  params: {M: 1.0, m: 0.3, l: 0.5, g: 9.81}
  a:
    - dxc
    - dth
    - m * sin(th) * (l * dth**2 + g * cos(th)) / (M + m * sin(th)**2)
    - (-m * l * dth**2 * cos(th) * sin(th) - (M + m) * g * sin(th)) / (l * (M + m * sin(th)**2))
  B:
    - [0]
    - [0]
    - [1 / (M + m * sin(th)**2)]
    - [-cos(th) / (l * (M + m * sin(th)**2))]
  u_lb: [-20]
  u_ub: [20]
parameters: {target: 0.4}
task:
  h: {tip: xc + l * sin(th), tipv: dxc + l * cos(th) * dth}
  target: [target, 0]
  model: point_mass
  lowlevel: {form: qp, predictive: auto}
cost:
  q: if_else(t > 0.8, 1, 0) * (tip - target)**2
  terminal: 50 * (tip - target)**2 + tipv**2
  R: 0.01
horizon: {steps: 100, dt: 0.01}
integrator: rk4
x0: [0, 0.1, 0, 0]
controllers:
  - {type: hierarchical, label: hierarchical}
noise: {sigma: 0.1, rollouts: 5, seed: 3}
