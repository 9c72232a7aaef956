"""Learned leader selection: MaskablePPO (sb3-contrib) on LeaderSelectWrapper over six_robots.

    python training/train_leader.py                              # the run in docs/results.md
    python training/train_leader.py --total-timesteps 64 --eval-episodes 2 --out-dir /tmp/l

One step of this env is one leader decision at a zone entry (four per episode on six_robots);
between decisions the paper's controller drives the robots.  Invalid choices (robots without the
zone's skill) are masked out.  At the end the policy is saved (``<out-dir>/final``, and
``--save-to``) and compared on held-out seeds with the paper's fixed rule (``specialist``) and
the ``nearest_capable`` and ``min_travel`` heuristics.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@dataclass
class Args:
    scenario: str = "six_robots"
    seed: int = 1
    max_cycles: int = 0  # 0: the whole path (four decisions per episode)
    num_envs: int = 2  # LeaderSelectWrapper copies (subprocesses with --subproc)
    subproc: bool = True
    total_timesteps: int = 1536  # leader decisions
    learning_rate: float = 1e-3
    n_steps: int = 64  # decisions per env per rollout
    batch_size: int = 32
    n_epochs: int = 10
    gamma: float = 0.5  # decisions are ~20 s apart; the next segment depends on this one a bit
    gae_lambda: float = 0.9
    ent_coef: float = 0.01
    net_arch: str = "64,64"
    out_dir: str = "runs/leader"
    save_to: str = ""
    eval_episodes: int = 20
    eval_seed: int = 10_000
    torch_threads: int = 1
    progress: bool = True


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if isinstance(f.default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            p.add_argument(flag, type=type(f.default), default=f.default)
    return Args(**vars(p.parse_args(argv)))


def _make(scenario, seed, max_cycles):
    def thunk():
        import torch

        torch.set_num_threads(1)
        from stable_baselines3.common.monitor import Monitor

        import formation_env  # noqa: F401  (registration)
        from formation_env.wrappers import LeaderSelectWrapper

        env = Monitor(LeaderSelectWrapper(scenario, max_cycles=max_cycles or None))
        env.reset(seed=seed)
        return env

    return thunk


def main(argv=None):
    args = parse_args(argv)
    import torch

    torch.set_num_threads(args.torch_threads)
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.callbacks import ProgressBarCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    thunks = [_make(args.scenario, args.seed * 1000 + i, args.max_cycles)
              for i in range(args.num_envs)]
    venv = (SubprocVecEnv(thunks) if args.subproc and args.num_envs > 1 else DummyVecEnv(thunks))
    arch = [int(x) for x in args.net_arch.split(",") if x]
    model = MaskablePPO("MlpPolicy", venv, learning_rate=args.learning_rate,
                        n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs,
                        gamma=args.gamma, gae_lambda=args.gae_lambda, ent_coef=args.ent_coef,
                        seed=args.seed, device="cpu", tensorboard_log=str(out / "tb"),
                        policy_kwargs=dict(net_arch=dict(pi=arch, vf=arch)), verbose=0)
    model.learn(args.total_timesteps, tb_log_name="maskable_ppo",
                callback=ProgressBarCallback() if args.progress else None)
    wall = time.time() - t0
    venv.close()
    cfg = dict(kind="leader", scenario=args.scenario, wrapper={}, args=dataclasses.asdict(args),
               num_timesteps=int(model.num_timesteps), wall_time_s=wall)
    targets = [out / "final"] + ([Path(args.save_to)] if args.save_to else [])
    for d in targets:
        d.mkdir(parents=True, exist_ok=True)
        model.save(d / "model.zip")
        (d / "config.json").write_text(json.dumps(cfg, indent=1))
    print(f"trained {model.num_timesteps} decisions in {wall:.0f} s; saved {out / 'final'}")

    if args.eval_episodes:
        from training.evaluate import LEADER_METRICS, evaluate, format_table

        results = {}
        for name in ("specialist", "nearest_capable", "min_travel", str(out / "final")):
            _, summ, _ = evaluate(name, args.scenario, args.eval_episodes, args.eval_seed,
                                  max_cycles=args.max_cycles or None)
            results["learned (MaskablePPO)" if name.endswith("final") else name] = summ
        table = format_table(results, LEADER_METRICS)
        print(table)
        (out / "eval.md").write_text(table + "\n")
        (out / "eval.json").write_text(json.dumps(results, indent=1))
    return model


if __name__ == "__main__":
    main()
