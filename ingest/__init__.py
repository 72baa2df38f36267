"""ingest: IV frames from zenoh and MCAP, decoded, checked and ordered per actuator (CONTRACT sections 2, 3, 5)."""
