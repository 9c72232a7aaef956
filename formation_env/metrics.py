"""Moved to :mod:`formation_env.analysis.metrics` (this path stays one release)."""

from formation_env._moved import alias

alias(__name__, "formation_env.analysis.metrics")
