"""mpskills.learning."""
