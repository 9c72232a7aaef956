"""Old module paths, kept one release: each is an alias of the module it moved to."""

import importlib
import sys


def alias(old: str, new: str) -> None:
    """Make ``import old`` give the module ``new`` itself (not a copy), so attributes set on
    either are seen by both."""
    sys.modules[old] = importlib.import_module(new)
