"""Re-formation and safety over held-out seeds: the targets of docs/safety.md.

For every case (scenario x re-formation x collision avoidance) the reference controller drives
``--episodes`` environments in one batched simulation, seeds ``--seed0 .. --seed0 + episodes -
1`` (default 30000-30099, never used while developing: that used seeds 0, 1000-1019 and
20000-20099), with the robots dealt
to random start slots (the leader in front) and the start poses jittered by up to 0.3 m and
0.2 rad, both drawn from the seed.  Per switch it measures, from the switch to the next one (or
the end): the old leader's least forward speed, every robot's largest heading angle to the
formation's direction (its "swing"), the peak reference speed over the cruise speed, whether a
reference point's path loops (its heading leaves +-90 degrees of the formation's: a path that
stays within them cannot cross itself), and the settling times of the formation error below
0.05 m against the current references and against the final slots.  Per episode: body
collisions, the closest approach, the least barrier value and the robot-steps whose filter
problem was infeasible (the least-violation fallback acted).

Then ``SafetyFilterWrapper`` under uniformly random actions on every built-in scenario, and the
filter's cost per batched step at ``B = 1024``.  Usage::

    python -m benchmarks.safety_eval --out docs/data/safety          # all, about 20 min
    python -m benchmarks.safety_eval --only paper --episodes 20      # a quick look
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import formation_env
from formation_env.core import formation, robot
from formation_env.core.simulation import Simulation
from formation_env.planning import reform

SETTLE = 0.05  # m


def crowded_scenario(n: int, shape: str = "wedge", spacing: float = 1.65):
    """``n`` robots in a ``shape`` at ``spacing`` [m] (1.65 m = 1.5 body diameters) on a
    straight 60 m path at 0.5 m/s, zones A, B, C whose borders the centre crosses at 15 m and
    35 m; three tasks dealt round the robots."""
    tasks = ("survey", "sampling", "manipulation")
    offsets = formation.shape_offsets(shape, n, (spacing, spacing))
    centre = float(offsets[:, 0].mean())
    wide = 10.0 * (1.0 + float(np.abs(offsets).max()))
    robots = [dict(name=f"robot_{i}", skills=[tasks[i % 3]]) for i in range(n)]
    edges = [float(round(e)) for e in (centre - wide, centre + 15.0, centre + 35.0,
                                       centre + 60.0 + wide)]
    zone_list = [dict(name=name, x=edges[k], y=-wide, width=edges[k + 1] - edges[k],
                      height=2 * wide, task=tasks[k], shape=shape, spacing=[spacing, spacing])
                 for k, name in enumerate("ABC")]
    return formation_env.load_scenario(
        "paper", name=f"crowded_{shape}_{n}", robots=robots, zones=zone_list,
        initial_shape=shape, initial_spacing=[spacing, spacing],
        path=dict(type="line", start=[0.0, 0.0], heading=0.0, speed=0.5, length=60.0))


def scenario_of(name, reform, safety, leader_rule=None, slot_assignment=None):
    control = {"reform": reform, "safety": safety, "reform_time": 3.0 if reform == "blend"
               else 0.0}
    if leader_rule is not None:
        control["leader_rule"] = leader_rule
    if slot_assignment is None and reform == "planned":  # the planner deals the followers'
        slot_assignment = "min_travel"  # slots by their move times (docs/safety.md)
    if slot_assignment is not None:
        control["slot_assignment"] = slot_assignment
    if name.startswith("crowded"):
        _, n = name.split("_")
        return formation_env.load_scenario(crowded_scenario(int(n)), control=control)
    return formation_env.load_scenario(name, control=control)


def start(sim, seeds, jitter=(0.3, 0.2)):
    """Reset with the robots dealt to random start slots (``Simulation.reset``'s
    ``robot_order``; the zone's specialist then takes the front) and the start poses jittered,
    both drawn from each seed apart from the env's own stream."""
    B, N = sim.num_envs, sim.num_robots
    order, perturb = np.zeros((B, N), int), np.zeros((B, N, 3))
    for b, seed in enumerate(seeds):
        rng = np.random.default_rng([seed, 13])
        order[b] = rng.permutation(N)
        perturb[b, :, :2] = rng.uniform(-jitter[0], jitter[0], (N, 2))
        perturb[b, :, 2] = rng.uniform(-jitter[1], jitter[1], N)
    seeds = [int(s) for s in seeds]
    sim.reset(seeds=seeds, robot_order=order)
    sim.reset(seeds=seeds, robot_order=order, poses=sim.state[..., :3] + perturb)


def _wrap(a):
    return robot.wrap_angle(a)


def formation_direction(sim):
    """``(B, N)``: the direction in which the formation itself carries each robot's slot now,
    the heading of the frame's rigid motion at the slot's current offset ``o``: the path's
    heading plus ``atan2(w o_x, V - w o_y)`` (``V, w`` the path's speed and turn rate; on a
    straight path the path's heading).  A robot's swing is its heading's angle to it: on a
    circle the slots behind the leader head inward by ``o_x / R`` in a rigid formation, which
    is no swing."""
    frame = sim.path_frame()
    heading = np.arctan2(frame.sin, frame.cos)[:, None]
    if frame.w is None:
        return heading + np.zeros((1, sim.num_robots))
    offsets = sim.slot_offsets()[0]
    speed = np.sqrt((frame.p[1] ** 2).sum(-1))[:, None]
    w = frame.w[:, None]
    return heading + np.arctan2(w * offsets[..., 0], speed - w * offsets[..., 1])


def plan_figures(sim, b):
    """At a switch of env ``b``: the planned transition's end ``plan_s`` [s after the switch]
    (0 for exchange and blend), the time it waits for a transition under way ``wait_s``
    (:meth:`Simulation._interrupt_plans`), and ``bound_s``, the least duration of its slowest
    move under the planner's velocity bounds (:func:`formation_env.planning.reform.move_time_bound`,
    ramps aside): how far from as fast as the bounds allow the plan is."""
    if sim.scenario.control.reform != "planned":
        return dict(plan_s=0.0, wait_s=0.0, bound_s=0.0)
    _, _, prior, _, switched = sim.prior_plan
    wait = float(np.maximum(prior[b] - (sim.time[b] - switched[b]), 0.0).max())
    frame = sim.path_frame([b])
    speed = float(np.sqrt((frame.p[1] ** 2).sum()))
    turn = 0.0 if frame.w is None else float(frame.w[0])
    start, target = sim._plan_origin()[b], sim.offset_target[b]
    slot_speed = np.maximum(speed - turn * np.maximum(start[:, 1], target[:, 1]) * np.sign(
        turn), 1e-3) if turn else np.full(len(start), speed)
    bounds = reform.bounds_from_model(speed, sim.scenario.model, slot_speed)
    bound = reform.move_time_bound(target - start, slot_speed, bounds.v_min[0],
                                   bounds.v_max[0], bounds.max_heading)
    return dict(plan_s=round(float(sim.reform_duration[b].max()), 3), wait_s=round(wait, 3),
                bound_s=round(float(bound.max()), 3))


def run_case(scenario, seeds, backend=None):
    """One batched episode per seed under the reference controller; the per-switch and
    per-episode figures (module docstring)."""
    B, N = len(seeds), scenario.num_robots
    sim = Simulation(scenario, B, backend)
    start(sim, seeds)
    T = scenario.max_steps
    speed_v = np.zeros((T, B, N))
    swing = np.zeros((T, B, N))
    ref_speed = np.zeros((T, B))
    ref_angle = np.zeros((T, B))
    form_err = np.zeros((T, B))
    arrive_err = np.zeros((T, B))
    collided = np.zeros(B, bool)
    min_gap = np.full(B, np.inf)
    min_sep = np.full(B, np.inf)
    h_min = np.full(B, np.inf)
    braked = np.zeros(B, int)
    events = []
    planned = {}
    cruise = np.sqrt((scenario.make_path()(0.0)[1] ** 2).sum())
    t0 = time.perf_counter()
    for k in range(T):
        torque = sim.reference_torques()
        if sim.last_filter is not None:
            h_min = np.minimum(h_min, sim.last_filter.h_min)
            braked += sim.last_filter.infeasible.sum(-1)
        new_events = sim.step(torque)
        for e in new_events:  # the planned transition's length (0: exchange, blend)
            planned[(e["env"], e["step"])] = plan_figures(sim, e["env"])
        events += new_events
        snap = sim.snapshot()
        m = sim.measurements(snap)
        collided |= m["collision"]
        min_gap = np.minimum(min_gap, m["body_gap"].min(-1))
        min_sep = np.minimum(min_sep, m["min_separation"])
        heading = formation_direction(sim)
        speed_v[k] = sim.state[..., 3]
        swing[k] = np.abs(_wrap(sim.state[..., 2] - heading))
        ref_speed[k] = snap.refs.rates[..., 0].max(-1) / cruise
        ref_angle[k] = np.abs(_wrap(snap.refs.pose[..., 2] - heading)).max(-1)  # loops
        form_err[k] = m["formation_error"]
        # the formation error against the final slots (where the transitions end)
        zero = np.zeros_like(sim.offset_target)
        pose, _ = formation.formation_references(sim.path, sim.time,
                                                 (sim.offset_target, zero, zero, zero), sim.d)
        err = sim.state[..., :2] - pose[..., :2]
        shape = err - err[np.arange(B), sim.leader][:, None]
        arrive_err[k] = np.sqrt((shape ** 2).sum((-1, -2)) / max(N - 1, 1))
    seconds = time.perf_counter() - t0
    switches = []
    by_env = {}
    for e in events:
        by_env.setdefault(e["env"], []).append(e)
    for b, evs in by_env.items():
        for q, e in enumerate(evs):
            k0 = e["step"] - 1  # row of the step that switched
            k1 = evs[q + 1]["step"] - 1 if q + 1 < len(evs) else T
            rows = slice(k0, k1)
            window = (k1 - k0) * scenario.dt

            def settle(series, rows=rows, b=b, window=window):
                above = np.flatnonzero(series[rows, b] >= SETTLE)
                t = (above[-1] + 1) * scenario.dt if len(above) else 0.0
                return None if t >= window - 1e-9 else round(float(t), 3)

            old, new = e["old_leader"], e["new_leader"]
            switches.append(dict(
                env=int(b), seed=int(seeds[b]), time=e["time"], old_leader=old, new_leader=new,
                old_leader_min_speed=float(speed_v[rows, b, old].min()),
                old_leader_swing_deg=float(np.degrees(swing[rows, b, old].max())),
                max_swing_deg=float(np.degrees(swing[rows, b].max())),
                peak_ref_speed_ratio=float(ref_speed[rows, b].max()),
                max_ref_angle_deg=float(np.degrees(ref_angle[rows, b].max())),
                loop=bool(ref_angle[rows, b].max() >= np.pi / 2),
                settle_s=settle(form_err), arrive_s=settle(arrive_err),
                **planned[(b, e["step"])],
                window_s=round(window, 3)))
    episodes = dict(collided=collided.tolist(), min_body_gap=min_gap.tolist(),
                    min_separation=min_sep.tolist(), barrier_min=h_min.tolist(),
                    braked_robot_steps=braked.tolist())
    return dict(switches=switches, episodes=episodes, seconds=round(seconds, 1),
                restarts=sim.reform_restarts)


def summary(result):
    sw, ep = result["switches"], result["episodes"]

    def worst(key, fn=max):
        vals = [s[key] for s in sw if s[key] is not None]
        return round(fn(vals), 3) if vals else None

    settle = [s["settle_s"] for s in sw]
    arrive = [s["arrive_s"] for s in sw]
    return dict(
        episodes=len(ep["collided"]), collisions=int(sum(ep["collided"])),
        min_body_gap=round(min(ep["min_body_gap"]), 3),
        min_separation=round(min(ep["min_separation"]), 3),
        barrier_min=round(min(ep["barrier_min"]), 4) if np.isfinite(min(ep["barrier_min"]))
        else None,
        braked_robot_steps=int(sum(ep["braked_robot_steps"])),
        switches=len(sw),
        old_leader_min_speed=worst("old_leader_min_speed", min),
        old_leader_swing_deg=worst("old_leader_swing_deg"),
        max_swing_deg=worst("max_swing_deg"),
        peak_ref_speed_ratio=worst("peak_ref_speed_ratio"),
        loops=int(sum(s["loop"] for s in sw)),
        settle_max_s=None if None in settle or not settle else max(settle),
        unsettled=int(sum(s is None for s in settle)),
        arrive_max_s=None if None in arrive or not arrive else max(arrive),
        arrive_median_s=float(np.median([a for a in arrive if a is not None]))
        if any(a is not None for a in arrive) else None,
        plan_max_s=worst("plan_s"),
        wait_max_s=worst("wait_s"),
        bound_median_s=float(np.median([s["bound_s"] for s in sw])) if sw else None,
        plan_median_s=float(np.median([s["plan_s"] for s in sw])) if sw else None,
        targets_met=bool(sw) and worst("old_leader_min_speed", min) >= 0.0
        and worst("max_swing_deg") <= 45.0 and worst("peak_ref_speed_ratio") <= 2.0
        and not any(s["loop"] for s in sw),
        restarts=result["restarts"], seconds=result["seconds"])


CASES = {  # name: (scenario, reform, safety, leader rule[, slot assignment])
    "paper/exchange/potential": ("paper", "exchange", "potential", None),
    "paper/blend/potential": ("paper", "blend", "potential", None),
    "paper/planned/potential": ("paper", "planned", "potential", None),
    "paper/exchange/cbf": ("paper", "exchange", "cbf", None),
    "paper/planned/cbf": ("paper", "planned", "cbf", None),
    "paper/planned/none": ("paper", "planned", "none", None),
    "paper_disturbed/exchange/potential": ("paper_disturbed", "exchange", "potential", None),
    "paper_disturbed/planned/cbf": ("paper_disturbed", "planned", "cbf", None),
    "paper_disturbed/planned/potential": ("paper_disturbed", "planned", "potential", None),
    "paper_disturbed/planned/none": ("paper_disturbed", "planned", "none", None),
    "six_robots/specialist/exchange/potential": ("six_robots", "exchange", "potential",
                                                 "specialist"),
    "six_robots/specialist/planned/cbf": ("six_robots", "planned", "cbf", "specialist"),
    "six_robots/nearest_capable/exchange/potential": ("six_robots", "exchange", "potential",
                                                      "nearest_capable"),
    "six_robots/nearest_capable/planned/cbf": ("six_robots", "planned", "cbf",
                                               "nearest_capable"),
    "six_robots/specialist/planned/cbf, exchange slots": ("six_robots", "planned", "cbf",
                                                          "specialist", "exchange"),
    "six_robots/min_travel/planned/cbf": ("six_robots", "planned", "cbf", "min_travel"),
    "six_robots/min_reform_time/planned/cbf": ("six_robots", "planned", "cbf",
                                               "min_reform_time"),
    "crowded_10/exchange/potential": ("crowded_10", "exchange", "potential", None),
    "crowded_10/planned/cbf": ("crowded_10", "planned", "cbf", None),
    "crowded_20/planned/cbf": ("crowded_20", "planned", "cbf", None),
}


def random_actions(name, seeds, max_steps=None):
    """``SafetyFilterWrapper`` on a batched env under uniform random actions: the first episode
    of each seed.  Returns collisions, interventions and braking per episode."""
    from formation_env.wrappers import SafetyFilterWrapper

    B = len(seeds)
    env = SafetyFilterWrapper(formation_env.BatchedFormationEnv(name, B, max_cycles=max_steps))
    env.reset(seed=int(seeds[0]))  # env b gets seeds[0] + b
    rng = np.random.default_rng(seeds[0])
    alive = np.ones(B, bool)
    collided = np.zeros(B, bool)
    braked = np.zeros(B, int)
    intervened = np.zeros(B, int)
    h_min = np.full(B, np.inf)
    steps = 0
    while alive.any():
        _, _, term, trunc, infos = env.step(rng.uniform(-1, 1, (B, env.num_robots, 2)))
        collided |= alive & infos["collision"]
        braked += np.where(alive, (~infos["filter_feasible"]).sum(-1), 0)
        intervened += np.where(alive, infos["safety_intervened"].sum(-1), 0)
        h_min = np.where(alive, np.minimum(h_min, infos["barrier"]), h_min)
        alive &= ~(term | trunc)
        steps += 1
    return dict(episodes=B, collisions=int(collided.sum()),
                collided_seeds=[int(s) for s in np.asarray(seeds)[collided]],
                braked_robot_steps=int(braked.sum()),
                episodes_braking=int((braked > 0).sum()),
                intervened_fraction=round(float(intervened.sum()) / (steps * B
                                                                     * env.num_robots), 4),
                barrier_min=round(float(h_min.min()), 4), steps=steps)


def filter_cost(name="paper", B=1024, rounds=7, steps=20, warmup=100):
    """Median seconds per batched step at ``B`` without and with the filter, in the same run,
    under uniformly random actions (fresh each step, the same for both), after ``warmup``
    steps."""
    from formation_env.wrappers import SafetyFilterWrapper

    plain = formation_env.BatchedFormationEnv(name, B)
    wrapped = SafetyFilterWrapper(formation_env.BatchedFormationEnv(name, B))
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (warmup + rounds * steps, B, plain.num_robots, 2))
    for env in (plain, wrapped):
        env.reset(seed=0)
        for a in actions[:warmup]:
            env.step(a)
    times = {"plain": [], "filtered": []}
    for r in range(rounds):
        batch = actions[warmup + r * steps: warmup + (r + 1) * steps]
        for key, env in (("plain", plain), ("filtered", wrapped)):
            t0 = time.perf_counter()
            for a in batch:
                env.step(a)
            times[key].append((time.perf_counter() - t0) / steps)
    med = {k: float(np.median(v)) for k, v in times.items()}
    return dict(B=B, scenario=name, backend=plain.sim.backend,
                plain_ms=round(1e3 * med["plain"], 3),
                filtered_ms=round(1e3 * med["filtered"], 3),
                ratio=round(med["filtered"] / med["plain"], 3))


