"""mpskills.control."""
