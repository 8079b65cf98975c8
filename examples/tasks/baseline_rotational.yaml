# The paper's controller B on the same spiral DS as linear_rotational.yaml: the DS is
# integrated open loop from the start into a reference x_d(t), tracked by an impedance
# controller K = 100 N/m. Under a push the reference runs on, and the audit shows the energy
# the impedance controller generates.
version: 1
name: baseline_rotational
ds:
  type: linear
  A: [[-1.5, 0.0, 0.0], [0.0, -1.5, -5.0], [0.0, 5.0, -1.5]]
  attractor: [0.55, 0.0, 0.35]
controller:
  type: baseline_impedance
  stiffness_N_per_m: 100.0
  damping_Ns_per_m: 20.0
orientation:
  damping_Nms_per_rad: 4.0
start:
  position_m: [0.55, 0.25, 0.55]
