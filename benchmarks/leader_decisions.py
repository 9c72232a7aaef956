"""Leader decisions per second: ``LeaderSelectVecEnv`` at several batch sizes beside the
``LeaderSelectWrapper`` of before (``benchmarks/legacy_leader.py``, a frozen copy), in one run.

    python benchmarks/leader_decisions.py                       # six_robots, B = 1, 64
    python benchmarks/leader_decisions.py --batch 1 64 256 --seconds 5
    python benchmarks/leader_decisions.py --scenario generated   # the family's first mission
    python benchmarks/leader_decisions.py --reform exchange      # six_robots without planning

Every env takes the ``--rule`` (default ``specialist``) at each decision; autoresets are
included (an episode's drive to its first decision counts as time, not as a decision).  Each
figure is the median of ``--repeats`` timed runs of ``--seconds`` each; the ratios are to the
legacy wrapper's median in the same run; the last column is the time spent in
``reform.plan`` per decision (median).  The planner's memo (``reform.MEMO_SIZE`` distinct
cases) is cleared before every timed run, so that no run replays the plans of an earlier one
(each repeat drives the same seeded episodes); ``--memo-size 0`` turns it off.
``--scenario generated`` times one fixed mission of the ``generated`` family (its mission 0
for seed 0), the same for both envs; ``--reform`` overrides the scenario's
``control.reform`` for both (``exchange``: no planned transitions; six_robots plans each one,
``reform.plan``, once per decision in the vector env and twice in the legacy wrapper, at the
switch and for the choice).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _timed_plans(run):
    """``run()``'s result and the seconds spent in ``reform.plan`` meanwhile."""
    from formation_env.planning import reform

    plan, spent = reform.plan, [0.0]

    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return plan(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - start

    reform.plan = timed
    try:
        return run(), spent[0]
    finally:
        reform.plan = plan


def legacy_rate(scenario, seconds, rule="specialist"):
    from benchmarks.legacy_leader import LeaderSelectWrapper
    from formation_env.planning import reform

    w = LeaderSelectWrapper(scenario)
    w.reset(seed=0)  # (compiles the planner's loops, if they are not in numba's cache)
    reform.clear_memo()

    def run():
        decisions, episode, start = 0, 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            w.reset(seed=episode)
            episode += 1
            done = False
            while not done:
                _, _, term, trunc, _ = w.step(w.rule_action(rule))
                decisions += 1
                done = term or trunc
        return decisions, time.perf_counter() - start

    (decisions, elapsed), planning = _timed_plans(run)
    return decisions / elapsed, planning / decisions


def vec_rate(scenario, num_envs, seconds, backend=None, rule="specialist"):
    from formation_env.planning import reform
    from formation_env.wrappers import LeaderSelectVecEnv

    venv = LeaderSelectVecEnv(scenario, num_envs, seed=0, backend=backend)
    venv.reset()
    venv.step(venv.rule_actions(rule))  # compile and warm up
    reform.clear_memo()

    def run():
        decisions, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            venv.step(venv.rule_actions(rule))
            decisions += num_envs
        return decisions, time.perf_counter() - start

    (decisions, elapsed), planning = _timed_plans(run)
    return decisions / elapsed, planning / decisions


def scenario_of(name, reform=None):
    """A built-in scenario (for ``generated`` the family's mission 0), with ``control.reform``
    overridden by ``reform`` unless it is None."""
    from formation_env.scenario import generate, load_scenario

    family = generate.family(name)
    scenario = load_scenario(name) if family is None else family.draw(family.mission_seed(0, 0))
    return scenario if reform is None else load_scenario(scenario, control={"reform": reform})


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default="six_robots")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 64])
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--backend", default=None)
    p.add_argument("--rule", default="specialist", choices=["specialist", "nearest_capable",
                                                             "min_travel"])
    p.add_argument("--reform", default=None, choices=["exchange", "planned"],
                   help="override the scenario's control.reform (both envs)")
    p.add_argument("--memo-size", type=int, default=None,
                   help="cases reform.plan keeps (reform.MEMO_SIZE; 0: none)")
    args = p.parse_args(argv)
    if args.memo_size is not None:
        from formation_env.planning import reform

        reform.MEMO_SIZE = args.memo_size
        reform.clear_memo()
    scenario = scenario_of(args.scenario, args.reform)
    rows = [("legacy LeaderSelectWrapper", 1,
             lambda: legacy_rate(scenario, args.seconds, args.rule))]
    rows += [("LeaderSelectVecEnv", b, lambda b=b: vec_rate(scenario, b, args.seconds,
                                                           args.backend, args.rule))
             for b in args.batch]
    medians = []
    for _ in range(args.repeats):  # interleaved, so machine noise hits every row alike
        medians.append([run() for _, _, run in rows])
    rates = [statistics.median(r for r, _ in col) for col in zip(*medians)]
    planning = [statistics.median(p for _, p in col) for col in zip(*medians)]
    reform = "" if args.reform is None else f", control.reform = {args.reform}"
    print(f"scenario {args.scenario}{reform}, rule {args.rule}, {args.repeats} x "
          f"{args.seconds:g} s per row")
    print("| env | B | decisions/s (median) | x legacy | planning, ms per decision (median) |")
    print("|---|---|---|---|---|")
    for (name, b, _), rate, plan in zip(rows, rates, planning):
        print(f"| {name} | {b} | {rate:.1f} | {rate / rates[0]:.0f} | {1e3 * plan:.2f} |")
    return rates


if __name__ == "__main__":
    main()
