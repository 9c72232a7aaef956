"""Policies acting from observations: the paper's controller and the classical baselines
(:mod:`.reference`), the privileged oracle (:class:`OraclePolicy`, which reads
``env.privileged()``) and the zoo by name (:func:`make_policy`)."""

from formation_env.policies.oracle import OraclePolicy  # noqa: F401
from formation_env.policies.reference import *  # noqa: F403
from formation_env.policies.zoo import PRIVILEGED, make_policy  # noqa: F401
