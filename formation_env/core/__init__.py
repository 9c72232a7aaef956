"""The formulas (per element, both backends), the scenario-independent rules and the one
simulation that holds state."""
