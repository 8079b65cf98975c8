# A strongly non-conservative DS: a spiral in the YZ plane around the attractor.
# A = -1.5 I + 5 [e_x]_x: its symmetric part -1.5 I gives the potential V_C = 0.75 |x - x*|^2
# (f_C), the skew part is the rotation f_R, whose work is paid from the energy tank.
version: 1
name: linear_rotational
ds:
  type: linear
  A: [[-1.5, 0.0, 0.0], [0.0, -1.5, -5.0], [0.0, 5.0, -1.5]]
  attractor: [0.55, 0.0, 0.35]      # [m]
controller:
  type: passive_ds
  lambdas_Ns_per_m: [20.0, 200.0, 200.0]   # [N s/m]
  tank: {capacity_J: 10.0, initial_J: 10.0}  # s_bar = s(0) = 10 J, as in the paper
orientation:
  damping_Nms_per_rad: 4.0          # the paper: rotation simply damped
start:
  position_m: [0.55, 0.25, 0.55]
