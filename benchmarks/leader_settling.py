"""How the leader task's formation error decays after a switch: the binned error, the steady
error by path type, and the share of switches a settle threshold counts as settled.

    python benchmarks/leader_settling.py --episodes 10 --missions 100   # the tables of the docs
    python benchmarks/leader_settling.py --missions 100 --family generated_spaced --scenarios

Every decision takes ``--rule``; the formation error (``measurements``' ``formation_error``, the
RMS follower shape error) is recorded at every step after each switch until the next zone
entry or the episode's end.  Printed: per scenario set, the error's median and 90th percentile
in 2 s bins of the time since the switch; the *steady* error, the median over switches of the
segment's minimum over its last ``--tail`` seconds (the switches whose segment lasts longer than
``--tail`` plus 12 s), by path type (``line``, ``waypoints``, ``circle``); and the share of
switches that settle (below the threshold until the segment's end) for each threshold of
``--thresholds``.  Each of ``--scenarios`` (default: six_robots) runs
``--episodes`` seeds; then ``--missions`` missions of ``--family``, seeds ``--first-seed``
onwards (the held-out range of ``training/evaluate_leader.py``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def switch_traces(scenario, seed, rule, **env_kwargs):
    """The formation error after each switch of one episode: a list of ``(t, e)`` arrays
    (seconds since the switch, metres), one per decision, in order."""
    from formation_env.envs.leader_choice import LeaderSelectVecEnv

    venv = LeaderSelectVecEnv(scenario, 1, autoreset=False, **env_kwargs)
    venv.compiled_segments = False  # the Python loop, so each step's error can be read
    sim, record = venv.sim, []
    evaluate = sim.evaluate

    def recording(action):
        out = evaluate(action)
        record.append((float(sim.time[0]), float(out[1]["formation_error"][0])))
        return out

    sim.evaluate = recording
    venv.reset(seed=[seed])
    traces, done = [], False
    while not done:
        start = float(sim.time[0])
        record.clear()
        _, _, term, trunc, _ = venv.step(venv.rule_actions(rule))
        done = bool(term[0] or trunc[0])
        # the step that entered the next zone measured the next formation: drop it
        rows = np.array(record[:-1] if not done else record).reshape(-1, 2)
        traces.append(np.stack([rows[:, 0] - start, rows[:, 1]], -1))
    return traces


def summarise(name, traces, kinds, tail, thresholds, bins):
    print(f"\n## {name}: {len(traces)} switches")
    t = np.concatenate([tr[:, 0] for tr in traces])
    e = np.concatenate([tr[:, 1] for tr in traces])
    edges = np.arange(0.0, bins + 2.0, 2.0)
    print("| time since switch [s] | switches | median error [m] | 90th pct [m] |")
    print("|---|---|---|---|")
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (t >= lo) & (t < hi)
        if sel.any():
            live = sum(1 for tr in traces if len(tr) and tr[-1, 0] >= lo)
            print(f"| {lo:.0f}-{hi:.0f} | {live} | {np.median(e[sel]):.3f} | "
                  f"{np.percentile(e[sel], 90):.3f} |")
    print("\nsteady error: the minimum over the segment's last "
          f"{tail:.0f} s (segments longer than {tail + 12:.0f} s)")
    print("| path | switches | median [m] | 90th pct [m] | max [m] |")
    print("|---|---|---|---|---|")
    for kind in sorted(set(kinds)):
        vals = [tr[tr[:, 0] >= tr[-1, 0] - tail, 1].min() for tr, k in zip(traces, kinds)
                if k == kind and len(tr) and tr[-1, 0] > tail + 12]
        if vals:
            print(f"| {kind} | {len(vals)} | {np.median(vals):.3f} | "
                  f"{np.percentile(vals, 90):.3f} | {np.max(vals):.3f} |")
    print("\nsettled (below the threshold from some step to the segment's end):")
    print("| threshold [m] | settled | median settle time [s] |")
    print("|---|---|---|")
    for thr in thresholds:
        times = []
        for tr in traces:
            above = np.flatnonzero(tr[:, 1] >= thr)
            if not len(above):
                times.append(tr[0, 0] if len(tr) else np.nan)
            elif above[-1] < len(tr) - 1:
                times.append(tr[above[-1] + 1, 0])
        print(f"| {thr:g} | {len(times)} of {len(traces)} | "
              f"{np.median(times) if times else float('nan'):.2f} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--missions", type=int, default=100)
    p.add_argument("--first-seed", type=int, default=1_000_000)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--rule", default="nearest_capable")
    p.add_argument("--tail", type=float, default=3.0)
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    p.add_argument("--bins", type=float, default=24.0, help="seconds the bins cover")
    p.add_argument("--family", default="generated")
    p.add_argument("--scenarios", nargs="*", default=["six_robots"])
    args = p.parse_args(argv)
    from formation_env.scenario import generate, load_scenario

    for name in args.scenarios:
        sc = load_scenario(name)
        traces = [tr for s in range(args.episodes) for tr in switch_traces(sc, s, args.rule)]
        summarise(f"{name}, {args.episodes} episodes", traces, [sc.path["type"]] * len(traces),
                  args.tail, args.thresholds, args.bins)
    if not args.missions:
        return
    fam = generate.family(args.family)
    traces, kinds = [], []
    for k in range(args.missions):
        seed = args.first_seed + k
        sc = fam.draw(seed)
        got = switch_traces(sc, seed, args.rule)
        traces += got
        kinds += [sc.path["type"]] * len(got)
    summarise(f"{args.family}, {args.missions} missions", traces, kinds, args.tail,
              args.thresholds, args.bins)


if __name__ == "__main__":
    main()
