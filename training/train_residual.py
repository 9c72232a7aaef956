"""Residual PPO on the paper's controller, with parameter sharing, over paper_disturbed.

    python training/train_residual.py                          # the run in docs/results.md
    python training/train_residual.py --total-timesteps 4000 --out-dir /tmp/smoke
    python training/train_residual.py --out-dir runs/residual --resume

Every robot of every batched env is one slot of an SB3 VecEnv (``make_sb3_vec_env``), so one
policy is shared by all robots.  Each slot's action is a residual in [-1, 1]^2, scaled by
``--scale`` and added to the reference controller's normalised torque
(:class:`formation_env.wrappers.ResidualWrapper`), with the observer and integral features.
Observations and rewards are normalised by ``VecNormalize``.  The reward is the training
reward of :class:`TrainingReward` (``--reward tracking``: minus the robot's own tracking error,
minus a separation penalty below ``--safe-distance``), with the collision termination switched
off (``--train-overrides``); ``--reward env`` uses the env's reward instead.  docs/results.md
explains why (on the env's reward PPO learns to spread the formation).

Every ``--checkpoint-every`` agent-steps (at the next rollout start, after the PPO update) the
model and the VecNormalize statistics are written to ``<out-dir>/checkpoints/``
(:mod:`training.checkpoints`: temporary file + fsync + ``os.replace``, then ``latest.json``
naming both with their SHA-256, also atomically; older checkpoints are deleted after that).
``--resume`` continues from ``latest.json`` with the same statistics and timestep count; a
missing, truncated or corrupted checkpoint is ``error: <file>: ...`` (exit status 2).  A new
run refuses to start over an earlier run's checkpoints unless ``--overwrite``.  At the end the
model is saved to ``<out-dir>/final`` (and ``--save-to``, same atomic writes) and evaluated
against ReferencePolicy on ``--eval-episodes`` held-out seeds.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from formation_env.core import spec  # noqa: E402
from training import checkpoints  # noqa: E402


@dataclass
class Args:
    # environment
    scenario: str = "paper_disturbed"
    num_envs: int = 32  # batched envs; slots = num_envs x robots
    max_cycles: int = 0  # 0: the scenario's full path
    scale: float = 0.3  # residual scale, fraction of the torque limit
    features: str = "reference,disturbance,integral"
    # the controller the residual acts on: "scenario" (the scenario's gains), "tuned" (the tuned
    # reference gains shipped in formation_env/scenario/files/tuned/, baselines/tune.py) or
    # "tuned-observer" (the tuned disturbance-observer controller: its gains, filter and
    # estimate; needs the disturbance feature)
    base: str = "scenario"
    seed: int = 1
    # scenario overrides for training only (JSON); evaluation uses the plain scenario.  The env
    # ends an episode at a collision while every step's reward is negative, so ending early
    # pays: train without that termination and with a large per-step collision penalty instead.
    train_overrides: str = '{"terminate_on_collision": false}'
    # training reward (TrainingReward below) instead of the env's: -|own tracking error| -
    # w_sep sum_j max(safe - distance_j, 0)^2; "steady": the tracking term only 10 s after the
    # start and every switch (the benchmark's steady samples); "env" keeps the env's reward.
    reward: str = "tracking"
    safe_distance: float = 2.0  # m, between reference points
    w_sep: float = 50.0
    # PPO
    total_timesteps: int = 3_000_000  # agent-steps (slot steps)
    learning_rate: float = 3e-4
    n_steps: int = 128  # per slot, per rollout
    batch_size: int = 2048
    n_epochs: int = 5
    gamma: float = 0.97
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    log_std_init: float = -1.0
    net_arch: str = "64,64"
    # bookkeeping
    out_dir: str = "runs/residual"
    checkpoint_every: int = 250_000
    resume: bool = False
    overwrite: bool = False  # start a new run over the checkpoints of an earlier one
    save_to: str = ""  # copy the final model here too (e.g. training/models/residual)
    eval_episodes: int = 20
    eval_seed: int = 30_000  # first held-out evaluation seed (formation_env.analysis.stats.SEEDS)
    torch_threads: int = 1
    progress: bool = True


def parse_args(argv=None) -> Args:
    from training import cli

    return cli.parse(Args, __doc__.split("\n\n")[0], argv)


def learning_line(model) -> str:
    """One line of learning figures: steps so far, the mean episode return and length over
    SB3's recent episodes (its ``ep_info_buffer``), and the wall time."""
    episodes = list(model.ep_info_buffer or [])
    if not episodes:
        return f"step {model.num_timesteps:,}: no episode finished yet"
    ret = sum(e["r"] for e in episodes) / len(episodes)
    length = sum(e["l"] for e in episodes) / len(episodes)
    return (f"step {model.num_timesteps:,}: mean episode return {ret:.3f}, length "
            f"{length:.0f} ({len(episodes)} recent episodes)")


