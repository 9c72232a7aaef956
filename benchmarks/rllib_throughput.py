"""Sampling throughput of formation_env under Ray RLlib, for docs/scaling.md.

    .venv-rllib/bin/python -m benchmarks.rllib_throughput                  # 1 and 2 env runners
    .venv-rllib/bin/python -m benchmarks.rllib_throughput --runners 1,2,4 --envs-per-runner 4 \\
        --address auto --json out/rllib_throughput.json                     # on a cluster

For each number of env runners it builds the PPO algorithm of ``training/train_rllib.py`` (one
shared policy, that script's defaults: ``paper_disturbed`` with the training overrides), runs one
warm-up ``train()`` iteration, then measures

* **sampling**: ``--rounds`` rounds of ``synchronous_parallel_sample(max_env_steps=--steps)``,
  RLlib's own sampler and the call PPO's ``training_step`` makes, with the weights fixed: env-steps
  per second (one joint step of every robot of one env) and agent-steps per second (one robot's
  share: env-steps x robots), the median over the rounds;
* **train()**: one whole iteration of ``--steps`` env-steps, sampling plus the PPO update (in the
  driver, ``num_learners=0``), as env-steps per second of wall-clock;

and, as a yardstick, the same env stepped directly in this process with random actions (no Ray).
Each runner gets ``--cpus-per-runner`` CPUs (default: this machine's cores over the largest
runner count, so the runners never over-subscribe the cores: Ray then deadlocks silently).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from training import train_rllib as T  # noqa: E402  (imports Ray, quietly)


def raw_env_rate(args: T.Args, seconds: float = 3.0) -> float:
    """Env-steps/s of the training env stepped directly, random actions, no Ray."""
    env = T.make_parallel_env(T.env_config(args))
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if not env.agents:
            env.reset()
        env.step({a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents})
        steps += 1
    return steps / (time.perf_counter() - t0)


def measure(args: T.Args, steps: int, rounds: int) -> dict:
    from ray.rllib.execution.rollout_ops import synchronous_parallel_sample

    algo = T.build_config(args).build_algo()
    try:
        algo.train()  # warm-up: every runner's env, module and connectors built and used
        t = time.perf_counter()
        result = algo.train()
        train_s = time.perf_counter() - t
        train_steps = int(result["env_runners"]["num_env_steps_sampled"])
        rates = []
        for _ in range(rounds):
            t = time.perf_counter()
            per_runner = synchronous_parallel_sample(worker_set=algo.env_runner_group,
                                                     max_env_steps=steps, concat=False,
                                                     _uses_new_env_runners=True)
            dt = time.perf_counter() - t
            episodes = [e for runner in per_runner for e in runner]
            rates.append((sum(e.env_steps() for e in episodes) / dt,
                          sum(e.agent_steps() for e in episodes) / dt))
    finally:
        algo.stop()
    return dict(num_env_runners=args.num_env_runners,
                num_envs_per_runner=args.num_envs_per_runner,
                num_cpus_per_env_runner=args.num_cpus_per_env_runner,
                env_steps_per_s=float(np.median([r[0] for r in rates])),
                agent_steps_per_s=float(np.median([r[1] for r in rates])),
                train_env_steps_per_s=train_steps / train_s, train_iteration_s=train_s)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--runners", default="1,2", help="env-runner counts to measure")
    p.add_argument("--envs-per-runner", type=int, default=1)
    p.add_argument("--cpus-per-runner", type=float, default=0.0,
                   help="0: cores // the largest runner count (at least 1)")
    p.add_argument("--steps", type=int, default=4000, help="env-steps per round and iteration")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--address", default="", help="as train_rllib.py: '' local, 'auto', ray://")
    p.add_argument("--json", default="", help="also write the figures here")
    a = p.parse_args(argv)
    runners = [int(r) for r in a.runners.split(",")]
    cores = os.cpu_count() or 1
    cpus = a.cpus_per_runner or max(1, cores // max(runners))
    base = dataclasses.replace(T.Args(), address=a.address, train_batch=a.steps,
                               num_envs_per_runner=a.envs_per_runner,
                               num_cpus_per_env_runner=cpus, eval_episodes=0)
    robots = T.formation_env.load_scenario(base.scenario).num_robots
    load_before = os.getloadavg()
    raw = raw_env_rate(base)
    T.init_ray(base)
    try:
        rows = []
        for n in runners:
            rows.append(measure(dataclasses.replace(base, num_env_runners=n), a.steps, a.rounds))
            print(json.dumps(rows[-1]), flush=True)
    finally:
        T.ray.shutdown()
    info = dict(scenario=base.scenario, robots=robots, cores=cores, steps=a.steps,
                rounds=a.rounds, raw_env_steps_per_s=raw, load_before=load_before,
                load_after=os.getloadavg(), ray=T.ray.__version__, rows=rows)
    print(f"\n{base.scenario}, {robots} robots, {cores} cores (load average "
          f"{load_before[0]:.1f} before, {info['load_after'][0]:.1f} after); "
          f"raw env without Ray: {raw:.0f} env-steps/s")
    print(f"{'env runners':>11}{'envs/runner':>12}{'CPUs/runner':>12}{'env-steps/s':>13}"
          f"{'agent-steps/s':>15}{'train() env-steps/s':>21}")
    for r in rows:
        print(f"{r['num_env_runners']:>11}{r['num_envs_per_runner']:>12}"
              f"{r['num_cpus_per_env_runner']:>12g}{r['env_steps_per_s']:>13.0f}"
              f"{r['agent_steps_per_s']:>15.0f}{r['train_env_steps_per_s']:>21.0f}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(info, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
