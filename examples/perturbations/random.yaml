# A seeded, smooth random push from t = 0.5 s to t = 3.5 s: per axis a sum of sinusoids below
# 2 Hz with phases/amplitudes drawn from seed 7, faded in and out over 0.25 s, scaled so its
# largest norm is 20 N. The same seed always gives the same force; change seed for another one.
# Units: forces [N], frequencies [Hz], times [s] of simulation time.
version: 1
max_force_n: 100.0        # global safety clip of the summed force norm [N]
profiles:
  - type: random
    start_s: 0.5          # window start [s]
    end_s: 3.5            # window end [s]
    seed: 7               # integer >= 0 selecting the realisation
    max_force: 20.0       # peak force norm [N]
    bandwidth_hz: 2.0     # highest frequency in the force [Hz]
    fade_s: 0.25          # raised-cosine fade-in/out at each end [s] (0 = hard edges)
