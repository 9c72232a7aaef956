"""The numba backend: compiled loops over the formulas of ``formation_env.core``.

Caching: numba's cache of a function is invalidated by changes to its own file only, not to
the files of the functions it calls.  Every cached compiled function that calls a formula
module is therefore a closure over :data:`FORMULAS`, one digest of the sources of every module
any of them compiles in (:data:`FORMULA_SOURCES`), which is part of numba's cache key;
``tests/test_kernels.py`` checks that each one is and that the list covers what it calls.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parents[2]  # formation_env/
# every module a compiled function of step.py, segments.py, planner.py or barrier.py calls
# (barrier.py calls none: its own file keys its cache)
FORMULA_SOURCES = ("core/ops.py", "core/robot.py", "core/control.py", "core/formation.py",
                   "core/geometry.py", "core/measures.py", "core/spec.py", "planning/reform.py",
                   "backends/numba/step.py")
FORMULAS = int.from_bytes(hashlib.sha256(b"".join(
    (_PACKAGE / name).read_bytes() for name in FORMULA_SOURCES)).digest()[:7], "little")
