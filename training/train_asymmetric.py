"""Residual PPO with a privileged (asymmetric) critic and an easy "do nothing".

    python training/train_asymmetric.py --seed 1 --base observer --out-dir runs/asym/obs1
    python training/train_asymmetric.py --seed 1 --base adaptation \
        --module training/models/adaptation --out-dir runs/asym/ad1

One SB3 slot per robot (parameter sharing) over :class:`formation_env.BatchedFormationEnv` on
training seeds.  The action is a residual ``r in [-1, 1]^2`` on a base controller,
``a = clip(base + scale * r, -1, 1)``, with the three things that make "do nothing" easy to
learn: a small ``--scale``, a zero-initialised last actor layer (the initial mean residual is
exactly 0, so PPO starts at the base) and an output penalty ``--w-out * |r|^2`` in the reward.
The base is ``observer`` (:class:`formation_env.learned.AdaptivePolicy` without a module: the
disturbance observer with ``alpha = 1`` on the tuned reference gains) or ``adaptation`` (the
same controller fed by a trained adaptation module, ``--module``).

Observation of a slot: the robot's own observation, the base action (2) and the base's
estimate ``(payload, lumped right, lumped left)`` (3), then the privileged features of
:func:`formation_env.core.privileged.features` (18).  The actor's features extractor zeroes the
privileged columns (the actor never sees them; same width, so SB3's MLP extractor is unchanged),
the critic's keeps them (``share_features_extractor=False``): an asymmetric actor-critic (Pinto
et al. 2018).  ``--no-privileged`` zeroes them for the critic too (the ablation).

Reward per slot and step: minus the benchmark's step cost (:func:`formation_env.analysis.tasks.
step_cost`) in the settled window (``reward.steady_after`` s after the start and after every
switch), in units of (1 mm)^2 and capped at 100, zero before; minus the output penalty.  The
run evaluates the trained actor (deterministic) on ``--eval-episodes`` held-out episodes and
writes ``eval.json`` and the actor's weights (``actor.npz``, plain arrays).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

COST_UNIT = 1e-3  # m: the reward counts the step cost in (1 mm)^2
COST_CAP = 100.0  # (10 mm)^2: a lost robot's reward is bounded


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="paper_disturbed", help="scenario to train on")
    p.add_argument("--seed", type=int, default=1,
                   help="PPO seed; the training episodes start at seed 1000 * seed + 500")
    p.add_argument("--base", choices=("observer", "adaptation"), default="observer",
                   help="controller under the residual")
    p.add_argument("--module", default="training/models/adaptation",
                   help="adaptation model directory (--base adaptation)")
    p.add_argument("--privileged", action=argparse.BooleanOptionalAction, default=True,
                   help="the critic sees the privileged features (asymmetric critic)")
    p.add_argument("--scale", type=float, default=0.05,
                   help="residual scale, fraction of the torque limit")
    p.add_argument("--w-out", type=float, default=1.0, help="output penalty weight on |r|^2")
    p.add_argument("--num-envs", type=int, default=16, help="batched envs (slots: x robots)")
    p.add_argument("--total-timesteps", type=int, default=400_000, help="agent-steps")
    p.add_argument("--n-steps", type=int, default=256, help="steps per slot per rollout")
    p.add_argument("--batch-size", type=int, default=2048, help="PPO minibatch")
    p.add_argument("--n-epochs", type=int, default=5, help="PPO epochs per rollout")
    p.add_argument("--learning-rate", type=float, default=3e-4, help="Adam learning rate")
    p.add_argument("--gamma", type=float, default=0.95, help="discount")
    p.add_argument("--log-std-init", type=float, default=-1.5, help="initial log std")
    p.add_argument("--net-arch", default="64,64", help="actor and critic widths")
    p.add_argument("--out-dir", default="runs/asym", help="where eval.json and actor.npz go")
    p.add_argument("--eval-episodes", type=int, default=100,
                   help="held-out episodes (seeds 30000...) to evaluate on; 0: none")
    p.add_argument("--torch-threads", type=int, default=1, help="torch.set_num_threads")
    return p.parse_args(argv)


def make_base(args, scenario):
    from formation_env.learned import AdaptivePolicy, load_adaptive_policy

    if args.base == "adaptation":
        return load_adaptive_policy(args.module, scenario)
    return AdaptivePolicy(scenario)


def make_vec_env(args, scenario, seed):
    from gymnasium import spaces
    from stable_baselines3.common.vec_env import VecEnv

    from formation_env.analysis import tasks
    from formation_env.core import privileged
    from formation_env.envs.batched import BatchedFormationEnv

    class Slots(VecEnv):
        def __init__(self):
            self.env = BatchedFormationEnv(scenario, args.num_envs)
            self.base = make_base(args, scenario)
            self.N = self.env.num_robots
            self.limit = scenario.model.torque_limit
            self.steady_after = scenario.reward.steady_after
            self.F = len(privileged.FEATURES)
            self._seed = seed
            self._obs = None
            dim = self._raw_dim() + 5 + self.F
            space = spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float32)
            super().__init__(args.num_envs * self.N, space,
                             spaces.Box(-1.0, 1.0, (2,), dtype=np.float32))

        def _raw_dim(self):
            from formation_env.core import spec

            return spec.ObservationLayout(self.N, len(scenario.tasks)).size

        def _augment(self, obs):
            base = self.base.act(obs)  # advances the base's history: once per step
            est = self.base.last_estimate
            priv = privileged.features(self.env.privileged())
            if not args.privileged:
                priv = np.zeros_like(priv)
            self._base_action = base
            out = np.concatenate([obs, base, est, priv], -1).astype(np.float32)
            return out.reshape(self.num_envs, -1)

        def reset(self):
            obs, _ = self.env.reset(seed=self._seed)
            self.base.reset(args.num_envs)
            self.since = np.zeros(args.num_envs)
            self.zone = None
            self._obs = obs
            return self._augment(obs)

        def step_async(self, actions):
            self._r = np.clip(np.asarray(actions, dtype=np.float64).reshape(-1, self.N, 2),
                              -1, 1)

        def step_wait(self):
            act = np.clip(self._base_action + args.scale * self._r, -1.0, 1.0)
            last_aug = None
            obs, _, term, trunc, info = self.env.step(act.astype(np.float32))
            zone = np.asarray(info["active_zone"])
            switched = (zone != self.zone) if self.zone is not None else np.zeros_like(term)
            self.since = np.where(switched, 0.0, self.since + scenario.dt)
            self.zone = zone
            cost = tasks.step_cost(np.asarray(info["formation_error"])[None],
                                   np.asarray(info["tracking_error"])[None], act[None])[0]
            window = (self.since >= self.steady_after)[:, None]
            reward = -np.where(window, np.minimum(cost / COST_UNIT**2, COST_CAP), 0.0)
            reward = reward - args.w_out * np.sum(self._r**2, -1)
            done = term | trunc
            if done.any():
                self.base.reset_envs(np.flatnonzero(done))
                self.since[done] = 0.0
                self.zone = np.where(done, -2, self.zone)
                last_aug = self._prev_aug if hasattr(self, "_prev_aug") else None
            aug = self._augment(obs)
            infos = [{} for _ in range(self.num_envs)]
            for b in np.flatnonzero(done):
                for i in range(self.N):
                    s = b * self.N + i
                    # an approximation (the row before the end): path ends terminate, so PPO
                    # does not bootstrap from it
                    infos[s] = {"terminal_observation": (last_aug[s] if last_aug is not None
                                                         else aug[s]).copy(),
                                "TimeLimit.truncated": bool(trunc[b])}
            self._prev_aug = aug
            return (aug, reward.reshape(-1).astype(np.float32), np.repeat(done, self.N), infos)

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self, attr_name) for _ in self._get_indices(indices)]

        def set_attr(self, attr_name, value, indices=None):
            setattr(self, attr_name, value)

        def env_method(self, method_name, *a, indices=None, **k):
            return [getattr(self, method_name)(*a, **k) for _ in self._get_indices(indices)]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False for _ in self._get_indices(indices)]

        def seed(self, seed=None):
            if seed is not None:
                self._seed = int(seed)
            return [seed] * self.num_envs

    return Slots()


def masked_policy(num_private: int):
    """An SB3 ``ActorCriticPolicy`` whose actor's features extractor zeroes the last
    ``num_private`` columns (the critic's keeps them), with a zero-initialised action layer."""
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor

    class Masked(FlattenExtractor):
        def __init__(self, observation_space):
            super().__init__(observation_space)
            mask = torch.ones(int(np.prod(observation_space.shape)))
            if num_private:
                mask[-num_private:] = 0.0
            self.register_buffer("mask", mask)

        def forward(self, observations):
            return super().forward(observations) * self.mask

    class AsymmetricPolicy(ActorCriticPolicy):
        def __init__(self, *a, **k):
            k.update(features_extractor_class=Masked, share_features_extractor=False)
            super().__init__(*a, **k)
            self.vf_features_extractor = FlattenExtractor(self.observation_space)
            with torch.no_grad():
                self.action_net.weight.zero_()
                self.action_net.bias.zero_()

    return AsymmetricPolicy


def actor_weights(model) -> dict:
    """The deterministic actor as plain arrays: the VecNormalize statistics, the mask, the
    actor MLP (tanh) and the action layer."""
    import torch

    pol = model.policy
    out = {"mask": pol.pi_features_extractor.mask.numpy().copy()}
    linear = [m for m in pol.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    linear.append(pol.action_net)
    for k, m in enumerate(linear):
        out[f"W{k}"] = m.weight.detach().numpy().T.copy()
        out[f"b{k}"] = m.bias.detach().numpy().copy()
    return out


class ResidualActorPolicy:
    """A trained residual actor on its base, as a batched policy for the held-out rollouts."""

    def __init__(self, model, vecnorm, args, scenario):
        self.model, self.vecnorm, self.args = model, vecnorm, args
        self.base = make_base(args, scenario)
        self.scenario = scenario

    def reset(self, num_envs=None):
        self.base.reset(num_envs)

    def reset_envs(self, ids):
        self.base.reset_envs(ids)

    def act(self, obs):
        from formation_env.core import privileged

        base = self.base.act(obs)
        est = self.base.last_estimate
        hidden = np.zeros(base.shape[:-1] + (len(privileged.FEATURES),))  # masked for the actor
        aug = np.concatenate([obs, base, est, hidden], -1).astype(np.float32)
        flat = self.vecnorm.normalize_obs(aug.reshape(-1, aug.shape[-1]))
        r, _ = self.model.predict(flat, deterministic=True)
        r = np.clip(r, -1, 1).reshape(base.shape)
        return np.clip(base + self.args.scale * r, -1, 1).astype(np.float32)


def main(argv=None):
    args = parse_args(argv)
    import torch

    torch.set_num_threads(args.torch_threads)
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from formation_env.analysis import stats
    from formation_env.analysis.stats import SEEDS
    from formation_env.scenario import load_scenario
    from training import learning_eval

    sc = load_scenario(args.scenario)
    start = time.time()
    first = SEEDS["training"][0] + 1000 * args.seed + 500
    raw = make_vec_env(args, sc, first)
    venv = VecNormalize(VecMonitor(raw), norm_obs=True, norm_reward=True, gamma=args.gamma)
    arch = [int(x) for x in args.net_arch.split(",") if x]
    model = PPO(masked_policy(raw.F), venv, learning_rate=args.learning_rate,
                n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs,
                gamma=args.gamma, seed=args.seed, device="cpu", verbose=0,
                policy_kwargs=dict(net_arch=dict(pi=arch, vf=arch),
                                   log_std_init=args.log_std_init))
    model.learn(args.total_timesteps)
    wall = time.time() - start
    print(f"trained {model.num_timesteps} agent-steps in {wall:.0f} s", flush=True)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    venv.training = False
    np.savez(out / "actor.npz", **actor_weights(model),
             obs_mean=venv.obs_rms.mean, obs_var=venv.obs_rms.var)
    result = dict(args=vars(args), wall_s=wall, num_timesteps=int(model.num_timesteps))
    if args.eval_episodes:
        seeds = range(learning_eval.HELD_OUT.start,
                      learning_eval.HELD_OUT.start + args.eval_episodes)
        f = learning_eval.figures(ResidualActorPolicy(model, venv, args, sc), sc, seeds)
        result.update({k: np.asarray(v, float).tolist() for k, v in f.items()})
        print(f"held-out IQM rejection_score {stats.iqm(f['rejection_score']) * 1e3:.3f} mm, "
              f"settled formation RMS {stats.iqm(f['settled_formation_rms']) * 1e3:.3f} mm",
              flush=True)
    (out / "eval.json").write_text(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
