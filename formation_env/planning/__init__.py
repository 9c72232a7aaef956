"""Planned re-formation: the profiles and the planner (numpy), one source for both backends."""
