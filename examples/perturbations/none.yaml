# No perturbation: the robot runs undisturbed.
# An empty profile list is the explicit "nothing" (a blank file is rejected as likely truncated).
version: 1
profiles: []