def capped_progress_bar(base, total: int):
    """SB3's progress bar, counting at most ``total`` steps: PPO collects whole rollouts
    (``n_steps x slots``), so its last one goes past ``total_timesteps`` and SB3's bar
    overshot (159,744 / 150,000)."""

    class CappedProgressBar(base):
        def _on_training_start(self):
            super()._on_training_start()
            bar = type(self.pbar)
            self.pbar.close()  # SB3's, sized for whole rollouts: one of the same kind, capped
            self.pbar = bar(total=total)
            self.counted = 0

        def _on_step(self):
            step = min(self.training_env.num_envs, total - self.counted)
            if step > 0:
                self.pbar.update(step)
                self.counted += step
            return True

    return CappedProgressBar()


def _training_reward_wrapper():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class TrainingReward(VecEnvWrapper):
        """Per-slot reward from the slot's own next observation: ``-|(e1, e2)| - w_sep
        sum_j max(safe - |(dx_j, dy_j)|, 0)^2``.  Linear in the tracking error, so steady
        offsets count as much as re-formation transients (the env's squared errors are dominated
        by the transients); every term is the robot's own, so credit assignment under
        parameter sharing is direct.  Tracking every reference exactly is a zero formation
        error."""

        def __init__(self, venv, num_robots, num_tasks, safe, w_sep, steady_after=None, dt=0.05):
            super().__init__(venv)
            self.layout = spec.ObservationLayout(num_robots, num_tasks)
            self.safe, self.w_sep = safe, w_sep
            # "steady": the tracking term counts only steady_after s after the start and after
            # a zone switch (the task one-hot changes), as the benchmark's steady figure does
            self.steady_after, self.dt = steady_after, dt
            self.since = np.zeros(venv.num_envs)
            self.tasks = None

        def reset(self):
            obs = self.venv.reset()
            self.since[:] = 0.0
            self.tasks = np.array(obs[:, self.layout.tasks])
            return obs

        def _reward(self, obs):
            e1, e2 = np.moveaxis(obs[:, spec.TRACKING_ERROR], -1, 0)
            rel = self.layout.neighbours_of(obs)[..., spec.RELATIVE_POSITION]
            err, dist = np.hypot(e1, e2), np.hypot(rel[..., 0], rel[..., 1])
            if self.steady_after is not None:
                err = np.where(self.since >= self.steady_after, err, 0.0)
            return -err - self.w_sep * np.sum(np.maximum(self.safe - dist, 0.0) ** 2, -1)

        def _advance(self, last, obs, dones):
            tasks = np.array(last[:, self.layout.tasks])
            switched = np.any(tasks != self.tasks, -1) if self.tasks is not None else False
            self.since = np.where(switched, 0.0, self.since + self.dt)
            self.tasks = np.array(obs[:, self.layout.tasks])  # after the autoreset

        def step_wait(self):
            obs, _, dones, infos = self.venv.step_wait()
            last = np.array(obs, dtype=np.float64)
            for i in np.flatnonzero(dones):
                last[i] = infos[i]["terminal_observation"]
            self._advance(last, obs, dones)
            reward = self._reward(last).astype(np.float32)
            self.since[dones] = 0.0  # the next episode starts
            return obs, reward, dones, infos

    return TrainingReward


def make_vec_env(args: Args, seed: int):
    """The batched SB3 VecEnv of robot slots, wrapped with the residual."""
    from stable_baselines3.common.vec_env import VecMonitor

    import formation_env
    from formation_env.wrappers import ResidualWrapper

    max_cycles = args.max_cycles or None
    overrides = json.loads(args.train_overrides) if args.train_overrides else {}
    venv = formation_env.make_sb3_vec_env(args.scenario, num_envs=args.num_envs, seed=seed,
                                          max_cycles=max_cycles, **overrides)
    scenario = venv.scenario  # with the overrides: the residual's controller must see them
    venv = VecMonitor(venv)  # episode returns (the env's reward) for the logs
    if args.reward in ("tracking", "steady"):
        from formation_env.analysis.metrics import STEADY_AFTER

        venv = _training_reward_wrapper()(venv, scenario.num_robots, len(scenario.tasks),
                                          args.safe_distance, args.w_sep,
                                          STEADY_AFTER if args.reward == "steady" else None,
                                          scenario.dt)
    elif args.reward != "env":
        raise ValueError(f"--reward: expected 'tracking', 'steady' or 'env', "
                         f"got {args.reward!r}")
    features = [f for f in args.features.split(",") if f]
    gains = base_gains(args)  # the tuned controller under the residual, if asked for
    if gains:
        scenario = formation_env.load_scenario(scenario, control=gains)
    return ResidualWrapper(venv, scale=args.scale, features=features, scenario=scenario,
                           **base_observer(args))


BASES = {"scenario": None, "tuned": "reference", "tuned-observer": "observer"}


def _base_table(args: Args) -> dict | None:
    if args.base not in BASES:
        raise ValueError(f"--base: expected one of {list(BASES)}, got {args.base!r}")
    if BASES[args.base] is None:
        return None
    from formation_env import policies

    table = policies.tuned_parameters(args.scenario).get(BASES[args.base])
    if table is None:
        raise ValueError(f"--base {args.base}: no tuned {BASES[args.base]} gains for "
                         f"{args.scenario!r} (python -m baselines.tune)")
    return table


