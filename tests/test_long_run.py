"""Long-run stability (benchmarks/long_run.py): finite state, wrapped angles, flat memory.
The short versions run in CI; the full million env-steps is marked slow (``pytest -m slow``)."""

import numpy as np
import pytest

from benchmarks import long_run


def test_short_batched_run_is_finite_wrapped_and_flat():
    figures = long_run.batched_run(env_steps=20_000, num_envs=100)
    assert figures["env_steps"] == 20_000 and figures["episodes"] > 50  # many autoresets
    assert figures["finite"]
    assert figures["max_abs_heading"] <= np.pi
    assert figures["memory_growth_bytes"] < long_run.MEMORY_SLACK


def test_short_rendered_run_keeps_memory_flat():
    figures = long_run.rendered_run(steps=300)
    assert figures["frame_shape"][2] == 3
    assert figures["memory_growth_bytes"] < long_run.MEMORY_SLACK


@pytest.mark.slow
def test_million_env_steps():
    assert long_run.main(["--env-steps", "1000000", "--num-envs", "1000"]) == 0
