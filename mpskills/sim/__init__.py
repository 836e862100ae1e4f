"""mpskills.sim."""
