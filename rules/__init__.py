"""rules: fault rules and their alert lifecycle (CONTRACT section 7, thesis ch. 7)."""
