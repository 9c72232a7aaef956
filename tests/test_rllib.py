"""Ray RLlib smoke tests for training/train_rllib.py (run in .venv-rllib: see .ci/rllib.sh).

Skipped where Ray is not installed (the main, gymnasium 1.4 venv).  Each check runs in a
subprocess of its own process group with a hard timeout, so a deadlocked Ray (e.g. CPU
over-subscription) fails the test instead of hanging CI, and leaves no process behind.

    .venv-rllib/bin/python -m pytest tests/test_rllib.py -q
    .venv-rllib/bin/python tests/test_rllib.py OUT_DIR     # the smoke alone, prints its JSON
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script (the usage above), ``training`` is importable
    sys.path.insert(0, str(ROOT))
SCRIPT = ROOT / "training" / "train_rllib.py"
TIMEOUT_S = 300
TRAIN_BATCH = 400  # env-steps of the one iteration
SMOKE_FLAGS = ["--scenario", "paper_disturbed", "--num-env-runners", "1",
               "--num-envs-per-runner", "1", "--num-cpus", "2",
               "--train-batch", str(TRAIN_BATCH), "--minibatch", "100", "--num-epochs", "1"]


def run_bounded(cmd, log: Path, pythonpath=True) -> str:
    """Run ``cmd`` from the repo root; kill its whole process group after TIMEOUT_S."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if pythonpath:
        env["PYTHONPATH"] = str(ROOT)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        log.write_text(out)
        pytest.fail(f"timed out after {TIMEOUT_S} s: {' '.join(map(str, cmd))}\n{out[-3000:]}")
    log.write_text(out)
    assert proc.returncode == 0, f"exit {proc.returncode}: {' '.join(map(str, cmd))}\n{out[-5000:]}"
    return out


def probe_observations(scenario: str, steps: int = 40) -> np.ndarray:
    """Real observations of every robot along a ReferencePolicy episode, ``(steps x N, dim)``."""
    import formation_env

    env = formation_env.parallel_env(scenario)
    policy = formation_env.ReferencePolicy(env)
    obs, _ = env.reset(seed=123)
    rows = []
    for _ in range(steps):
        rows += [obs[a] for a in env.possible_agents]
        obs, *_ = env.step(policy(obs))
    return np.stack(rows).astype(np.float32)


def smoke(out_dir: Path) -> dict:
    """One iteration, one env runner; checkpoint; restore twice; the figures the test checks."""
    from ray.rllib.algorithms.algorithm import Algorithm

    from training import train_rllib as T

    args = T.parse_args([*SMOKE_FLAGS, "--checkpoint-dir", str(out_dir / "checkpoints")])
    T.init_ray(args)
    report = {}
    try:
        algo = T.build_config(args).build_algo()
        result = algo.train()
        # every Ray process of the run is up (GCS, raylet, driver, env runner, agents)
        report["listening"] = T.listening_sockets()
        er = result["env_runners"]
        report["env_steps"] = int(er["num_env_steps_sampled"])
        report["agent_steps"] = {a: int(v) for a, v in er["num_agent_steps_sampled"].items()}
        report["module_steps"] = {m: int(v) for m, v in er["num_module_steps_sampled"].items()}
        obs = probe_observations(args.scenario)
        before = T.deterministic_actions(algo, T.SHARED, obs)
        Path(args.checkpoint_dir).mkdir(parents=True)
        path = T.save_checkpoint(algo, Path(args.checkpoint_dir))
        algo.stop()  # free the runner's CPU first: 2 CPUs, and an over-subscribed Ray hangs

        # the --resume path: the same settings rebuilt, then the checkpoint loaded into them
        algo = T.build_config(args).build_algo()
        untrained = T.deterministic_actions(algo, T.SHARED, obs)
        algo.restore_from_path(str(path))
        resumed = T.deterministic_actions(algo, T.SHARED, obs)
        report["resumed_iteration"] = algo.iteration
        algo.stop()

        # RLlib's own way back (a new process needs register_env first: init_ray does it)
        algo = Algorithm.from_checkpoint(str(path))
        restored = T.deterministic_actions(algo, T.SHARED, obs)
        report["restored_iteration"] = algo.iteration
        algo.stop()
    finally:
        ray.shutdown()
    report.update(
        num_robots=len(T.formation_env.load_scenario(args.scenario).robots),
        checkpoint=str(path), obs_shape=list(obs.shape),
        max_diff_resumed=float(np.abs(resumed - before).max()),
        max_diff_restored=float(np.abs(restored - before).max()),
        max_diff_untrained=float(np.abs(untrained - before).max()),
        actions_in_box=bool(np.all(np.abs(before) <= 1.0)))
    return report


