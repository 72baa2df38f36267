"""models.sim: the physical actuator simulator that is the project's test bench (DOMAIN.md)."""
