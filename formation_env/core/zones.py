"""Split into :mod:`formation_env.core.geometry` (zones, zone detection) and
:mod:`formation_env.core.leadership` (leader rules, slot assignment); this module re-exports
both, one release."""

from formation_env.core.geometry import *  # noqa: F403
from formation_env.core.geometry import NO_ZONE  # noqa: F401
from formation_env.core.leadership import *  # noqa: F403
from formation_env.core.leadership import (  # noqa: F401
    LEADER_RULES,
    REFORM_TIE,
    REFORM_TOLERANCE,
    SLOT_RULES,
)
