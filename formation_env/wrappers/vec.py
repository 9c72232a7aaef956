"""Moved to :mod:`formation_env.adapters.sb3` (this path stays one release)."""

from formation_env._moved import alias

alias(__name__, "formation_env.adapters.sb3")
