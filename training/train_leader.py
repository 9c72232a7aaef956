"""Learned leader selection: MaskablePPO (sb3-contrib) on the batched decision env over
generated missions.

    python training/train_leader.py --save-to training/models/leader   # the run in docs/results.md
    python training/train_leader.py --total-timesteps 2048 --out-dir /tmp/l      # a smoke run
    python training/train_leader.py --scenario six_robots --num-envs 16   # one fixed scenario

One step of the env is one leader decision at a zone entry; between decisions the paper's
controller drives the robots (:class:`formation_env.wrappers.LeaderSelectVecEnv`, ``B =
--num-envs`` environments in one compiled simulation, as an SB3 ``VecEnv``).  With the default
``--scenario generated`` (:mod:`formation_env.scenario.generate`: 6 robots, 4 zones, 4 tasks) the
environments share a mission until each has ended an episode in it, then all move on to a new
one.  Invalid choices (robots without the zone's skill) are masked out.  Every
``--checkpoint-every`` decisions the model is checkpointed to ``<out-dir>/checkpoints/``
(:mod:`training.checkpoints`: temporary file + ``os.replace``, then ``latest.json``), and
``--resume`` continues from the last complete checkpoint, as in ``train_residual.py``.
``--teacher-missions N`` first clones a teacher, the lookahead oracle
(:mod:`formation_env.policies.leader_oracle`, which simulates every candidate on a copy of the
env) on the decisions of ``N`` missions, into the policy, which PPO then trains on; the student
sees only the observation (``--lookahead``: the upcoming zones).  At the
end the policy is saved (``<out-dir>/final``, and ``--save-to``); ``--eval-episodes`` gives a
quick comparison with the fixed rules, the paired study on held-out missions is
``training/evaluate_leader.py``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from training import checkpoints  # noqa: E402


@dataclass
class Args:
    scenario: str = "generated"  # a scenario, or a mission family (a new mission per round)
    seed: int = 1
    max_cycles: int = 0  # 0: the whole path
    num_envs: int = 64  # environments of the batched decision env (one process)
    total_timesteps: int = 100_000  # leader decisions
    learning_rate: float = 3e-4
    n_steps: int = 16  # decisions per env per rollout
    batch_size: int = 256
    n_epochs: int = 5
    gamma: float = 0.9  # a decision's effects last about one segment; a few decisions ahead
    gae_lambda: float = 0.9
    ent_coef: float = 0.01
    net_arch: str = "128,128"
    out_dir: str = "runs/leader"
    checkpoint_every: int = 20_000  # decisions
    resume: bool = False
    overwrite: bool = False  # start a new run over the checkpoints of an earlier one
    save_to: str = ""
    eval_episodes: int = 0  # quick check after training (the paired study: evaluate_leader.py)
    eval_seed: int = 10_000
    torch_threads: int = 1
    progress: bool = True
    lookahead: int = 0  # upcoming zones in the observation (LeaderSelectVecEnv(lookahead=...))
    reward: str = "shaped"  # or "reform_time": minus each decision's cost in the task's score
    teacher_missions: int = 0  # > 0: first clone the lookahead oracle on this many missions
    teacher_seed: int = 0  # the teacher's missions: the family's missions of this seed
    teacher_explore: float = 0.5  # share of the teacher's walk taken by a random capable robot
    teacher_epochs: int = 30  # behaviour-cloning passes over the teacher's decisions
    teacher_cache: str = ""  # .npz of the teacher's decisions: read if it exists, else written;
    # several, comma-separated (all must exist): their decisions together


def parse_args(argv=None) -> Args:
    from training import cli

    return cli.parse(Args, __doc__.split("\n\n")[0], argv)


def make_vec_env(scenario, num_envs, seed, max_cycles, **env_kwargs):
    """The batched decision env as an SB3 ``VecEnv`` (``action_masks()``), with episode stats."""
    from stable_baselines3.common.vec_env import VecMonitor

    from formation_env.wrappers import LeaderSelectVecEnv

    venv = LeaderSelectVecEnv(scenario, num_envs, seed=seed, max_cycles=max_cycles or None,
                              **env_kwargs)
    return VecMonitor(venv.sb3())


def teacher_decisions(args):
    """The lookahead oracle's choices (:mod:`formation_env.policies.leader_oracle`, the whole
    mission searched) at the decisions of ``args.teacher_missions`` missions of the training
    family (mission seeds of ``args.teacher_seed``): ``(obs, masks, actions)`` arrays.  The walk
    between decisions follows the oracle, or with probability ``args.teacher_explore`` a random
    capable robot, so that the student also sees states the oracle would not reach."""
    import numpy as np

    from formation_env.policies import leader_oracle
    from formation_env.scenario import generate
    from formation_env.wrappers import LeaderSelectVecEnv

    fam = generate.family(args.scenario)
    rng = np.random.default_rng(args.teacher_seed)
    obs_rows, masks, actions = [], [], []
    for k in range(args.teacher_missions):
        seed = generate.MissionFamily.mission_seed(args.teacher_seed, k)
        sc = fam.draw(seed) if fam is not None else args.scenario
        venv = LeaderSelectVecEnv(sc, 1, autoreset=False, lookahead=args.lookahead)
        obs, infos = venv.reset(seed=[seed])
        while infos["capable"][0].any():
            best = leader_oracle.search(venv, infos)[2][0]["action"]
            obs_rows.append(obs[0])
            masks.append(venv.action_masks()[0])
            actions.append(best)
            capable = np.flatnonzero(infos["capable"][0])
            a = rng.choice(capable) if rng.random() < args.teacher_explore else best
            obs, _, term, trunc, infos = venv.step(np.array([a]))
            if term[0] or trunc[0]:
                break
    return np.array(obs_rows), np.array(masks), np.array(actions)


def clone_teacher(model, args):
    """Behaviour cloning of :func:`teacher_decisions` into ``model``'s policy (the masked
    log-likelihood of the teacher's choices, the policy's own optimizer): the student's start."""
    import numpy as np
    import torch

    caches = [Path(c) for c in args.teacher_cache.split(",") if c]
    cache = caches[0] if len(caches) == 1 else None
    if len(caches) > 1 or (cache is not None and cache.exists()):
        data = [np.load(c) for c in caches]  # a missing one fails here
        obs, masks, actions = (np.concatenate([d[k] for d in data])
                               for k in ("obs", "masks", "actions"))
    else:
        t0 = time.time()
        obs, masks, actions = teacher_decisions(args)
        print(f"teacher: {len(actions)} decisions of {args.teacher_missions} missions in "
              f"{time.time() - t0:.0f} s")
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            np.savez(cache, obs=obs, masks=masks, actions=actions)
    policy = model.policy
    gen = torch.Generator().manual_seed(args.seed)
    o, m, a = (torch.as_tensor(x) for x in (obs, masks, actions))
    for _ in range(args.teacher_epochs):
        order = torch.randperm(len(a), generator=gen)
        for start in range(0, len(a), args.batch_size):
            idx = order[start:start + args.batch_size]
            _, log_prob, _ = policy.evaluate_actions(o[idx], a[idx], action_masks=m[idx])
            loss = -log_prob.mean()
            policy.optimizer.zero_grad()
            loss.backward()
            policy.optimizer.step()
    with torch.no_grad():
        dist = policy.get_distribution(o, action_masks=m.numpy())
        agree = float((dist.distribution.probs.argmax(-1) == a).float().mean())
    print(f"teacher: cloned {len(a)} decisions, {agree:.1%} of them agree")
    return agree


