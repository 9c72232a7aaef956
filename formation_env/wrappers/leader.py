"""Moved to :mod:`formation_env.envs.leader_choice` (this path stays one release)."""

from formation_env._moved import alias

alias(__name__, "formation_env.envs.leader_choice")
