"""Long-run stability: saturating random actions for many steps stay finite, keep angles
wrapped, and keep memory flat (no growth from trails, render buffers or info histories).

    python -m benchmarks.long_run                      # 1,000,000 env-steps, batched (~minutes)
    python -m benchmarks.long_run --env-steps 20000    # the short version CI runs in tests

It steps ``BatchedFormationEnv`` with actions of +-1 (random signs, the worst case for the
torque saturation) through many autoresets, and a rendering ``parallel_env`` alongside (trails
are the only growing buffer there, and they are capped).  It prints the figures and exits
non-zero if any check fails.
"""

from __future__ import annotations

import argparse
import sys
import tracemalloc

import numpy as np

import formation_env

MEMORY_SLACK = 2 * 2**20  # bytes a long run may add to the traced heap after warm-up


def batched_run(env_steps: int, num_envs: int, scenario: str = "paper_disturbed", seed: int = 0):
    """Step ``num_envs`` envs until ``env_steps`` env-steps; return the figures of the run."""
    env = formation_env.BatchedFormationEnv(scenario, num_envs=num_envs)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    steps = max(env_steps // num_envs, 4)
    tracemalloc.start()
    worst_angle, episodes, finite = 0.0, 0, True
    for k in range(steps):
        if k == steps // 4:  # warmed up: every buffer that a step allocates is in use now
            base = tracemalloc.get_traced_memory()[0]
        actions = np.where(rng.random((num_envs, env.num_robots, 2)) < 0.5, -1.0, 1.0)
        obs, rewards, terminated, truncated, _ = env.step(actions)
        state = env.sim.state
        finite &= bool(np.isfinite(state).all() and np.isfinite(obs).all()
                       and np.isfinite(rewards).all())
        worst_angle = max(worst_angle, float(np.abs(state[..., 2]).max()))
        episodes += int(np.count_nonzero(terminated | truncated))
    growth = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    return dict(env_steps=steps * num_envs, episodes=episodes, finite=finite,
                max_abs_heading=worst_angle, memory_growth_bytes=int(growth))


def rendered_run(steps: int, scenario: str = "paper", seed: int = 0):
    """A ``parallel_env`` with ``rgb_array`` rendering of every step: memory must stay flat.

    Collision ends random episodes often; ``terminate_on_collision`` is off so that one episode
    runs long enough to fill the trails to their cap (1000 points per robot)."""
    env = formation_env.parallel_env(scenario, render_mode="rgb_array",
                                     terminate_on_collision=False)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    tracemalloc.start()
    frame = None
    for k in range(steps):
        if k == steps // 4:
            base = tracemalloc.get_traced_memory()[0]
        actions = {a: rng.choice([-1.0, 1.0], size=2) for a in env.possible_agents}
        env.step(actions)
        frame = env.render()
        if not env.agents:
            env.reset()
    growth = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    env.close()
    return dict(steps=steps, frame_shape=tuple(frame.shape), memory_growth_bytes=int(growth))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--env-steps", type=int, default=1_000_000)
    parser.add_argument("--num-envs", type=int, default=1000)
    parser.add_argument("--render-steps", type=int, default=3000)
    args = parser.parse_args(argv)
    batched = batched_run(args.env_steps, args.num_envs)
    rendered = rendered_run(args.render_steps)
    print(f"batched: {batched}")
    print(f"rendered: {rendered}")
    ok = (batched["finite"] and batched["max_abs_heading"] <= np.pi
          and batched["memory_growth_bytes"] < MEMORY_SLACK
          and rendered["memory_growth_bytes"] < MEMORY_SLACK)
    print("OK" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
