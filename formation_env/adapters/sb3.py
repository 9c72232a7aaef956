"""``ResidualVecEnv``: the residual wrapper on a stable-baselines3 ``VecEnv`` of robot slots.

Each slot of the wrapped VecEnv is one robot with the formation observation layout (as in
:func:`formation_env.make_sb3_vec_env`, one slot per (env, robot), for parameter sharing).  The
wrapper appends the same features and composes the same action as
:class:`formation_env.wrappers.ResidualParallelEnv` (see ``residual.py``), slot by slot; feature
state is reset for the slots whose episode ended, and ``infos[i]["terminal_observation"]`` gets
the augmented terminal observation.  Importing this module imports stable-baselines3.

The class is built by :func:`formation_env.wrappers.residual.vec_env_class` (so that
``ResidualWrapper`` needs no import of this module: no import circle).
"""

from __future__ import annotations

from formation_env.wrappers.residual import vec_env_class

ResidualVecEnv = vec_env_class()
