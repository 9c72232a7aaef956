"""Moved to :mod:`formation_env.core.safety` (this path stays one release)."""

from formation_env._moved import alias

alias(__name__, "formation_env.core.safety")
