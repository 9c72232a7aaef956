"""Throughput of two peer multi-agent environments, measured on this machine.

Lets the benchmark script print our figures side by side with those of peers
measured in the same run, rather than against numbers from another machine.

Peers (optional dependencies, imported lazily so this module always imports):

* MPE2 ``simple_spread`` (v4; v3 before mpe2 1.2; PettingZoo parallel API, numpy physics).
* VMAS ``navigation`` (vectorised torch physics) with its agents switched to
  differential-drive dynamics.

Conventions, shared with our own benchmark:

* random actions are pre-sampled in blocks with numpy (one RNG call per block),
  so the action-sampling cost is small and the same for every env;
* each function warms up briefly, then steps for about ``seconds`` of
  wall-clock measured with ``time.perf_counter``;
* an *env-step* is one joint step of all agents of one environment; an
  *agent-step* is one agent's share of it (env-steps * n_agents).

Run ``python -m benchmarks.peers`` to print the figures.
"""

from __future__ import annotations

import time

import numpy as np

__all__ = [
    "available",
    "uniform_actions",
    "mpe2_parallel_env_steps_per_s",
    "vmas_agent_steps_per_s",
    "vmas_env_steps_per_s",
]

N_AGENTS = 3
MPE2_MAX_CYCLES = 25
WARMUP_S = 0.25
ACTION_BLOCK = 1024  # steps of actions pre-sampled per numpy call


def uniform_actions(rng, out, bound=1.0):
    """Fill the float32 array ``out`` in place with actions uniform in ``[-bound, bound)``:
    one RNG call and no float64 temporary (the shared action-sampling cost of every runner)."""
    rng.random(out=out, dtype=np.float32)
    out *= np.float32(2.0 * bound)
    out -= np.float32(bound)
    return out


def _simple_spread():
    """MPE2's ``simple_spread`` module: ``simple_spread_v4`` since mpe2 1.2 (the same env,
    renamed), ``simple_spread_v3`` before."""
    import importlib

    try:
        return importlib.import_module("mpe2.simple_spread_v4")
    except ModuleNotFoundError:
        return importlib.import_module("mpe2.simple_spread_v3")


def available() -> dict[str, bool]:
    """Which peers can be imported here: ``{"mpe2": bool, "vmas": bool}``."""
    out = {}
    for name, load in (("mpe2", _simple_spread), ("vmas", lambda: __import__("vmas"))):
        try:
            load()
        except Exception:  # ImportError, or a broken install of a dependency
            out[name] = False
        else:
            out[name] = True
    return out


# --------------------------------------------------------------------------- MPE2


def _mpe2_run(env, agents, act_dim, rng, duration):
    """Step ``env`` for about ``duration`` seconds; return (env_steps, elapsed)."""
    n = len(agents)
    block = rng.random((ACTION_BLOCK, n, act_dim), dtype=np.float32)
    i = 0
    steps = 0
    t0 = time.perf_counter()
    end = t0 + duration
    while True:
        if i == ACTION_BLOCK:
            rng.random(out=block, dtype=np.float32)
            i = 0
        row = block[i]
        i += 1
        env.step({agents[j]: row[j] for j in range(n)})
        steps += 1
        if not env.agents:  # every agent terminated or truncated
            env.reset()
        if (steps & 15) == 0 and time.perf_counter() >= end:
            break
    return steps, time.perf_counter() - t0


def mpe2_parallel_env_steps_per_s(seconds: float = 2.0, seed: int = 0) -> float:
    """Env-steps/s of MPE2 ``simple_spread`` (3 agents, continuous, 25 cycles).

    Uses the PettingZoo parallel API; one ``env.step`` of all agents counts as
    one env-step. Resets (every 25 steps) are inside the timed loop.
    """
    env = _simple_spread().parallel_env(
        N=N_AGENTS, continuous_actions=True, max_cycles=MPE2_MAX_CYCLES
    )
    try:
        env.reset(seed=seed)
        agents = list(env.possible_agents)
        spaces = [env.action_space(a) for a in agents]
        act_dim = int(spaces[0].shape[0])
        # Box(0, 1, (5,)) for every agent in this version; sampling relies on it.
        for sp in spaces:
            if sp.shape != (act_dim,) or np.any(sp.low != 0) or np.any(sp.high != 1):
                raise RuntimeError(f"unexpected MPE2 action space {sp}")
        rng = np.random.default_rng(seed)
        _mpe2_run(env, agents, act_dim, rng, WARMUP_S)
        env.reset(seed=seed)
        steps, elapsed = _mpe2_run(env, agents, act_dim, rng, seconds)
    finally:
        env.close()
    return steps / elapsed


