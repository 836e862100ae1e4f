"""mpskills.primitives."""
