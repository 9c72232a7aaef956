"""Multi-agent PPO on Ray RLlib: the formation env from one machine to a Ray cluster.

    python training/train_rllib.py                                   # local, 1 env runner
    python training/train_rllib.py --num-env-runners 2 --iterations 50
    python training/train_rllib.py --address auto --num-env-runners 32 --num-envs-per-runner 4
    python training/train_rllib.py --resume                          # the latest checkpoint
    python training/train_rllib.py --resume runs/rllib/checkpoints/iter_000010 --iterations 20

Needs its own venv (Ray RLlib pins gymnasium 1.2.2; see docs/scaling.md)::

    python3 -m venv .venv-rllib && .venv-rllib/bin/pip install torch==2.13.0 \\
        && .venv-rllib/bin/pip install "ray[rllib]==2.61.0" pettingzoo -e .

The env is ``formation_env.parallel_env(scenario, max_cycles, **overrides)`` behind RLlib's
``ParallelPettingZooEnv`` and ``register_env``: every env runner (a Ray actor, on this machine or
any node of a cluster) builds its own copy from the plain ``env_config`` dict, so workers need
formation_env importable (installed, or shipped with ``--ship-code``).  One policy (RLModule
``shared``) acts for every robot -- parameter sharing, as in train_residual.py -- or, with
``--policy-per-robot``, one per robot (modules ``robot_0 .. robot_{N-1}``).  Actions are the
env's normalised wheel torques, or with ``--residual-scale s > 0`` residuals on the paper's
controller (:class:`formation_env.wrappers.ResidualWrapper`).

``--iterations`` is the total number of RLlib training iterations (each samples ``--train-batch``
env-steps, that many steps of every robot); ``--resume`` continues a run up to it.  Every
``--checkpoint-every`` iterations (and at the end) the algorithm is saved with RLlib's own
``save_to_path`` to ``<checkpoint-dir>/iter_<n>`` and ``latest.json`` names it (written
atomically).  ``--resume``
rebuilds the algorithm from *this* command line (so a run may resume with more env runners, or
on a cluster) and loads the checkpoint's weights, optimiser and counters with
``restore_from_path``.  At the end the deterministic policy and :class:`ReferencePolicy` run
``--eval-episodes`` seeded episodes of the plain scenario (no training overrides) in this
process and the table of :mod:`formation_env.analysis.metrics` figures is printed and saved as
``eval.json`` beside the checkpoints.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import socket
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@dataclass
class Args:
    # environment (what every env runner builds)
    scenario: str = "paper_disturbed"  # randomised plant: there is something to learn
    max_cycles: int = 0  # 0: the scenario's full path (800 steps for paper)
    # scenario overrides for training only (JSON); evaluation uses the plain scenario.  Every
    # step's reward is negative, so ending an episode by a collision would pay: train without
    # that termination (the collision penalty stays), as train_residual.py does.
    train_overrides: str = '{"terminate_on_collision": false}'
    residual_scale: float = 0.0  # > 0: actions are residuals on ReferencePolicy, this scale
    residual_features: str = "reference,disturbance,integral"  # with --residual-scale
    policy_per_robot: bool = False  # one RLModule per robot instead of one shared
    # Ray
    address: str = ""  # "": a private local Ray; "auto" or "ray://head:10001": a cluster
    num_cpus: int = 0  # local Ray only: CPUs to offer (0: all of this machine's)
    ship_code: bool = False  # upload formation_env to the cluster (runtime_env py_modules)
    num_env_runners: int = 1  # sampling actors
    num_envs_per_runner: int = 1  # envs stepped in one batch by each runner
    num_cpus_per_env_runner: float = 1.0
    num_learners: int = 0  # 0: learn in this (the driver's) process
    sample_timeout_s: float = 120.0  # a runner that takes longer than this fails the iteration
    # PPO
    iterations: int = 20  # total, counting those of a resumed run
    train_batch: int = 4000  # env-steps per iteration (x robots agent-steps)
    minibatch: int = 500
    num_epochs: int = 5
    lr: float = 3e-4
    gamma: float = 0.97
    lambda_: float = 0.95
    clip_param: float = 0.2
    vf_clip_param: float = 100.0
    entropy_coeff: float = 0.0
    hiddens: str = "64,64"
    seed: int = 0
    # bookkeeping
    checkpoint_dir: str = "runs/rllib/checkpoints"
    checkpoint_every: int = 5  # iterations; 0: only at the end
    resume: str = ""  # a checkpoint path, or "latest" (bare --resume): latest.json of the dir
    eval_episodes: int = 3  # 0: no evaluation
    eval_seed: int = 10_000  # first evaluation seed
    eval_max_cycles: int = 0  # 0: the full path


HELP = {
    "resume": "continue from a checkpoint directory; bare --resume: the latest in "
              "--checkpoint-dir",
    "address": "Ray address: empty for a private local Ray, 'auto' or 'ray://host:10001'",
}


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.rstrip("_").replace("_", "-")
        if f.name == "resume":
            p.add_argument(flag, dest=f.name, nargs="?", const="latest", default=f.default,
                           help=HELP["resume"])
        elif f.type == "bool":
            p.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction,
                           default=f.default)
        else:
            kind = {"int": int, "float": float, "str": str}[f.type]
            p.add_argument(flag, dest=f.name, type=kind, default=f.default,
                           help=HELP.get(f.name, f"default {f.default!r}"))
    return Args(**vars(p.parse_args(argv)))


# --- quieter logs (before Ray is imported) -------------------------------------------------------

# for every Ray worker (runtime_env); PYTHONHASHSEED: iteration over sets alike in every run
QUIET_ENV = {"PYTHONWARNINGS": "ignore::DeprecationWarning", "PYTHONHASHSEED": "0"}
os.environ.setdefault("PYTHONWARNINGS", QUIET_ENV["PYTHONWARNINGS"])
warnings.filterwarnings("ignore", category=DeprecationWarning)
NOISY_LOGGERS = ("ray", "ray.rllib", "ray.tune", "ray.train", "ray._common.deprecation")


def quiet_logs():
    for name in NOISY_LOGGERS:
        logging.getLogger(name).setLevel(logging.ERROR)


try:
    import ray  # noqa: E402
    import torch  # noqa: E402
except ModuleNotFoundError as _exc:  # one line naming the extra, not a traceback
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from formation_env.extras import message

    raise SystemExit(f"error: {message(_exc.name or 'ray', 'train_rllib.py')}") from None
from ray.rllib.algorithms.ppo import PPOConfig  # noqa: E402
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig  # noqa: E402
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec  # noqa: E402
from ray.rllib.core.rl_module.rl_module import RLModuleSpec  # noqa: E402
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv  # noqa: E402
from ray.tune.registry import register_env  # noqa: E402

import formation_env  # noqa: E402

ENV_NAME = "formation_env_parallel"
SHARED = "shared"

# Ray pickles the env creator, the policy mapping function (and the checkpointed config) by
# reference when they live in an importable module; cluster workers do not have this file, so
# send this module's functions by value.  (As a script, __main__ is sent by value anyway.)
if __name__ != "__main__":
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


# --- the env, as every env runner builds it ------------------------------------------------------


class OrderedParallelPettingZooEnv(ParallelPettingZooEnv):
    """RLlib's wrapper keeps the agents as a ``set``, so their order (hence the order of
    observations in a batch) depends on the process's hash seed; keep the env's own order."""

    def __init__(self, env):
        super().__init__(env)
        self.agents = list(env.possible_agents)
        self.possible_agents = list(env.possible_agents)


def env_config(args: Args, training: bool = True) -> dict:
    """The plain, picklable description of the env that every worker rebuilds."""
    return dict(scenario=args.scenario, max_cycles=args.max_cycles or None,
                overrides=json.loads(args.train_overrides) if training else {},
                residual_scale=args.residual_scale,
                residual_features=[f for f in args.residual_features.split(",") if f])


def make_parallel_env(config) -> object:
    """``formation_env.parallel_env`` (plus ResidualWrapper) from an ``env_config`` dict."""
    import formation_env  # noqa: F401 - imported in the worker

    env = formation_env.parallel_env(scenario=config["scenario"],
                                     max_cycles=config.get("max_cycles"),
                                     **config.get("overrides", {}))
    if config.get("residual_scale", 0.0) > 0:
        env = formation_env.wrappers.ResidualWrapper(env, scale=config["residual_scale"],
                                                     features=config["residual_features"])
    return env


def env_creator(config):
    """What ``register_env`` calls in each env runner (``config`` is RLlib's EnvContext)."""
    return OrderedParallelPettingZooEnv(make_parallel_env(dict(config)))


def shared_policy(agent_id, episode, **kwargs):
    return SHARED


def own_policy(agent_id, episode, **kwargs):
    return agent_id


# --- Ray and the algorithm -----------------------------------------------------------------------


# A local Ray binds its gRPC servers (GCS, raylets, driver, workers) to the node's IP address,
# which Ray picks as the machine's network address unless "Ray clusters" are disabled (the
# Windows / macOS default): then it is 127.0.0.1 and Ray binds only the loopback.  Set in the
# environment so that every Ray process started from this one inherits it.
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
# Ray's token authentication (Ray >= 2.5x): every gRPC call needs the token Ray keeps in
# ~/.ray/auth_token (created on first use), so other users of this machine cannot use the
# loopback ports either.  An explicit RAY_AUTH_MODE in the environment is respected.
AUTH_ENV = {"RAY_AUTH_MODE": "token"}


def init_ray(args: Args):
    """A private local Ray ("local": never a stray cluster named by /tmp/ray) bound to the
    loopback only, with token authentication, or a cluster (``--address``: the explicit
    opt-in to the network; see docs/scaling.md for what it exposes).  A local Ray that would
    listen on anything but the loopback is shut down and refused (:func:`check_loopback`)."""
    runtime_env = {"env_vars": dict(QUIET_ENV)}
    if not args.address.startswith("ray://"):  # Ray Client sends runtime_env as JSON
        runtime_env["worker_process_setup_hook"] = quiet_logs
    if args.ship_code:
        runtime_env["py_modules"] = [os.path.dirname(formation_env.__file__)]
    local = not args.address
    if local:
        os.environ.update(LOOPBACK_ENV)
        for k, v in AUTH_ENV.items():
            os.environ.setdefault(k, v)
        try:  # read when Ray is imported: this process needs it too
            from ray._private import ray_constants

            ray_constants.ENABLE_RAY_CLUSTER = False
        except ImportError:  # another Ray version: check_loopback decides
            pass
    elif os.environ.get("RAY_AUTH_MODE") != "token":
        print("warning: connecting to a Ray cluster without token authentication "
              "(RAY_AUTH_MODE=token on every node and here): anyone who reaches its ports can "
              "run code on it; see docs/scaling.md", file=sys.stderr, flush=True)
    ray.init(address="local" if local else args.address,
             num_cpus=(args.num_cpus or None) if local else None,
             include_dashboard=False, logging_level=logging.ERROR, runtime_env=runtime_env,
             ignore_reinit_error=True)
    quiet_logs()
    if local:
        check_loopback()
    register_env(ENV_NAME, env_creator)  # before building (or restoring) an algorithm


def _process_tree(root: int) -> list[int]:
    children = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            children.setdefault(int(stat[stat.rindex(")") + 2:].split()[1]), []).append(int(d))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += children.get(pid, [])
    return out


def _address(hex_address: str, v6: bool) -> tuple[str, int]:
    ip, port = hex_address.split(":")
    raw = bytes.fromhex(ip)
    if v6:  # four host-order 32-bit words
        raw = b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
        return socket.inet_ntop(socket.AF_INET6, raw), int(port, 16)
    return socket.inet_ntop(socket.AF_INET, raw[::-1]), int(port, 16)


def listening_sockets(root: int | None = None) -> list[dict]:
    """Every listening TCP socket and bound UDP socket of process ``root`` (default: this one)
    and its descendants (Ray's GCS, raylet, workers): ``{address, port, pid, process}``, from
    ``/proc`` (Linux; an empty list elsewhere)."""
    if not Path("/proc/net/tcp").exists():
        return []
    owner = {}
    for pid in _process_tree(os.getpid() if root is None else root):
        try:
            name = Path(f"/proc/{pid}/comm").read_text().strip()
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                owner[target[8:-1]] = (pid, name)
    out = []
    for table, v6, udp in (("tcp", False, False), ("tcp6", True, False), ("udp", False, True),
                           ("udp6", True, True)):
        try:
            lines = Path(f"/proc/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if f[9] in owner and (udp or f[3] == "0A"):  # 0A: LISTEN
                address, port = _address(f[1], v6)
                out.append(dict(address=address, port=port, pid=owner[f[9]][0],
                                process=owner[f[9]][1], protocol=table))
    return out


def is_loopback(address: str) -> bool:
    import ipaddress

    ip = ipaddress.ip_address(address)
    if ip.version == 6 and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def check_loopback() -> None:
    """Refuse (shut Ray down, then ``SystemExit``) a local Ray with a socket that is not on
    the loopback, or a node address that is not 127.0.0.1."""
    node_ip = ray.util.get_node_ip_address()
    exposed = [s for s in listening_sockets() if not is_loopback(s["address"])]
    if node_ip != "127.0.0.1" or exposed:
        ray.shutdown()
        shown = ", ".join(f"{s['process']} on {s['address']}:{s['port']}" for s in exposed[:5])
        raise SystemExit(f"error: the local Ray is not private (node address {node_ip}"
                         f"{'; listening: ' + shown if shown else ''}); refusing to train. "
                         f"This Ray version ignores {list(LOOPBACK_ENV)}: see "
                         f"docs/scaling.md (a cluster is an explicit --address)")


def module_ids(args: Args) -> list[str]:
    if not args.policy_per_robot:
        return [SHARED]
    n = formation_env.load_scenario(args.scenario).num_robots
    return [f"robot_{i}" for i in range(n)]


def build_config(args: Args) -> PPOConfig:
    ids = module_ids(args)
    hiddens = [int(h) for h in args.hiddens.split(",") if h]
    return (
        PPOConfig()  # the new API stack: RLModule, Learner, EnvRunner
        .environment(ENV_NAME, env_config=env_config(args))
        .framework("torch")
        .env_runners(num_env_runners=args.num_env_runners,
                     num_envs_per_env_runner=args.num_envs_per_runner,
                     num_cpus_per_env_runner=args.num_cpus_per_env_runner,
                     rollout_fragment_length="auto",  # train_batch / (runners x envs)
                     sample_timeout_s=args.sample_timeout_s)
        .learners(num_learners=args.num_learners)
        .training(train_batch_size_per_learner=args.train_batch, minibatch_size=args.minibatch,
                  num_epochs=args.num_epochs, lr=args.lr, gamma=args.gamma,
                  lambda_=args.lambda_, clip_param=args.clip_param,
                  vf_clip_param=args.vf_clip_param, entropy_coeff=args.entropy_coeff)
        .multi_agent(policies=ids,  # a list, not a set: the same module order in every run
                     policy_mapping_fn=own_policy if args.policy_per_robot else shared_policy)
        .rl_module(rl_module_spec=MultiRLModuleSpec(
                       rl_module_specs={m: RLModuleSpec() for m in ids}),
                   model_config=DefaultModelConfig(fcnet_hiddens=hiddens,
                                                   vf_share_layers=False))
        .debugging(seed=args.seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=5)
    )


def deterministic_actions(algo, module_id: str, obs) -> np.ndarray:
    """The policy's mean action for observations ``(B, obs_dim)``, clipped to the action box."""
    module = algo.get_module(module_id)
    with torch.no_grad():
        out = module.forward_inference({"obs": torch.as_tensor(np.asarray(obs, np.float32))})
        dist = module.get_inference_action_dist_cls().from_logits(out["action_dist_inputs"])
        action = dist.to_deterministic().sample().cpu().numpy()
    return np.clip(action, -1.0, 1.0).astype(np.float32)


class RLlibPolicy:
    """A trained algorithm as a policy on the env: obs dict -> actions dict."""

    def __init__(self, algo, args: Args):
        self.algo, self.per_robot = algo, args.policy_per_robot

    def __call__(self, obs):
        names = list(obs)
        if not self.per_robot:
            act = deterministic_actions(self.algo, SHARED, np.stack([obs[a] for a in names]))
            return dict(zip(names, act))
        return {a: deterministic_actions(self.algo, a, obs[a][None])[0] for a in names}


# --- checkpoints ---------------------------------------------------------------------------------


def save_checkpoint(algo, ckpt_dir: Path) -> Path:
    path = Path(algo.save_to_path(str((ckpt_dir / f"iter_{algo.iteration:06d}").resolve())))
    tmp = ckpt_dir / "latest.json.tmp"
    tmp.write_text(json.dumps({"path": str(path), "iteration": algo.iteration}))
    os.replace(tmp, ckpt_dir / "latest.json")
    return path


def resolve_resume(args: Args) -> Path:
    if args.resume != "latest":
        path = Path(args.resume)
    else:
        latest = Path(args.checkpoint_dir) / "latest.json"
        if not latest.exists():
            raise SystemExit(f"--resume: no checkpoint yet ({latest} does not exist)")
        path = Path(json.loads(latest.read_text())["path"])
    if not path.is_dir():
        raise SystemExit(f"--resume: {path} is not a checkpoint directory")
    return path


# --- evaluation ----------------------------------------------------------------------------------

EVAL_COLUMNS = ("completed", "formation_error", "min_separation", "collisions", "return",
                "steps")


def run_episode(env, policy, seed: int) -> dict:
    """One seeded episode; figures from the infos through :mod:`formation_env.analysis.metrics`."""
    from formation_env.analysis import metrics

    names = env.possible_agents
    obs, infos = env.reset(seed=seed)
    pose, fe, collision, ret = [], [], [], 0.0
    while env.agents:
        obs, rewards, _, _, infos = env.step(policy(obs))
        pose.append([infos[a]["pose"] for a in names])
        fe.append(infos[names[0]]["formation_error"])
        collision.append(infos[names[0]]["collision"])
        ret += float(np.mean([rewards[a] for a in names]))  # as training/evaluate.py
    time_s = np.arange(1, len(fe) + 1) * env.unwrapped.dt
    separation = metrics.pairwise_distances(np.asarray(pose)[..., :2])
    return dict(seed=seed, completed=float(not collision[-1]), formation_error=float(np.mean(fe)),
                min_separation=metrics.separation_summary(time_s, separation, names)["min"],
                collisions=metrics.collision_summary(time_s, collision)["steps"],
                steps=len(fe), **{"return": ret})


def evaluate(algo, args: Args) -> dict:
    """ReferencePolicy and the trained policy on the same seeded episodes of the plain scenario."""
    plain = dataclasses.replace(args, max_cycles=args.eval_max_cycles)
    ref_env = formation_env.parallel_env(args.scenario, max_cycles=plain.max_cycles or None)
    policies = {"ReferencePolicy": (ref_env, formation_env.ReferencePolicy(ref_env)),
                "RLlib PPO": (make_parallel_env(env_config(plain, training=False)),
                              RLlibPolicy(algo, args))}
    seeds = range(args.eval_seed, args.eval_seed + args.eval_episodes)
    out = {}
    for name, (env, policy) in policies.items():
        rows = [run_episode(env, policy, s) for s in seeds]
        out[name] = dict(episodes=rows, **{k: float(np.mean([r[k] for r in rows]))
                                           for k in EVAL_COLUMNS})
    return out


def format_table(results: dict, episodes: int) -> str:
    lines = [f"{'policy':<16}{'completed':>10}{'formation err [m]':>18}{'min sep [m]':>13}"
             f"{'collisions':>12}{'return':>11}{'steps':>8}",
             ]
    # ranked by completed episodes, then return: a crash ends an episode early, with fewer
    # steps of cost, so its return alone can beat a completed episode's
    ranked = sorted(results.items(), key=lambda kv: (-kv[1]["completed"], -kv[1]["return"]))
    for name, r in ranked:
        lines.append(f"{name:<16}{r['completed']:>10.2f}{r['formation_error']:>18.4f}"
                     f"{r['min_separation']:>13.3f}{r['collisions']:>12.1f}{r['return']:>11.2f}"
                     f"{r['steps']:>8.0f}")
    lines.append(f"(means over {episodes} seeded episodes, ranked by completed, then return; "
                 f"completed: fraction of episodes not ended by a collision; formation error: "
                 f"episode mean of the RMS follower shape error; collisions: steps with "
                 f"overlapping bodies)")
    return "\n".join(lines)


def _finite(value):
    """A float for the JSON log, None when RLlib has none yet (no episode ended)."""
    return None if value is None or not math.isfinite(value) else float(value)


# --- main ----------------------------------------------------------------------------------------


def main(argv=None) -> int:
    args = parse_args(argv)
    ckpt_dir = Path(args.checkpoint_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    init_ray(args)
    try:
        algo = build_config(args).build_algo()
        if not args.address:
            check_loopback()  # the env runners and learner are up now too
        saved_at = None  # iteration of the newest checkpoint
        if args.resume:
            path = resolve_resume(args)
            algo.restore_from_path(str(path.resolve()))
            saved_at = algo.iteration
            print(f"resumed from {path} at iteration {algo.iteration}", flush=True)
        (ckpt_dir / "config.json").write_text(json.dumps(dataclasses.asdict(args), indent=2))
        n = formation_env.load_scenario(args.scenario).num_robots
        print(f"PPO on {args.scenario} ({n} robots, "
              f"{'one policy per robot' if args.policy_per_robot else 'one shared policy'}), "
              f"{args.num_env_runners} env runners x {args.num_envs_per_runner} envs", flush=True)

        with open(ckpt_dir / "progress.jsonl", "a") as log:
            while algo.iteration < args.iterations:
                t = time.perf_counter()
                result = algo.train()
                dt = time.perf_counter() - t
                er = result["env_runners"]
                row = dict(iteration=algo.iteration,
                           env_steps=int(er["num_env_steps_sampled"]),
                           agent_steps=int(sum(er["num_agent_steps_sampled"].values())),
                           env_steps_lifetime=int(result["num_env_steps_sampled_lifetime"]),
                           episode_return_mean=_finite(er.get("episode_return_mean")),
                           seconds=dt)
                log.write(json.dumps(row) + "\n")
                log.flush()
                ret = row["episode_return_mean"]
                print(f"iter {row['iteration']:4d}  env-steps {row['env_steps']:6d}  "
                      f"agent-steps {row['agent_steps']:6d}  return "
                      f"{'-' if ret is None else f'{ret:.4g}':>10}  "
                      f"{row['env_steps'] / dt:7.0f} env-steps/s", flush=True)
                if args.checkpoint_every and algo.iteration % args.checkpoint_every == 0:
                    print(f"checkpoint: {save_checkpoint(algo, ckpt_dir)}", flush=True)
                    saved_at = algo.iteration
        if saved_at != algo.iteration:
            print(f"checkpoint: {save_checkpoint(algo, ckpt_dir)}", flush=True)

        if args.eval_episodes:
            results = evaluate(algo, args)
            (ckpt_dir / "eval.json").write_text(json.dumps(results, indent=2))
            print(format_table(results, args.eval_episodes))
        algo.stop()
    finally:
        ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
