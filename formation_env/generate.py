"""Moved to :mod:`formation_env.scenario.generate` (this path stays one release)."""

from formation_env._moved import alias

alias(__name__, "formation_env.scenario.generate")