def test_one_iteration_checkpoint_restore(tmp_path):
    # exactly the usage line of the module docstring: no PYTHONPATH needed
    out = run_bounded([sys.executable, str(Path(__file__).resolve()), str(tmp_path)],
                      tmp_path / "smoke.log", pythonpath=False)
    report = json.loads(out.strip().splitlines()[-1])
    n = report["num_robots"]
    # one iteration sampled exactly the train batch, every robot once per env-step
    assert report["env_steps"] == TRAIN_BATCH
    assert sorted(report["agent_steps"]) == [f"robot_{i}" for i in range(n)]
    assert set(report["agent_steps"].values()) == {TRAIN_BATCH}
    assert sum(report["agent_steps"].values()) == n * report["env_steps"]
    assert report["module_steps"] == {"shared": n * report["env_steps"]}
    # the checkpoint holds the trained weights: both ways back act exactly as before saving
    assert report["resumed_iteration"] == report["restored_iteration"] == 1
    assert report["max_diff_resumed"] <= 1e-6
    assert report["max_diff_restored"] <= 1e-6
    assert report["max_diff_untrained"] > 1e-4  # and a fresh build does not (restore matters)
    assert report["actions_in_box"]
    # issue 27, 2: with ray.init(address="local") alone, gcs_server, raylet, the driver and the
    # workers listened on *:<port> and the runtime-env agent on the LAN address
    listening = report["listening"]
    assert {"gcs_server", "raylet"} <= {s["process"] for s in listening}, listening
    exposed = [s for s in listening if not _loopback(s["address"])]
    assert not exposed, exposed


def _loopback(address):
    import ipaddress

    ip = ipaddress.ip_address(address)
    return (ip.ipv4_mapped or ip).is_loopback if ip.version == 6 else ip.is_loopback


def test_a_non_loopback_socket_is_refused(monkeypatch):
    """The guard itself: a socket on all interfaces in the run's process tree stops it."""
    import socket

    from training import train_rllib as T

    monkeypatch.setattr(T.ray.util, "get_node_ip_address", lambda: "127.0.0.1")
    monkeypatch.setattr(T.ray, "shutdown", lambda: None)
    T.check_loopback()  # nothing exposed yet
    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        s.listen()
        port = s.getsockname()[1]
        assert any(x["port"] == port and x["address"] == "0.0.0.0"
                   for x in T.listening_sockets())
        with pytest.raises(SystemExit, match=f"not private.*on 0.0.0.0:{port}"):
            T.check_loopback()
    monkeypatch.setattr(T.ray.util, "get_node_ip_address", lambda: "192.0.2.7")
    with pytest.raises(SystemExit, match="node address 192.0.2.7"):
        T.check_loopback()


def test_cli_checkpoint_resume_evaluate(tmp_path):
    """The script end to end (one policy per robot, as the smoke covers the shared one): train
    with checkpoints, resume from the latest, evaluate against ReferencePolicy."""
    ckpt = tmp_path / "checkpoints"
    common = [sys.executable, str(SCRIPT), *SMOKE_FLAGS, "--policy-per-robot",
              "--checkpoint-dir", str(ckpt), "--checkpoint-every", "1"]
    run_bounded([*common, "--iterations", "1", "--eval-episodes", "0"], tmp_path / "run1.log")
    assert json.loads((ckpt / "latest.json").read_text())["iteration"] == 1
    out = run_bounded([*common, "--iterations", "2", "--resume", "--eval-episodes", "1",
                       "--eval-max-cycles", "60"], tmp_path / "run2.log")
    assert "resumed from" in out and "at iteration 1" in out
    rows = [json.loads(line) for line in (ckpt / "progress.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2]
    assert all(r["agent_steps"] == 3 * r["env_steps"] == 3 * TRAIN_BATCH for r in rows)
    assert (ckpt / "iter_000002" / "rllib_checkpoint.json").exists()
    results = json.loads((ckpt / "eval.json").read_text())
    assert set(results) == {"ReferencePolicy", "RLlib PPO"}
    for r in results.values():
        assert r["steps"] > 0 and np.isfinite(r["formation_error"]) and r["min_separation"] > 0
    assert "ReferencePolicy" in out and "RLlib PPO" in out  # the printed table


if __name__ == "__main__":
    print(json.dumps(smoke(Path(sys.argv[1]))))


def test_whole_episode_through_rllibs_env():
    """The env every RLlib env runner builds (``train_rllib.env_creator``: RLlib's
    ``ParallelPettingZooEnv``) for a whole episode of the paper's controller with the default
    infos: both switches, the end (``__all__``) and a reset after it."""
    from episodes import SCENARIO, SEED, STEPS, check_infos, controller, reference_episode

    from training import train_rllib as T

    ref = reference_episode()
    env = T.env_creator({"scenario": SCENARIO, "max_cycles": None})
    act = controller()
    obs, _ = env.reset(seed=SEED)
    agents = list(env.possible_agents)
    rows, rewards, ends = [], [], []
    for _ in range(STEPS):
        actions = act(np.stack([obs[a] for a in agents]))
        obs, rew, term, trunc, infos = env.step(dict(zip(agents, actions, strict=True)))
        rows.append(infos["robot_0"])
        rewards.append([rew[a] for a in agents])
        ends.append(term["__all__"] or trunc["__all__"])
    check_infos([r["leader"] for r in rows], [r["zone"] for r in rows],
                [r["switch_events"] for r in rows])
    np.testing.assert_array_equal(np.array(rewards), ref.rewards)
    assert [k for k, e in enumerate(ends) if e] == [STEPS - 1] and term["__all__"]
    obs, _ = env.reset(seed=SEED)
    np.testing.assert_array_equal(np.stack([obs[a] for a in agents]), ref.first_obs)
