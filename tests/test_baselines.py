"""The scripted baseline's CLI: outputs, agreement with the env's infos, heuristics, errors."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import formation_env
from baselines import scripted

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


def tiny_scenario(path: Path, skills=("scan", "grip"), z2_leader=None) -> Path:
    """Two robots in a wedge along the x axis, crossing zone Z1 into Z2 after about 4 s."""
    z2 = f'leader = "{z2_leader}"' if z2_leader else ""
    path.write_text(f"""
name = "tiny"
dt = 0.1

[control]
repulsion_gain = 4.0
repulsion_range = 2.4

[path]
type = "line"
start = [0.0, 0.0]
speed = 0.5
length = 6.0

[[robots]]
name = "blue"
color = "#1f77b4"
skills = ["{skills[0]}"]

[[robots]]
name = "orange"
color = "#ff7f0e"
skills = ["{skills[1]}"]

[[zones]]
name = "Z1"
x = -5.0
y = -5.0
width = 7.0
height = 10.0
task = "{skills[0]}"

[[zones]]
name = "Z2"
x = 2.0
y = -5.0
width = 8.0
height = 10.0
task = "{skills[1]}"
{z2}
""")
    return path


def env_reference(scenario, **overrides):
    """What the env itself reports over an episode of the ReferencePolicy (seed 0)."""
    env = formation_env.parallel_env(scenario, info_mode="full", **overrides)
    policy = formation_env.ReferencePolicy(env)
    obs, infos = env.reset(seed=0)
    steps = [infos["robot_0"]]
    while env.agents:
        obs, _, _, _, infos = env.step(policy(obs))
        steps.append(infos["robot_0"])
    names = {f"robot_{i}": r.name for i, r in enumerate(env.unwrapped.scenario.robots)}
    leaders = [names[s["leader"]] for s in steps]
    sequence = [a for k, a in enumerate(leaders) if k == 0 or a != leaders[k - 1]]
    switches = [e for s in steps for e in s["switch_events"]]
    return dict(sequence=sequence, min_separation=min(s["min_separation"] for s in steps),
                collision_steps=sum(s["collision"] for s in steps), switches=switches,
                steps=len(steps) - 1, names=names)


def check_against_env(out: Path, scenario, **overrides):
    m = json.loads((out / "metrics.json").read_text())
    ref = env_reference(scenario, **overrides)
    assert m["leader_sequence"] == ref["sequence"]
    assert m["min_separation"]["min"] == pytest.approx(ref["min_separation"], abs=1e-12)
    assert m["collisions"]["steps"] == ref["collision_steps"]
    assert m["steps"] == ref["steps"]
    assert [(s["time"], s["from_zone"], s["to_zone"]) for s in m["switches"]] == [
        (e["time"], e["from_zone"], e["to_zone"]) for e in ref["switches"]]
    assert [s["new_leader"] for s in m["switches"]] == [
        ref["names"][e["new_leader"]] for e in ref["switches"]]
    return m


def check_figures(out: Path):
    for name in ("fig5.png", "timeseries.png"):
        data = (out / name).read_bytes()
        assert data[:8] == PNG and len(data) > 20_000, name


def test_paper_run_reproduces_the_leader_sequence_and_matches_the_env(tmp_path, capsys):
    out = tmp_path / "paper"
    assert scripted.main(["--scenario", "paper", "--seed", "0", "--out", str(out),
                          "--no-progress"]) == 0
    check_figures(out)
    m = check_against_env(out, "paper")
    assert m["leader_sequence"] == ["red", "green", "pink"]
    assert m["collisions"]["any"] is False and m["path_completion"] == 1.0
    ab = m["switches"][0]
    assert np.allclose(ab["poses"]["red"][:2], [2.0, 0.0], atol=0.1)  # the paper's (2, 0)
    assert np.allclose(ab["poses"]["green"][:2], [0.5, 2.0], atol=0.1)  # and (0.5, 2)
    assert all(v["settling_time"] is not None for v in m["zones"])
    # the green/pink swap entering C: the repulsion is active (closer than L), no contact
    bc = m["crossings"][1]
    assert (bc["old_leader"], bc["new_leader"]) == ("green", "pink")
    assert 2 * m["run"]["body_radius"] < m["min_axle_distance"]["min"]
    assert bc["min_distance"] < m["run"]["repulsion_range_L"]
    table = capsys.readouterr().out
    assert "red -> green -> pink" in table and "wrote" in table


def test_scenario_file_via_the_command_line(tmp_path):
    scenario = tiny_scenario(tmp_path / "tiny.toml")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "baselines.scripted", "--scenario",
                           str(scenario), "--out", str(out), "--save-trajectory"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    check_figures(out)
    m = check_against_env(out, str(scenario))
    assert m["leader_sequence"] == ["blue", "orange"]
    assert [v["zone"] for v in m["zones"]] == ["Z1", "Z2"]
    with np.load(out / "trajectory.npz") as arrays:
        assert arrays["pose"].shape == (m["steps"] + 1, 2, 3)


def test_leader_rule_and_slot_assignment_flags_override_the_scenario(tmp_path):
    # Both robots can scan; Z2 names orange its specialist, but blue already leads.
    scenario = tiny_scenario(tmp_path / "shared.toml", skills=("scan", "scan"),
                             z2_leader="orange")
    assert env_reference(str(scenario))["sequence"] == ["blue", "orange"]  # the specialist
    out = tmp_path / "nearest"
    assert scripted.main(["--scenario", str(scenario), "--out", str(out), "--no-progress",
                          "--leader-rule", "nearest_capable", "--slot-assignment",
                          "min_travel"]) == 0
    m = check_against_env(out, str(scenario), control={"leader_rule": "nearest_capable",
                                                       "slot_assignment": "min_travel"})
    assert m["leader_sequence"] == ["blue"]  # blue is nearest to the lead and keeps it
    assert m["switches"][0]["new_leader"] == "blue"
    assert (m["run"]["leader_rule"], m["run"]["slot_assignment"]) == ("nearest_capable",
                                                                      "min_travel")


def test_set_overrides_a_scenario_key_without_repulsion_the_bodies_collide(tmp_path):
    out = tmp_path / "no_repulsion"
    assert scripted.main(["--set", "control.repulsion_gain=0", "--out", str(out),
                          "--no-progress"]) == 0
    m = check_against_env(out, "paper", control={"repulsion_gain": 0.0})
    assert m["run"]["repulsion_gain_Ka"] == 0.0
    assert m["collisions"]["any"] and m["path_completion"] < 1.0  # the episode ends there
    assert m["min_axle_distance"]["min"] < m["collision_distance"]


def test_override_syntax():
    assert scripted._override("control.repulsion_gain=0") == {"control": {"repulsion_gain": 0}}
    assert scripted._override("model.variant=paper") == {"model": {"variant": "paper"}}
    assert scripted._override("control.k=[1, 2, 3]") == {"control": {"k": [1, 2, 3]}}


def test_max_steps_shortens_the_run_and_video_is_written(tmp_path):
    out = tmp_path / "short"
    assert scripted.main(["--out", str(out), "--max-steps", "40", "--video", "--video-fps",
                          "5", "--no-progress"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 40 and m["path_completion"] == pytest.approx(40 / 800)
    video = next(out.glob("video.*"))
    import imageio.v2 as imageio

    frames = imageio.mimread(video)
    assert len(frames) == 1 + 40 // 4  # the reset frame, then every 4th step (5 fps, dt 0.05)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "baselines.scripted", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args, words", [
    (["--scenario", "no/such/file.toml"], ["scenario", "no/such/file.toml"]),
    (["--seed", "-1"], ["--seed", ">= 0"]),
    (["--leader-rule", "oldest"], ["--leader-rule", "oldest"]),
    (["--max-steps", "0"], ["--max-steps"]),
    (["--set", "repulsion"], ["--set", "KEY=VALUE"]),
    (["--set", "control.repulsion_gain=-1"], ["control.repulsion_gain", ">= 0"]),
])
def test_bad_arguments_exit_with_one_line(tmp_path, args, words):
    proc = run_cli(*args, "--out", str(tmp_path / "o"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert all(w in lines[0] for w in words), lines[0]
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_bad_scenario_file_names_the_file_and_key(tmp_path):
    bad = tiny_scenario(tmp_path / "bad.toml")
    bad.write_text(bad.read_text().replace("width = 8.0", "width = -8.0"))
    proc = run_cli("--scenario", str(bad), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert "bad.toml" in line and "zones[1].width" in line
