"""Fixtures shared by the test files."""

import pytest

# The paper's line through zones A, B, C at 2 m/s (10 s), every task shared by two robots:
# a leader-choice problem small enough for training smoke tests.
FAST_LEADER_TOML = """
extends = "paper"
name = "fast_shared"
[path]
speed = 2.0
[[robots]]
name = "red"
skills = ["survey", "sampling"]
[[robots]]
name = "green"
skills = ["sampling", "manipulation"]
[[robots]]
name = "pink"
skills = ["manipulation", "survey"]
"""


@pytest.fixture
def fast_shared_scenario(tmp_path):
    """Path of a TOML file with :data:`FAST_LEADER_TOML`."""
    path = tmp_path / "fast_shared.toml"
    path.write_text(FAST_LEADER_TOML)
    return path
