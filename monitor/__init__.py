"""monitor: the per-actuator pipeline, forensics, the live service and its CLI."""