def main(argv=None):
    args = parse_args(argv)
    with checkpoints.run_lock(args.out_dir):  # one run per --out-dir
        return train(args)


def train(args):
    out = Path(args.out_dir)
    ckpt_dir = out / "checkpoints"
    checkpoints.refuse_overwrite(ckpt_dir, args.resume, args.overwrite)
    # a missing or damaged checkpoint fails here, before the heavy imports
    resume = checkpoints.read_latest(ckpt_dir) if args.resume else None
    if args.checkpoint_every <= 0:
        raise ValueError(f"--checkpoint-every: must be > 0, got {args.checkpoint_every}")
    import torch

    torch.set_num_threads(args.torch_threads)
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.callbacks import CallbackList, ProgressBarCallback

    out.mkdir(parents=True, exist_ok=True)
    t0, prior_wall = time.time(), 0.0
    steps_done = resume["num_timesteps"] if resume is not None else 0
    # fresh episodes after resuming
    venv = make_vec_env(args.scenario, args.num_envs, (args.seed + steps_done) * 1000,
                        args.max_cycles, lookahead=args.lookahead, reward=args.reward)
    if resume is not None:
        venv.seed((args.seed + steps_done) * 1000)
        info, model, _ = checkpoints.load_checkpoint(ckpt_dir, MaskablePPO, venv, device="cpu",
                                                     tensorboard_log=str(out / "tb"))
        prior_wall = float(info.get("wall_time", 0.0))
        print(f"resumed from {info['model']} at {steps_done} decisions")
    else:
        arch = [int(x) for x in args.net_arch.split(",") if x]
        model = MaskablePPO("MlpPolicy", venv, learning_rate=args.learning_rate,
                            n_steps=args.n_steps, batch_size=args.batch_size,
                            n_epochs=args.n_epochs, gamma=args.gamma, gae_lambda=args.gae_lambda,
                            ent_coef=args.ent_coef, seed=args.seed, device="cpu",
                            tensorboard_log=str(out / "tb"),
                            policy_kwargs=dict(net_arch=dict(pi=arch, vf=arch)), verbose=0)
        if args.teacher_missions:
            clone_teacher(model, args)

    def ckpt_extra():
        return dict(wall_time=prior_wall + time.time() - t0, args=dataclasses.asdict(args))

    callbacks = [checkpoints.make_callback(ckpt_dir, args.checkpoint_every, steps_done,
                                           vecnormalize=False, extra=ckpt_extra)]
    if args.progress:
        callbacks.append(ProgressBarCallback())
    remaining = max(args.total_timesteps - steps_done, 0)
    if remaining:
        model.learn(remaining, tb_log_name="maskable_ppo", callback=CallbackList(callbacks),
                    reset_num_timesteps=False)
    wall = prior_wall + time.time() - t0
    checkpoints.save_checkpoint(ckpt_dir, model, **ckpt_extra())
    venv.close()
    cfg = dict(kind="leader", scenario=args.scenario,
               wrapper=dict(lookahead=args.lookahead, reward=args.reward),
               args=dataclasses.asdict(args),
               num_timesteps=int(model.num_timesteps), wall_time_s=wall)
    targets = [out / "final"] + ([Path(args.save_to)] if args.save_to else [])
    for d in targets:
        checkpoints.save_model_dir(d, model, cfg)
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
    raise SystemExit(checkpoints.run_cli(main))
