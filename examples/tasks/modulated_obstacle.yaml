# A straight-line reach modulated around a spherical obstacle (Khansari & Billard's
# modulation, f = E D E^-1 f_0): the integral curves flow around the sphere of 6 cm radius that
# sits on the straight path from the start to the attractor.
# The conservative part is chosen from the modulated field's Jacobian at the attractor (auto),
# where the modulation is almost the identity; the detour around the obstacle is f_R, paid
# from the tank.
version: 1
name: modulated_obstacle
ds:
  type: modulated
  base:
    type: linear
    A: [[-1.5, 0.0, 0.0], [0.0, -1.5, 0.0], [0.0, 0.0, -1.5]]
    attractor: [0.55, 0.0, 0.35]
  modulations:
    - type: ellipsoid_obstacle
      center: [0.55, 0.12, 0.45]      # [m], on the line from the start to the attractor
      semi_axes: [0.06, 0.06, 0.06]   # a sphere [m]
      rho: 1.0                        # reactivity (>= 1)
controller:
  type: passive_ds
  lambdas_Ns_per_m: [30.0, 200.0, 200.0]
  tank: {capacity_J: 10.0, initial_J: 10.0}
start:
  position_m: [0.55, 0.25, 0.55]
