"""Regenerate ``reform_plans.npz``: the inputs and outputs of ``reform.plan`` as it was before
its vectorised rewrite (``planning/reform.py`` of commit 7ce8c5c, loaded from git), per
row, for the switch cases of seeded runs and random switches (``tests/test_reform.py``'s
``recorded_plans`` lists them).  From the repository root::

    python tests/data/make_reform_plans.py          # about a minute
    python tests/data/make_reform_plans.py --libm   # reform_plans_libm.npz, a few seconds

The plans depend on the last bits of numpy's float64 ``arctan2`` (the heading bound, the
frames), which differ between CPUs: the recording was made where numpy's vectorised
``arctan2`` is not libm's, and ``--libm``, run where it is (``test_reform.arctan2_is_libm``),
records the old planner's outputs for the same inputs, the plans the test expects there.
"""

import collections
import importlib.util
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from benchmarks import safety_eval  # noqa: E402
from formation_env.core import formation  # noqa: E402
from formation_env.planning import reform  # noqa: E402
from formation_env.scenario import (  # noqa: E402
    generate,
    load_scenario,  # noqa: E402
)
from formation_env.wrappers import LeaderSelectVecEnv  # noqa: E402

BEFORE = "7ce8c5c"


def old_planner():
    source = subprocess.run(["git", "show", f"{BEFORE}:formation_env/planning/reform.py"], cwd=ROOT,
                            check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "reform_before.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("reform_before", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.plan


def record():
    calls, old = [], old_planner()

    def planned(start, target, base, bounds, nominal, d, turn=None):
        out = old(start, target, base, bounds, nominal, d, turn)
        calls.append(((np.array(start), np.array(target), np.array(base), bounds, nominal, d,
                       None if turn is None else np.array(turn)), out))
        return out

    reform.plan = planned  # the simulations run on the old planner
    for name, rule, seeds in (("six_robots", "specialist", range(20000, 20006)),
                              ("six_robots", "nearest_capable", (20010, 20011)),
                              ("paper", None, (0, 1, 2)), ("crowded_10", None, (30000, 30001)),
                              ("crowded_20", None, (30000,))):
        scenario = safety_eval.scenario_of(name, "planned", "cbf", rule)
        safety_eval.run_case(scenario, np.array(seeds))
    family = generate.family("generated")
    for k in range(4):
        scenario = load_scenario(family.draw(family.mission_seed(0, k)), control={
            "reform": "planned", "reform_time": 0.0, "slot_assignment": "min_travel"})
        safety_eval.run_case(scenario, np.array([40000 + k, 40100 + k]))
    env = LeaderSelectVecEnv("six_robots", num_envs=8, seed=3)  # random leaders
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(6):
        env.step(rng.integers(0, env.single_action_space.n, 8))
    paper = load_scenario("paper")
    rng = np.random.default_rng(2026)
    for q in range(16):  # random switches, straight (turn None) and turning, some part way
        n, E = int(rng.integers(2, 8)), int(rng.integers(1, 4))
        shapes = rng.choice(["wedge", "line_abreast", "column", "diamond"], 2)
        spacing = rng.uniform(1.7, 2.6, 2)
        start = np.stack([formation.shape_offsets(shapes[0], n, spacing)[rng.permutation(n)]
                          for _ in range(E)])
        target = np.stack([formation.shape_offsets(shapes[1], n, spacing[::-1])[
            rng.permutation(n)] for _ in range(E)])
        if q % 3 == 0:
            start = start + rng.uniform(-0.4, 0.4, start.shape)
        speed = rng.uniform(0.3, 1.0, E)
        base = np.zeros((E, n, 2))
        base[..., 0] = speed[:, None]
        turn = None if q % 2 else rng.uniform(-0.08, 0.08, E)
        slot_speed = speed[:, None] - (0 if turn is None else turn[:, None]) * target[..., 1]
        slot_speed = np.maximum(np.minimum(slot_speed, speed[:, None]), 1e-3)
        bounds = reform.bounds_from_model(speed, paper.model, slot_speed)
        planned(start, target, base, bounds, paper.model.plant(), paper.model.d, turn)
    return calls


def libm_outputs(recorded, out):
    """The old planner's plans of the inputs in ``recorded``, per row, on this machine."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_reform import arctan2_is_libm, recorded_plans

    if not arctan2_is_libm():
        raise SystemExit("--libm: numpy's arctan2 is not libm's here; record elsewhere")
    old, groups = old_planner(), collections.defaultdict(lambda: collections.defaultdict(list))
    for args, _ in recorded_plans(recorded, libm=False):
        for name, o in zip(reform.Plan._fields, old(*args)):
            groups[args[0].shape[1]][name].extend(np.asarray(o))
    np.savez_compressed(out, **{f"n{N}_{k}": np.array(v) for N, g in groups.items()
                                for k, v in g.items()})


def main(out):
    groups = collections.defaultdict(lambda: collections.defaultdict(list))
    for call, ((start, target, base, b, nominal, d, turn), plan) in enumerate(record()):
        E, N = start.shape[:2]
        for e in range(E):
            g = groups[N]
            g["call"].append(call)
            g["start"].append(start[e])
            g["target"].append(target[e])
            g["base"].append(base[e])
            for f in ("v_min", "v_max", "max_turn_rate"):
                g[f].append(np.broadcast_to(getattr(b, f), (E, N))[e])
            g["scalars"].append([b.max_heading, b.max_torque, b.clearance, b.min_clearance])
            g["nominal"].append([float(x) for x in nominal])
            g["d"].append(float(d))
            g["turn"].append(np.nan if turn is None else turn[e])
            for name, o in zip(("duration", "windows", "separation", "pattern"), plan):
                g[name].append(o[e])
    np.savez_compressed(out, **{f"n{N}_{k}": np.array(v) for N, g in groups.items()
                                for k, v in g.items()})


if __name__ == "__main__":
    here = Path(__file__).parent
    if sys.argv[1:] == ["--libm"]:
        libm_outputs(here / "reform_plans.npz", here / "reform_plans_libm.npz")
    else:
        main(Path(sys.argv[1]) if len(sys.argv) > 1 else here / "reform_plans.npz")
