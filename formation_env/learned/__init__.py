"""Learned policies that use the privileged headroom (docs/learning.md).

* :mod:`formation_env.learned.adaptation`: an RMA-style adaptation module (Kumar et al. 2021)
  that estimates each robot's payload and its unmodelled wheel torque (friction minus floor
  disturbance) from its own observation-action history, and the student policy that feeds
  those estimates to the privileged oracle's controller instead of the true values.

Numpy only at run time: the weights are plain arrays (``.npz``), loaded without pickle.
"""

from formation_env.learned.adaptation import (
    AdaptationModule,
    AdaptivePolicy,
    History,
    load_adaptive_policy,
)

__all__ = ["AdaptationModule", "AdaptivePolicy", "History", "load_adaptive_policy"]
