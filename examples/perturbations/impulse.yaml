# A short knock: a half-sine force pulse of 40 N peak along -x (world axes) at t = 1.0 s,
# lasting 0.05 s. F(t) = force * sin(pi (t - start_s) / duration_s) inside the pulse, so the
# force is continuous; the impulse is (2/pi) * 40 N * 0.05 s = 1.27 N s.
# Units: forces [N], times [s] of simulation time.
version: 1
max_force_n: 100.0        # global safety clip of the summed force norm [N]
profiles:
  - type: impulse
    start_s: 1.0          # pulse onset [s]
    duration_s: 0.05      # pulse length [s]
    force: [-40.0, 0.0, 0.0]  # peak force (fx, fy, fz) world axes [N]
    shape: half_sine      # or "rectangular" (constant force, jumps at both ends)
