"""deploy: what it takes to run piezowatch on a fleet (config examples, service units)."""
