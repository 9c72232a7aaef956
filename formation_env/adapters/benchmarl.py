"""BenchMARL task for the formation env: MAPPO, IPPO, MASAC, ... on any scenario.

.. code-block:: python

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from formation_env.adapters.benchmarl import FormationTask, experiment_config

    experiment = Experiment(
        task=FormationTask.from_scenario("paper_disturbed"),   # residual=True: on the reference
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(), critic_model_config=MlpConfig.get_from_yaml(),
        seed=0, config=experiment_config(max_n_frames=200_000))
    experiment.run()

The env reaches BenchMARL through TorchRL's ``PettingZooWrapper`` with
``info_mode="numeric"`` (TorchRL turns every info value into a tensor), the global state
``env.state()`` for centralised critics (MAPPO, MASAC) and one group ``"robot"`` of all robots.
Actions are continuous only.  With ``residual=True`` the agents act through
:class:`formation_env.wrappers.ResidualParallelEnv`: their action is a residual on the paper's
controller (zero reproduces it), observations carry the residual features.

Needs ``benchmarl`` (which pins ``torchrl<0.12``, so it gets its own venv: README,
compatibility table; ``.ci/benchmarl.sh``).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np

import formation_env

try:
    from benchmarl.environments.common import TaskClass
    from pettingzoo.utils import BaseParallelWrapper
    from torchrl.data import Composite
    from torchrl.envs import EnvBase, PettingZooWrapper
except ImportError as exc:  # one line naming what to install instead of a deep traceback
    raise ImportError(f"formation_env.adapters.benchmarl needs BenchMARL ({exc.name} is "
                      f"missing): pip install torch==2.13.0 first, then benchmarl; see the "
                      f"README's compatibility table") from None

DEFAULTS = dict(scenario="paper", max_cycles=None, residual=False, residual_scale=0.3,
                residual_features="reference,disturbance,integral", overrides={},
                info_keys=(), deal_robots=False)


class _InfoKeys(BaseParallelWrapper):
    """Only the info keys ``keep``: TorchRL copies every info value into a tensor at every
    step (about 0.1 ms per key and agent), and BenchMARL's training uses none of them."""

    def __init__(self, env, keep):
        super().__init__(env)
        self.keep = tuple(keep)

    def _filter(self, infos):
        return {a: {k: info[k] for k in self.keep} for a, info in infos.items()}

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, self._filter(infos)

    def step(self, actions):
        *out, infos = self.env.step(actions)
        return (*out, self._filter(infos))

    def state(self):
        return self.env.state()


class _DealRobots(BaseParallelWrapper):
    """Each reset deals the robots to random start slots (the reset option ``robot_order``),
    drawn from a generator seeded by the first seeded reset (then by the previous draws), so
    that a scenario without random start poses or disturbances (``six_robots``) still gives
    different episodes."""

    def __init__(self, env):
        super().__init__(env)
        self._rng = np.random.default_rng(0)

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng([seed, 13])
        order = self._rng.permutation(len(self.env.possible_agents))
        return self.env.reset(seed=seed, options={**(options or {}), "robot_order": order})

    def state(self):
        return self.env.state()


def make_parallel_env(config: dict):
    """The PettingZoo env a :class:`FormationTask` with ``config`` wraps (numeric infos)."""
    cfg = {**DEFAULTS, **config}
    env = formation_env.parallel_env(cfg["scenario"], max_cycles=cfg["max_cycles"],
                                     info_mode="numeric", **dict(cfg["overrides"]))
    if cfg["residual"]:
        from formation_env.wrappers import ResidualParallelEnv

        features = [f for f in str(cfg["residual_features"]).split(",") if f]
        env = ResidualParallelEnv(env, scale=cfg["residual_scale"], features=features)
    if cfg["deal_robots"]:
        env = _DealRobots(env)
    return _InfoKeys(env, cfg["info_keys"])


class FormationTask(TaskClass):
    """A formation scenario as a BenchMARL task.  ``config`` keys (all optional):
    ``scenario`` (built-in name or file), ``max_cycles``, ``residual`` (bool),
    ``residual_scale``, ``residual_features`` (comma-separated), ``overrides`` (scenario
    overrides, e.g. ``{"terminate_on_collision": False}``), ``info_keys`` (the infos passed
    on, default none: they cost TorchRL time at every step and training reads none; e.g.
    ``("formation_error", "collision")`` to log them), ``deal_robots`` (bool: every reset deals
    the robots to random start slots, the reset option ``robot_order``)."""

    @classmethod
    def from_scenario(cls, scenario="paper", **config) -> FormationTask:
        unknown = sorted(set(config) - set(DEFAULTS))
        if unknown:
            raise ValueError(f"FormationTask: unknown config keys {unknown}; known: "
                             f"{sorted(DEFAULTS)}")
        name = str(scenario) + ("_residual" if config.get("residual") else "")
        return cls(name, {**copy.deepcopy(DEFAULTS), **config, "scenario": scenario})

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device) -> Callable[[], EnvBase]:
        config = copy.deepcopy(self.config)
        return lambda: PettingZooWrapper(make_parallel_env(config), return_state=True,
                                         use_mask=False, seed=seed, device=device)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        cfg = {**DEFAULTS, **self.config}  # as make_parallel_env builds it
        if cfg["max_cycles"] is not None:
            return int(cfg["max_cycles"])
        return formation_env.load_scenario(cfg["scenario"], **dict(cfg["overrides"])).max_steps

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def _only(self, env: EnvBase, keep: str) -> Composite:
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for key in list(spec[group].keys()):
                if key != keep:
                    del spec[group][key]
        if "state" in spec.keys():
            del spec["state"]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._only(env, "observation")

    def info_spec(self, env: EnvBase) -> Composite:
        return self._only(env, "info")

    def state_spec(self, env: EnvBase) -> Composite:
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_mask_spec(self, env: EnvBase):
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    @staticmethod
    def env_name() -> str:
        return "formation_env"


def experiment_config(**overrides):
    """BenchMARL's default ``ExperimentConfig`` with what runs here out of the box: CSV logs
    only (no wandb), no rendering, the given fields replaced (e.g. ``max_n_frames``)."""
    from benchmarl.experiment import ExperimentConfig

    cfg = ExperimentConfig.get_from_yaml()
    cfg.loggers = ["csv"]
    cfg.render = False
    for key, value in overrides.items():
        if not hasattr(cfg, key):
            raise ValueError(f"experiment_config: {key!r} is not an ExperimentConfig field")
        setattr(cfg, key, value)
    return cfg
