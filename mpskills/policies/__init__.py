"""mpskills.policies."""
