"""The backends that run a simulation's step: numpy arrays, or numba's compiled loops."""