# --------------------------------------------------------------------------- VMAS


def _vmas_diff_drive_navigation():
    """VMAS ``navigation`` scenario whose agents use ``DiffDrive`` dynamics.

    The navigation scenario of vmas 1.5.x takes no dynamics argument (its
    agents are built with the default ``Holonomic``). We subclass it and, after
    the stock ``make_world``, give every agent ``DiffDrive(world)``. Both
    dynamics need 2 actions (DiffDrive: forward speed, angular speed), so the
    action size and ``u_range`` the scenario set stay valid, and VMAS agents are
    rotatable by default; this is what passing ``dynamics=DiffDrive(world)`` to
    ``Agent(...)`` would do (as vmas' own ``debug/diff_drive`` scenario does).
    """
    from vmas.scenarios.navigation import Scenario as Navigation
    from vmas.simulator.dynamics.diff_drive import DiffDrive

    class DiffDriveNavigation(Navigation):
        def make_world(self, batch_dim, device, **kwargs):
            world = super().make_world(batch_dim, device, **kwargs)
            for agent in world.agents:
                dyn = DiffDrive(world, integration="rk4")
                if dyn.needed_action_size != agent.action_size:
                    raise RuntimeError("DiffDrive action size mismatch")
                dyn.agent = agent
                agent.dynamics = dyn
            return world

    return DiffDriveNavigation()


def _vmas_run(num_envs: int, seconds: float, seed: int):
    """Return (vector_steps, elapsed, n_agents) for DiffDrive navigation."""
    import torch
    from vmas import make_env

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        env = make_env(
            _vmas_diff_drive_navigation(),
            num_envs=num_envs,
            device="cpu",
            continuous_actions=True,
            seed=seed,
            n_agents=N_AGENTS,
        )
        env.reset()
        n = env.n_agents
        act_dim = [int(a.action_size) for a in env.agents]
        if len(set(act_dim)) != 1:
            raise RuntimeError(f"unexpected VMAS action sizes {act_dim}")
        act_dim = act_dim[0]
        u_range = float(env.agents[0].u_range)
        rng = np.random.default_rng(seed)
        # Uniform in [-u_range, u_range]; no resets (navigation has an
        # infinite horizon here, and done envs keep stepping).
        block_len = max(1, min(ACTION_BLOCK, (1 << 22) // (num_envs * n * act_dim)))

        def new_block():
            a = np.empty((block_len, n, num_envs, act_dim), dtype=np.float32)
            return torch.from_numpy(uniform_actions(rng, a, u_range))

        def run(duration):
            block = new_block()
            i = 0
            steps = 0
            t0 = time.perf_counter()
            end = t0 + duration
            while True:
                if i == block_len:
                    block = new_block()
                    i = 0
                row = block[i]
                i += 1
                env.step([row[j] for j in range(n)])
                steps += 1
                if time.perf_counter() >= end:
                    break
            return steps, time.perf_counter() - t0

        with torch.no_grad():
            run(WARMUP_S)
            steps, elapsed = run(seconds)
    finally:
        torch.set_num_threads(prev_threads)
    return steps, elapsed, n


def vmas_agent_steps_per_s(num_envs: int, seconds: float = 2.0, seed: int = 0) -> float:
    """Agent-steps/s of VMAS DiffDrive navigation (3 agents, CPU, 1 torch thread).

    = num_envs * n_agents * vector_steps / elapsed.
    """
    steps, elapsed, n = _vmas_run(num_envs, seconds, seed)
    return num_envs * n * steps / elapsed


def vmas_env_steps_per_s(num_envs: int = 1, seconds: float = 2.0, seed: int = 0) -> float:
    """Env-steps/s of VMAS DiffDrive navigation (= num_envs * vector_steps / s)."""
    steps, elapsed, _ = _vmas_run(num_envs, seconds, seed)
    return num_envs * steps / elapsed


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    av = available()
    print(f"peers available: {av}")
    if av["mpe2"]:
        r = mpe2_parallel_env_steps_per_s(args.seconds, args.seed)
        print(f"MPE2 simple_spread (N=3, continuous): {r:12,.0f} env-steps/s")
    if av["vmas"]:
        for ne in (1, 64, 1024):
            r = vmas_agent_steps_per_s(ne, args.seconds, args.seed)
            print(
                f"VMAS navigation DiffDrive num_envs={ne:5d}: "
                f"{r / N_AGENTS:12,.0f} env-steps/s  {r:12,.0f} agent-steps/s"
            )
