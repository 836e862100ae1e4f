"""mpskills.robots."""
