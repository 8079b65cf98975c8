# A straight-line reaching motion: f(x) = A (x - x*), A = -1.5 I [1/s].
# A is symmetric negative definite, so the whole DS is conservative (f_R = 0):
# V_C = 0.75 |x - x*|^2 and the tank only collects what the damping dissipates.
version: 1
name: linear_conservative
ds:
  type: linear
  A: [[-1.5, 0.0, 0.0], [0.0, -1.5, 0.0], [0.0, 0.0, -1.5]]
  attractor: [0.55, 0.0, 0.35]      # [m], world frame
controller:
  type: passive_ds
  lambdas_Ns_per_m: [20.0, 200.0, 200.0]   # the paper's lambda_1, lambda_2, lambda_3
  tank: {capacity_J: 10.0, initial_J: 10.0}
start:
  position_m: [0.55, 0.25, 0.55]    # reached by IK from the home posture
