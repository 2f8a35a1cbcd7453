"""Fault injection and fuzzing of the controller (issue 13)."""
