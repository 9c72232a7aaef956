"""A missing optional dependency is a one-line error naming the extra to install."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import formation_env
from formation_env import extras
from training import checkpoints, evaluate

ROOT = Path(__file__).resolve().parents[1]


def test_render_mode_without_pygame_names_the_render_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)  # import pygame now fails
    with pytest.raises(extras.MissingExtraError) as err:
        formation_env.parallel_env("paper", render_mode="rgb_array")
    assert str(err.value) == ("render_mode='rgb_array' needs pygame, which is not installed: "
                              "pip install 'formation-env[render]'")
    assert isinstance(err.value, ModuleNotFoundError)  # still what callers may catch
    formation_env.parallel_env("paper")  # no render mode, no pygame needed


def test_evaluate_without_stable_baselines3_is_one_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    monkeypatch.setattr(sys, "argv", ["evaluate.py"])
    code = checkpoints.run_cli(evaluate.main, [str(ROOT / "training" / "models" / "residual"),
                                               "--episodes", "1", "--quiet",
                                               "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    assert err == ("error: evaluate.py needs stable_baselines3, which is not installed: "
                   "pip install 'formation-env[train]'\n")


def test_train_rllib_without_ray_is_one_line():
    try:
        import ray  # noqa: F401
        pytest.skip("ray is installed here")
    except ModuleNotFoundError:
        pass
    proc = subprocess.run([sys.executable, str(ROOT / "training" / "train_rllib.py")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        "error: train_rllib.py needs ray, which is not installed: pip install torch==2.13.0 "
        "(the CPU build) first, then pip install 'formation-env[rllib]' in its own venv "
        "(docs/scaling.md)"]


def test_every_extra_named_exists_in_pyproject():
    tomllib = pytest.importorskip("tomllib")
    extras_declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    assert set(extras.EXTRAS.values()) <= set(extras_declared)


# --- evaluation tables: a crash never ranks above a completed episode ----------------------------


def _summary(completed, ret):
    cell = lambda m: dict(mean=m, ci95=0.0, min=m, max=m, n=1)  # noqa: E731
    return {k: cell(v) for k, v in dict(completed=completed, formation_error=0.5,
                                         tracking_error=0.3, min_separation=1.0,
                                         collisions=float(1 - completed), **{"return": ret})
            .items()}


def test_table_ranks_completed_before_a_higher_return_crash():
    """The RLlib table's case: a crash at step 24 (return -1474) against the reference's
    completed episode (-1554)."""
    table = evaluate.format_table({"crashed": _summary(0.0, -1474.0),
                                   "reference": _summary(1.0, -1554.0)},
                                  evaluate.RESIDUAL_METRICS)
    rows = [line.split("|")[1].strip() for line in table.splitlines()[2:]]
    assert rows == ["reference", "crashed"]
    assert table.splitlines()[0].startswith("| policy | completed |")


def test_a_crashed_episode_is_not_completed():
    from formation_env import policies
    from formation_env.scenario import load_scenario, to_raw

    sc = load_scenario("paper")
    row, = evaluate.control_rows(sc, policies.ReferencePolicy(sc), [0], max_cycles=50)
    assert row["completed"] == 1.0 and row["steps"] == 50

    # two robots started on top of each other collide at the first step
    robots = to_raw(sc)["robots"]
    for r, start in zip(robots, [[0, 0, 0], [0.1, 0, 0], [3, 3, 0]]):
        r["start"] = start
    crashed = load_scenario("paper", robots=robots)
    row, = evaluate.control_rows(crashed, policies.ReferencePolicy(crashed), [0])
    assert row["completed"] == 0.0 and row["collisions"] == 1 and row["steps"] == 1


def test_video_without_ffmpeg_writes_a_gif_and_says_how_to_get_mp4(tmp_path, monkeypatch,
                                                                    capsys):
    from baselines import scripted
    from formation_env.analysis import plotting

    monkeypatch.setattr(plotting, "mp4_available", lambda: False)
    out = tmp_path / "v"
    assert scripted.main(["--out", str(out), "--max-steps", "8", "--video", "--video-fps", "5",
                          "--no-progress"]) == 0
    assert (out / "video.gif").exists() and not (out / "video.mp4").exists()
    assert ("--video: writing a GIF; for MP4 install imageio-ffmpeg: pip install "
            "'formation-env[video]'") in capsys.readouterr().out


def test_readme_usage_snippet_prints_the_episode_minimum(capsys):
    import re

    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Using the env"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
    leader, closest = capsys.readouterr().out.split()
    assert leader == "robot_2"
    assert float(closest) == pytest.approx(1.764, abs=1e-3)  # the episode's minimum, not 2.50


def test_benchmarl_integration_without_benchmarl_says_how_to_install():
    if extras.available("benchmarl"):
        pytest.skip("benchmarl is installed here")
    with pytest.raises(ImportError, match="needs BenchMARL .*pip install torch==2.13.0 first"):
        import formation_env.adapters.benchmarl  # noqa: F401