def base_gains(args: Args) -> dict | None:
    """The ``[control]`` gains of the controller under the residual (None: the scenario's)."""
    from formation_env import policies

    table = _base_table(args)
    return None if table is None else {k: table[k] for k in policies.GAIN_KEYS if k in table}


def base_observer(args: Args) -> dict:
    """The residual wrapper's observer settings of the base controller."""
    if args.base != "tuned-observer":
        return {}
    return dict(disturbance_filter=float(_base_table(args).get("alpha", 0.5)), observer_gain=1.0)


def save_final(model, venv, directory: Path, args: Args, extra: dict):
    cfg = dict(kind="residual", scenario=args.scenario, scale=args.scale, features=args.features,
               base_gains=base_gains(args), base_observer=base_observer(args),
               args=dataclasses.asdict(args), **extra)
    checkpoints.save_model_dir(directory, model, cfg, vecnormalize=venv)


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
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ProgressBarCallback
    from stable_baselines3.common.vec_env import VecNormalize

    out.mkdir(parents=True, exist_ok=True)
    start_wall, prior_wall = time.time(), 0.0

    if resume is not None:
        steps_done = resume["num_timesteps"]
        raw = make_vec_env(args, seed=args.seed + steps_done)  # fresh episodes after resuming
        info, model, venv = checkpoints.load_checkpoint(ckpt_dir, PPO, raw, device="cpu",
                                                        tensorboard_log=str(out / "tb"))
        if venv is None:
            raise checkpoints.CheckpointError(f"{ckpt_dir / checkpoints.LATEST}: names no "
                                              f"VecNormalize statistics")
        prior_wall = float(info.get("wall_time", 0.0))
        print(f"resumed from {info['model']} at {steps_done} steps")
    else:
        raw = make_vec_env(args, seed=args.seed)
        venv = VecNormalize(raw, norm_obs=True, norm_reward=True, gamma=args.gamma)
        arch = [int(x) for x in args.net_arch.split(",") if x]
        model = PPO("MlpPolicy", venv, learning_rate=args.learning_rate, n_steps=args.n_steps,
                    batch_size=args.batch_size, n_epochs=args.n_epochs, gamma=args.gamma,
                    gae_lambda=args.gae_lambda, clip_range=args.clip_range,
                    ent_coef=args.ent_coef, vf_coef=args.vf_coef,
                    max_grad_norm=args.max_grad_norm, seed=args.seed, device="cpu",
                    policy_kwargs=dict(net_arch=dict(pi=arch, vf=arch),
                                       log_std_init=args.log_std_init),
                    tensorboard_log=str(out / "tb"), verbose=0)
        steps_done = 0

    def ckpt_extra():
        return dict(wall_time=prior_wall + time.time() - start_wall,
                    args=dataclasses.asdict(args))

    class Log(BaseCallback):
        def _on_step(self):
            return True

        def _on_rollout_end(self):
            env = self.model.get_env()
            self.logger.record("train/wall_time", prior_wall + time.time() - start_wall)
            self.logger.record("residual/obs_rms_count", float(env.obs_rms.count))
            if args.progress:  # a learning figure per rollout, while training
                print(learning_line(self.model), file=sys.stderr, flush=True)

    callbacks = [checkpoints.make_callback(ckpt_dir, args.checkpoint_every, steps_done,
                                           vecnormalize=True, extra=ckpt_extra), Log()]
    remaining = max(args.total_timesteps - steps_done, 0)
    if args.progress:
        callbacks.append(capped_progress_bar(ProgressBarCallback, remaining))
    if remaining:
        model.learn(remaining, callback=CallbackList(callbacks), reset_num_timesteps=False,
                    tb_log_name="ppo")
    wall = prior_wall + time.time() - start_wall
    checkpoints.save_checkpoint(ckpt_dir, model, venv, **ckpt_extra())
    extra = dict(num_timesteps=int(model.num_timesteps), wall_time_s=wall)
    final = out / "final"
    save_final(model, venv, final, args, extra)
    if args.save_to:
        save_final(model, venv, Path(args.save_to), args, extra)
    print(f"trained {model.num_timesteps} agent-steps in {wall:.0f} s; saved {final}")

    if args.eval_episodes:
        from training.evaluate import RESIDUAL_METRICS, evaluate, format_table

        results = {}
        for name, policy in (("reference", "reference"), ("residual PPO", str(final))):
            _, summ, _ = evaluate(policy, args.scenario, args.eval_episodes, args.eval_seed)
            results[name] = summ
        table = format_table(results, RESIDUAL_METRICS)
        print(table)
        (out / "eval.md").write_text(table + "\n")
        (out / "eval.json").write_text(json.dumps(results, indent=1))
    venv.close()
    return model


if __name__ == "__main__":
    raise SystemExit(checkpoints.run_cli(main))
