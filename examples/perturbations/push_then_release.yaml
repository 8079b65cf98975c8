# A steady 15 N push along +y (world axes) on the end effector from t = 1.0 s to t = 2.5 s,
# then nothing: the force switches on and off as a step (it jumps at both ends).
# Units: forces [N], times [s] of simulation time.
version: 1
max_force_n: 100.0        # global safety clip of the summed force norm [N]
profiles:
  - type: step
    start_s: 1.0          # switch on [s]
    end_s: 2.5            # switch off [s]; zero from here on
    force: [0.0, 15.0, 0.0]   # (fx, fy, fz) world axes [N]
