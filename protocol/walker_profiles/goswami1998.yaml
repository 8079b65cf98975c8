# The compass-gait biped of Goswami, Thuilot & Espiau, "A Study of the Passive Gait of a
# Compass-Like Biped Robot: Symmetry and Chaos", International Journal of Robotics Research
# 1998: its walker. Two rigid legs of length l = a + b joined at a frictionless
# hip; a point mass at the hip and one on each leg, at a from the foot (b from the hip).
version: 1
name: goswami1998
source: >-
  A. Goswami, B. Thuilot, B. Espiau, "A Study of the Passive Gait of a Compass-Like Biped Robot:
  Symmetry and Chaos", International Journal of Robotics Research, 1998: its walker, m_H = 10
  kg, m = 5 kg, a = b = 0.5 m, on slopes given in degrees
hip_mass_kg: 10.0
leg_mass_kg: 5.0
a_m: 0.5
b_m: 0.5
gravity_m_per_s2: 9.81
slope_deg: 3.0
