"""cobot."""
