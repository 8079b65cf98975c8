# A hand-made LPV-DS (Figueroa & Billard): f(x) = sum_k gamma_k(x) A_k (x - x*), with Gaussian
# weights gamma_k. Far from the attractor (component 0) the motion first rises and turns; near
# it (component 1) it is a plain contraction. Each A_k has a negative definite symmetric part,
# so V = |x - x*|^2 is a common Lyapunov function and the mixture converges.
# The potential is chosen explicitly: V_C = 1/2 e^T P e with P = 1.5 I [1/s].
version: 1
name: lpv_two_phase
ds:
  type: lpv
  priors: [0.5, 0.5]
  means: [[0.55, 0.2, 0.5], [0.55, 0.05, 0.38]]                 # [m]
  covariances:                                                  # [m^2]
    - [[0.004, 0.0, 0.0], [0.0, 0.004, 0.0], [0.0, 0.0, 0.004]]
    - [[0.003, 0.0, 0.0], [0.0, 0.003, 0.0], [0.0, 0.0, 0.003]]
  A:                                                            # [1/s]
    - [[-1.5, 0.0, 0.0], [0.0, -1.5, -2.0], [0.0, 2.0, -1.5]]
    - [[-2.0, 0.0, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, -2.0]]
  attractor: [0.55, 0.0, 0.35]
  potential: {type: quadratic, P: [[1.5, 0.0, 0.0], [0.0, 1.5, 0.0], [0.0, 0.0, 1.5]]}
controller:
  type: passive_ds
  lambdas_Ns_per_m: [25.0, 150.0, 150.0]
  tank: {capacity_J: 10.0, initial_J: 10.0}
start:
  position_m: [0.55, 0.25, 0.55]
