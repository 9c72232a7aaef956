"""Policies acting from observations: the paper's controller and the classical baselines, and
the privileged oracle (:class:`OraclePolicy`, which reads ``env.privileged()``)."""

from formation_env.policies.oracle import OraclePolicy  # noqa: F401
from formation_env.policies.reference import *  # noqa: F403
