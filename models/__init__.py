"""models: per-window features and the estimators built on them (DOMAIN.md, thesis ch. 3-6)."""
