name: fig4_manipulators
description: Figure 4 - energy and noise sensitivity of five methods on planar manipulators, n = 2..10
study:
  type: fig4_manipulators
  ns: [2, 3, 4, 5, 6, 7, 8, 9, 10]   # links; equal uniform cylinders, straight-pose scaling (docs/plants.md)
  samples: 50000                      # q ~ U[-pi, pi], qd ~ U[-1, 1], pdd* ~ U[-10, 10]
  noise_sigma: 0.1                    # tau_actual = (1 + 0.1 eps) tau
  delta: 0.01                         # velocity step of the kinematic methods
  jdot: compensate                    # aim the step at J qd + delta (pdd* - Jdot qd) (docs/reproduction.md)
  seed: 2005
