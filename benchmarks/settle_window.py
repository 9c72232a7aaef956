"""The settled window of a scenario: the binned formation error after a switch, and the rule.

    python -m benchmarks.settle_window --scenario paper_disturbed --episodes 32

Runs the scenario's reference controller with its tuned gains (the privileged oracle's loop)
with every disturbance off, on the tuning seeds, and prints the RMS formation error binned by
the time since the start or a switch (2 s bins, :func:`formation_env.analysis.tasks.
binned_error`), beside the same for the other controllers asked for (``--compare``, on the
disturbed scenario), and the window the rule gives
(:func:`formation_env.analysis.tasks.settled_after`: the first bin from which the undisturbed
loop stays below :data:`~formation_env.analysis.tasks.SETTLED_TOLERANCE`), against the
scenario's ``reward.steady_after``.
"""

from __future__ import annotations

import argparse

from baselines.rollout import rollout
from formation_env import policies
from formation_env.analysis import stats, tasks
from formation_env.scenario import load_scenario

CALM = {"payload": [0.0, 0.0], "viscous": [0.0, 0.0], "coulomb": [0.0, 0.0],
        "torque_bias": [0.0, 0.0], "torque_amplitude": [0.0, 0.0],
        "torque_bias_nm": [0.0, 0.0], "torque_amplitude_nm": [0.0, 0.0]}


def undisturbed(scenario):
    """The scenario with every disturbance off."""
    return load_scenario(scenario, disturbance=CALM)


def binned(scenario, name, seeds):
    """:func:`tasks.binned_error` of policy ``name`` (a ``make_policy`` name, ``tuned-*``)."""
    pol = policies.make_policy(name.removeprefix("tuned-"), scenario,
                               tuned=name.startswith("tuned-"))
    ep = rollout(scenario, pol, seeds)
    return tasks.binned_error(ep.time, ep.alive, ep.active_zone, ep.formation_error)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="paper_disturbed")
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--compare", nargs="*", default=["tuned-observer", "oracle",
                                                    "tuned-reference"])
    args = p.parse_args(argv)
    sc = load_scenario(args.scenario)
    seeds = list(stats.SEEDS["tuning"])[:args.episodes]
    edges, floor, count = binned(undisturbed(sc), "tuned-reference", seeds)
    rows = {"undisturbed tuned-reference (the rule's loop)": floor}
    for name in args.compare:
        rows[f"{name} (undisturbed)"] = binned(undisturbed(sc), name, seeds)[1]
        rows[f"{name}"] = binned(sc, name, seeds)[1]
    head = ["loop"] + [f"{a:g}-{b:g} s" for a, b in zip(edges[:-1], edges[1:])]
    print(f"{args.scenario}, seeds {seeds[0]}..{seeds[-1]}: RMS formation error [mm] by time "
          f"since the start or a switch")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    print("| samples per episode | " + " | ".join(f"{c:.0f}" for c in count) + " |")
    for label, rms in rows.items():
        print(f"| {label} | " + " | ".join(f"{1e3 * v:.3f}" for v in rms) + " |")
    rule = tasks.settled_after(edges, floor)
    print(f"rule (below {1e3 * tasks.SETTLED_TOLERANCE:g} mm from then on): steady_after = "
          f"{rule:g} s; the scenario's reward.steady_after = {sc.reward.steady_after:g} s")


if __name__ == "__main__":
    main()
