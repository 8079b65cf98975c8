# A virtual hand grasps the end effector at its start point (the start of the example tasks,
# [0.55, 0.25, 0.55] m) at t = 0 and holds it there for 3 s with a stiff spring-damper, then
# lets go:
#   F = K (p_hand(t) - x) - D xdot, clipped to max_force in norm,
#   p_hand(t) = hand_start + hand_velocity (t - start_s).
# The passive-DS controller waits and then follows its DS from where it was held; the baseline
# (examples/tasks/baseline_rotational.yaml) lets its open-loop reference run on meanwhile, so
# its spring is wound up at release, and the energy audit shows the energy that generated.
# The force jumps at the grasp unless hand_start is where the end effector is at start_s.
# Units: positions [m], velocities [m/s], K [N/m], D [N s/m], forces [N], times [s].
version: 1
max_force_n: 100.0        # global safety clip of the summed force norm [N]
profiles:
  - type: hand_spring
    start_s: 0.0          # grasp [s]
    end_s: 3.0            # release [s]
    stiffness: 1000.0     # K [N/m]
    damping: 30.0         # D [N s/m], on the end-effector velocity
    hand_start: [0.55, 0.25, 0.55]  # hand point at start_s, world axes [m]
    hand_velocity: [0.0, 0.0, 0.0]  # the hand holds still [m/s]
    max_force: 60.0       # norm limit of this profile's force [N]
