"""Policies acting from observations: the paper's controller and the classical baselines."""

from formation_env.policies.reference import *  # noqa: F403
