"""The numba backend: compiled loops over the formulas of ``formation_env.core``."""