def _rounded(x):
    """Floats to 4 decimals, so that the JSON stays small."""
    if isinstance(x, float):
        return round(x, 4)
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return x


def _fmt(x, digits=2):
    return "-" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) else str(x))


def write_table(results, path: Path):
    """``table.md``: the per-case summaries, the random-action runs and the cost."""
    columns = ["case", "collisions", "closest bodies gap [m]", "least barrier h",
               "infeasible robot-steps (fallback)", "old leader's least v [m/s]",
               "old leader's swing [deg]", "largest swing [deg]", "peak v_r / cruise", "loops",
               "per-switch targets", "settled (current refs) [s]",
               "at final slots, median / max [s]", "planned transition, median / max [s]",
               "its slowest move's bound, median [s]",
               "switches during a transition, longest wait [s]"]
    lines = ["| " + " | ".join(columns) + " |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, case in results.get("cases", {}).items():
        m = case["summary"]
        settle = (f"{_fmt(m['settle_max_s'])}" if m["unsettled"] == 0
                  else f"{m['unsettled']} of {m['switches']} unsettled")
        arrive = f"{_fmt(m['arrive_median_s'])} / {_fmt(m['arrive_max_s'])}"
        plan = (f"{_fmt(m.get('plan_median_s'))} / {_fmt(m.get('plan_max_s'))}"
                if m.get("plan_max_s") else "-")
        bound = _fmt(m.get("bound_median_s")) if m.get("plan_max_s") else "-"
        wait = _fmt(m.get("wait_max_s")) if m.get("plan_max_s") else "-"
        lines.append(
            f"| {name} | {m['collisions']} / {m['episodes']} | {_fmt(m['min_body_gap'])} | "
            f"{_fmt(m['barrier_min'])} | {m['braked_robot_steps']} | "
            f"{_fmt(m['old_leader_min_speed'])} | {_fmt(m['old_leader_swing_deg'], 1)} | "
            f"{_fmt(m['max_swing_deg'], 1)} | {_fmt(m['peak_ref_speed_ratio'])} | "
            f"{m['loops']} / {m['switches']} | {'met' if m.get('targets_met') else 'missed'} | "
            f"{settle} | {arrive} | {plan} | {bound} | {m['restarts']}, {wait} |")
    if "random_actions" in results:
        lines += ["", "| scenario (uniform random actions, SafetyFilterWrapper) | episodes with a "
                  "collision | episodes with an infeasible step | infeasible robot-steps "
                  "(fallback) | robot-steps "
                  "changed | least barrier h |", "|---|---|---|---|---|---|"]
        for name, r in results["random_actions"].items():
            seeds = ", ".join(str(x) for x in r["collided_seeds"]) or "none"
            lines.append(f"| {name} | {r['collisions']} / {r['episodes']} (seeds {seeds}) | "
                         f"{r['episodes_braking']} | {r['braked_robot_steps']} | "
                         f"{100 * r['intervened_fraction']:.1f} % | {_fmt(r['barrier_min'])} |")
    if "cost" in results:
        c = results["cost"]
        lines += ["", f"Cost per batched step, B = {c['B']}, {c['scenario']}, {c['backend']} "
                  f"backend, uniform random actions, medians of 7 rounds in one run: "
                  f"{c['plain_ms']} ms unfiltered, {c['filtered_ms']} ms filtered "
                  f"(ratio {c['ratio']})."]
    path.write_text("\n".join(lines) + "\n")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed0", type=int, default=30000)
    parser.add_argument("--only", default=None, help="cases whose name contains this")
    parser.add_argument("--skip-cases", action="store_true")
    parser.add_argument("--skip-random", action="store_true")
    parser.add_argument("--skip-cost", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--table-only", action="store_true",
                        help="rewrite OUT/table.md from OUT/results.json")
    parser.add_argument("--update", action="store_true",
                        help="keep OUT/results.json and replace only what this run measures")
    parser.add_argument("--random-only", default=None,
                        help="random-action scenarios whose name contains this")
    args = parser.parse_args(argv)
    if args.table_only:
        write_table(json.loads((args.out / "results.json").read_text()), args.out / "table.md")
        return None
    seeds = np.arange(args.seed0, args.seed0 + args.episodes)
    results = {"cases": {}, "seeds": [int(seeds[0]), int(seeds[-1])]}
    if args.update:  # a partial re-run: what it does not measure stays as stored
        results = json.loads((args.out / "results.json").read_text())
    for name, case in CASES.items():
        if args.skip_cases or (args.only and args.only not in name):
            continue
        res = run_case(scenario_of(*case), seeds)
        results["cases"][name] = dict(summary=summary(res), **res)
        print(name, json.dumps(results["cases"][name]["summary"]), flush=True)
    if not args.skip_random:
        results.setdefault("random_actions", {})
        for name in formation_env.scenario.builtin_scenarios():
            if args.random_only and args.random_only not in name:
                continue
            r = random_actions(name, seeds)
            results["random_actions"][name] = r
            print("random actions", name, json.dumps(r), flush=True)
    if not args.skip_cost:
        results["cost"] = filter_cost()
        print("cost", json.dumps(results["cost"]), flush=True)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(_rounded(results),
                                                          separators=(",", ":")))
        write_table(results, args.out / "table.md")
    return results


if __name__ == "__main__":
    main()
