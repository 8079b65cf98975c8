# Polishing: a circle of 10 cm on the table of `--scene table`, pressed at 10 N.
# Run:  pds sim examples/tasks/polish_table.yaml --scene table --seconds 8 --out runs/polish
# The surface is where the controlled point meets the table: its top (0.20 m) raised by the
# tool's 2 cm radius. The force is a live setpoint (docs/contact.md); the tank is the task's
# energy budget (friction takes ~0.1 W of it at 10 N).
name: polish-table
ds:
  type: limit_cycle
  center: [0.6, 0.0, 0.22]
  axis: [0, 0, 1]
  radius_m: 0.10
  speed_m_per_s: 0.10
controller:
  type: passive_ds
  lambdas_Ns_per_m: [100, 200, 200]
  tank: {capacity_J: 4.0, initial_J: 3.0}
contact:
  surface: {point_m: [0.6, 0.0, 0.22], normal: [0, 0, 1]}
  force_N: 10
  approach_rate_per_s: 3.0
start:
  position_m: [0.6, -0.1, 0.28]
