"""Scenarios: the typed schema and its loader (:mod:`.schema`), generated missions
(:mod:`.generate`) and the built-in files (``files/``)."""

from formation_env.scenario.schema import *  # noqa: F403
