# A virtual hand grasps the end effector at t = 1.0 s and walks slowly along +y at 5 cm/s,
# pulling it with a spring-damper, then lets go at t = 4.0 s:
#   F = K (p_hand(t) - x) - D xdot, clipped to max_force in norm,
#   p_hand(t) = hand_start + hand_velocity (t - start_s).
# The force jumps at the grasp unless hand_start is where the end effector is at start_s
# (set it to your task's end-effector position), and drops to zero at release.
# Units: positions [m], velocities [m/s], K [N/m], D [N s/m], forces [N], times [s].
version: 1
max_force_n: 100.0        # global safety clip of the summed force norm [N]
profiles:
  - type: hand_spring
    start_s: 1.0          # grasp [s]
    end_s: 4.0            # release [s]
    stiffness: 200.0      # K [N/m]
    damping: 10.0         # D [N s/m], on the end-effector velocity
    hand_start: [0.5, 0.0, 0.5]     # hand point at start_s, world axes [m]
    hand_velocity: [0.0, 0.05, 0.0] # constant hand velocity, world axes [m/s]
    max_force: 25.0       # norm limit of this profile's force [N]
