# A trapezoidal downward push (-z, world axes): rises linearly from 0 to 10 N over 0.5 s
# starting at t = 1.0 s, holds 10 N for 1.0 s, falls back to 0 over 0.5 s (zero from 3.0 s).
# The force is continuous in time.
# Units: forces [N], times [s] of simulation time.
version: 1
max_force_n: 100.0        # global safety clip of the summed force norm [N]
profiles:
  - type: ramp
    start_s: 1.0          # start of the rise [s]
    rise_s: 0.5           # rise time [s]
    hold_s: 1.0           # time at full force [s]
    fall_s: 0.5           # fall time [s]
    force: [0.0, 0.0, -10.0]  # plateau force (fx, fy, fz) world axes [N]
