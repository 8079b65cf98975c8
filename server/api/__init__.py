"""The REST API of the service (`pds api`): tasks, robots, perturbation sessions, metrics."""
