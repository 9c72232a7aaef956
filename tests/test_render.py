"""Rendering: PettingZoo's render_test, what a frame shows, bounded trails, lazy pygame."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import render_test

import formation_env
from formation_env.analysis import render
from formation_env.envs.parallel import env, parallel_env

ROOT = Path(__file__).resolve().parents[1]
RED, GREEN, PINK = (214, 39, 40), (44, 160, 44), (227, 119, 194)  # paper.toml colours


def zero_actions(e):
    return {a: np.zeros(2, np.float32) for a in e.agents}


@pytest.mark.parametrize("scenario", formation_env.builtin_scenarios())
def test_pettingzoo_render_test(scenario):
    render_test(lambda render_mode: env(scenario, render_mode=render_mode))


def test_rgb_frame_shows_robots_zones_and_leader():
    e = parallel_env("paper", render_mode="rgb_array")
    e.reset(seed=0)
    frame = e.render()
    renderer = e.unwrapped._renderer
    width, height = renderer.size
    assert frame.shape == (height, width, 3) and frame.dtype == np.uint8
    assert frame.flags["C_CONTIGUOUS"]
    # robot bodies are discs around the axle midpoints (0.8 m behind P), in the robots'
    # colours; sample 0.25 m beside the midpoint, clear of the heading marker and of the
    # formation centre's cross at (-5, 0)
    bodies = {"red": ([-4.6, -0.25], RED), "green": ([-6.1, 1.75], GREEN),
              "pink": ([-6.1, -2.25], PINK)}
    for xy, rgb in bodies.values():
        col, row = renderer.to_pixels(xy)
        np.testing.assert_array_equal(frame[row, col], rgb)
    # y is up: green (y = +2) is drawn above pink (y = -2)
    assert renderer.to_pixels([0, 2])[1] < renderer.to_pixels([0, -2])[1]
    # zone C is shaded in its specialist's (pink) colour, blended towards white
    col, row = renderer.to_pixels([15.0, -5.0])
    np.testing.assert_array_equal(frame[row, col], render._blend(PINK, render.ZONE_TINT))
    # the leader (red, in zone A) wears the gold ring just outside its body
    radius = round(0.55 * renderer.scale)
    col, row = renderer.to_pixels([-4.8, 0.0])
    ring = frame[row, col - radius - 9:col - radius - 2]  # behind it, clear of the heading
    assert (ring == render.LEADER_RING).all(-1).any()
    assert not (frame[renderer.to_pixels([-6.3, 2.0])[1]] == render.LEADER_RING).all(-1).any()


def test_frames_follow_the_episode():
    e = parallel_env("paper", render_mode="rgb_array")
    obs, _ = e.reset(seed=0)
    first = e.render()
    assert np.array_equal(first, e.render())  # drawing does not change the state
    policy = formation_env.ReferencePolicy(e)
    for _ in range(250):  # past the switch to zone B, where green leads
        obs, *_ = e.step(policy(obs))
    later = e.render()
    assert not np.array_equal(first, later)
    renderer = e.unwrapped._renderer
    x, y, theta = e.unwrapped.sim.state[0, 1, :3]
    beside = np.array([x, y]) - 0.8 * np.array([np.cos(theta), np.sin(theta)]) \
        + 0.25 * np.array([-np.sin(theta), np.cos(theta)])  # beside green's axle midpoint
    col, row = renderer.to_pixels(beside)
    np.testing.assert_array_equal(later[row, col], GREEN)


def test_trails_are_bounded(monkeypatch):
    monkeypatch.setattr(render, "TRAIL_LENGTH", 50)
    e = parallel_env("paper", render_mode="rgb_array", terminate_on_collision=False)
    e.reset(seed=0)
    trails = e.unwrapped._renderer.trails
    assert [len(t) for t in trails] == [1, 1, 1]  # the start pose
    steps = 0
    while e.agents and steps < render.TRAIL_LENGTH + 20:
        e.step(zero_actions(e))
        steps += 1
    assert steps == render.TRAIL_LENGTH + 20
    assert all(len(t) == min(steps + 1, render.TRAIL_LENGTH) for t in trails)
    np.testing.assert_array_equal(trails[0][-1], e.unwrapped.sim.state[0, 0, :2])
    e.reset(seed=0)
    assert [len(t) for t in trails] == [1, 1, 1]


def test_human_mode_draws_every_step_and_returns_none():
    e = parallel_env("paper", render_mode="human")
    e.reset(seed=0)
    renderer = e.unwrapped._renderer
    assert renderer._window is not None  # reset drew the first frame
    assert e.render() is None
    e.step(zero_actions(e))
    e.close()
    assert renderer._window is None


def test_no_renderer_without_render_mode():
    e = parallel_env("paper")
    e.reset(seed=0)
    e.step(zero_actions(e))
    assert e.unwrapped._renderer is None
    with pytest.warns(UserWarning, match="render_mode"):
        assert e.render() is None


def test_bad_colour_falls_back_to_grey():
    base = formation_env.load_scenario("paper")
    robots = [dict(name=r.name, color=r.color, skills=list(r.skills)) for r in base.robots]
    robots[0]["color"] = "no-such-colour"
    e = parallel_env("paper", render_mode="rgb_array", robots=robots)
    e.reset(seed=0)
    frame = e.render()
    col, row = e.unwrapped._renderer.to_pixels([-4.6, -0.25])
    np.testing.assert_array_equal(frame[row, col], render.FALLBACK_COLOR)


def test_bad_render_mode():
    with pytest.raises(ValueError, match="render_mode"):
        render.Renderer(formation_env.load_scenario("paper"), "ansi")


LAZY_IMPORT_CHECK = """
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import formation_env
assert "pygame" not in sys.modules, "import formation_env loaded pygame"
e = formation_env.parallel_env("paper")
obs, _ = e.reset(seed=0)
for _ in range(5):
    obs, *_ = e.step(formation_env.ReferencePolicy(e)(obs))
assert "pygame" not in sys.modules, "render_mode=None loaded pygame"
for heavy in ("matplotlib", "torch", "stable_baselines3"):
    assert heavy not in sys.modules, heavy
e = formation_env.parallel_env("paper", render_mode="rgb_array")
e.reset(seed=0)
assert "pygame" not in sys.modules, "creating a rendering env loaded pygame"
e.render()
assert "pygame" in sys.modules
print("ok")
"""


def test_pygame_is_loaded_only_when_drawing():
    out = subprocess.run([sys.executable, "-c", LAZY_IMPORT_CHECK, str(ROOT)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_rendering_emits_no_warnings():
    e = parallel_env("paper", render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        e.reset(seed=0)
        e.step(zero_actions(e))
        e.render()
        e.close()
