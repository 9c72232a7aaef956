"""BenchMARL trains on the env through formation_env.adapters.benchmarl (MAPPO, IPPO, MASAC;
from scratch and as a residual), and the baseline script's evaluation is run_control_episode's.
The training tests run in the BenchMARL venv (.ci/benchmarl.sh) and are skipped where BenchMARL
is not installed; the evaluation loop's own tests (the reference rows, the dealt start slots)
run everywhere."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from episodes import (
    SCENARIO,
    SEED,
    STEPS,
    check_torchrl_episode,
    reference_episode,
    torchrl_episode,
)

import formation_env
from formation_env import extras
from formation_env.policies import ReferencePolicy
from training import benchmarl_baselines

if extras.available("benchmarl"):
    import torch
    from benchmarl.algorithms import IppoConfig, MappoConfig, MasacConfig
    from benchmarl.experiment import Experiment
    from benchmarl.models.mlp import MlpConfig

    from formation_env.adapters.benchmarl import FormationTask, experiment_config
else:
    MappoConfig = IppoConfig = MasacConfig = None
needs_benchmarl = pytest.mark.skipif(not extras.available("benchmarl"),
                                     reason="benchmarl is not installed (.ci/benchmarl.sh)")

warnings.filterwarnings("ignore")
FRAMES = 120


def _experiment(tmp_path, algorithm, **task):
    cfg = experiment_config(
        max_n_frames=FRAMES, evaluation=False, save_folder=str(tmp_path),
        on_policy_collected_frames_per_batch=60, on_policy_n_envs_per_worker=2,
        on_policy_n_minibatch_iters=1, on_policy_minibatch_size=30,
        off_policy_collected_frames_per_batch=60, off_policy_n_envs_per_worker=2,
        off_policy_n_optimizer_steps=2, off_policy_train_batch_size=16,
        off_policy_memory_size=1000)
    small = MlpConfig.get_from_yaml()
    small.num_cells = [16]
    return Experiment(task=FormationTask.from_scenario("paper_disturbed", max_cycles=40,
                                                       **task),
                      algorithm_config=algorithm.get_from_yaml(), model_config=small,
                      critic_model_config=small, seed=0, config=cfg)


@needs_benchmarl
@pytest.mark.parametrize("algorithm", [MappoConfig, IppoConfig, MasacConfig],
                         ids=["mappo", "ippo", "masac"])
def test_algorithms_train_on_the_task(tmp_path, algorithm):
    torch.manual_seed(0)
    exp = _experiment(tmp_path, algorithm)
    before = [p.detach().clone() for p in exp.policy.parameters()]
    exp.run()
    assert exp.total_frames == FRAMES
    after = list(exp.policy.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before))  # it trained
    assert exp.group_map == {"robot": ["robot_0", "robot_1", "robot_2"]}


@needs_benchmarl
def test_residual_task_and_the_lockstep_evaluation(tmp_path):
    exp = _experiment(tmp_path, MappoConfig, residual=True)
    exp.run()
    obs_dim = exp.observation_spec["robot", "observation"].shape[-1]
    assert obs_dim == formation_env.parallel_env("paper_disturbed").observation_space(
        "robot_0").shape[0] + 6  # the residual features: reference (2), disturbance, integral
    rows = benchmarl_baselines.evaluate_policy(exp.policy, exp.task.config, 2, 10_000,
                                               max_cycles=30)
    # the same figures as training/evaluate.py's episode loop on the same policy
    from formation_env.wrappers import ResidualParallelEnv

    env = ResidualParallelEnv(formation_env.parallel_env("paper_disturbed", max_cycles=30))
    names = env.possible_agents

    class Policy:
        def reset(self):
            pass

        def __call__(self, obs):
            from tensordict import TensorDict
            from torchrl.envs.utils import ExplorationType, set_exploration_type

            x = torch.as_tensor(np.stack([obs[a] for a in names]))[None]
            td = TensorDict({"robot": TensorDict({"observation": x}, batch_size=[1, 3])},
                            batch_size=[1])
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                act = exp.policy(td)["robot", "action"][0].numpy()
            return dict(zip(names, act))

    def episode(policy, seed):  # the per-episode figures, by a plain ParallelEnv loop
        policy.reset()
        obs, _ = env.reset(seed=seed)
        fe, te, ms, ret = [], [], [], 0.0
        while env.agents:
            obs, rewards, _, _, infos = env.step(policy(obs))
            first = infos[names[0]]
            fe.append(first["formation_error"])
            te.append(np.mean([infos[a]["tracking_error"] for a in names]))
            ms.append(first["min_separation"])
            ret += float(np.mean([rewards[a] for a in names]))
        return dict(steps=len(fe), formation_error=np.mean(fe), tracking_error=np.mean(te),
                    min_separation=np.min(ms), **{"return": ret})

    for row in rows:
        ref = episode(Policy(), row["seed"])
        assert row["steps"] == ref["steps"] == 30
        for k in ("formation_error", "tracking_error", "min_separation", "return"):
            assert row[k] == pytest.approx(ref[k], rel=1e-6), k


@needs_benchmarl
def test_task_config_is_checked():
    with pytest.raises(ValueError, match="unknown config keys"):
        FormationTask.from_scenario("paper", residul=True)


def test_table_statistics(tmp_path):
    """Intervals and the paired Wilcoxon test on made-up rows."""
    import json

    ref = [dict(seed=s, steps=800, collisions=0, formation_error=0.5, tracking_error=0.3,
                min_separation=1.5, **{"return": -100.0 - s % 3}) for s in range(10)]
    bad = [dict(r, steps=20, collisions=1, **{"return": r["return"] + 50}) for r in ref]
    for name, rows in (("reference", ref), ("mappo", bad)):
        d = tmp_path / name
        d.mkdir()
        (d / "results.json").write_text(json.dumps(dict(scenario="paper_disturbed",
                                                        episodes_detail={name: rows})))
    table = benchmarl_baselines.table(tmp_path)
    lines = [line for line in table.splitlines() if line.startswith("| ")]
    assert lines[1].startswith("| reference | - | 1.00 ± 0.00 |")
    assert lines[2].startswith("| mappo | - | 0.00 ± 0.00 |")
    # all 10 pairs +50 in return: exact two-sided p = 2 / 2**10; formation error equal; all 10
    # pairs one completion fewer
    assert lines[2].endswith("| 0.002 (worse) | - | 0.002 (better) |")
    # rows dealt from other start slots than the reference's are refused
    rows = json.loads((tmp_path / "mappo" / "results.json").read_text())
    rows["episodes_detail"]["mappo"][3]["robot_order"] = [2, 0, 1]
    (tmp_path / "mappo" / "results.json").write_text(json.dumps(rows))
    with pytest.raises(ValueError, match=r"seeds \[3\] started from other robot orders"):
        benchmarl_baselines.table(tmp_path)
    # a 0/1 figure whose median difference is 0: the direction is that of the unequal pairs
    from scipy import stats

    p = f"{stats.wilcoxon([1] * 20, [1] * 17 + [0] * 3).pvalue:.2g}"
    assert benchmarl_baselines.wilcoxon([1] * 20, [1] * 17 + [0] * 3) == f"{p} (better)"
    assert benchmarl_baselines.wilcoxon([1] * 17 + [0] * 3, [1] * 20) == f"{p} (worse)"
    assert benchmarl_baselines.wilcoxon([1, 0, 1], [1, 0, 1]) == "-"


def test_reference_rows_are_evaluate_py_rows():
    """``benchmarl_baselines.py reference`` (the lockstep loop of ParallelEnvs) gives
    ``training/evaluate.py``'s figures for the reference (its batched rollout) on the same
    seeds."""
    pytest.importorskip("stable_baselines3")  # training/evaluate.py's own imports
    from training import evaluate

    scenario = "paper_disturbed"
    policy = ReferencePolicy(formation_env.parallel_env(scenario))
    rows = benchmarl_baselines.run_lockstep(policy.act, scenario, 3, 10_000, max_cycles=40)
    sc = formation_env.load_scenario(scenario)
    ref = evaluate.control_rows(sc, evaluate.make_control_policy("reference", "reference", sc),
                                range(10_000, 10_003), max_cycles=40)
    assert [r["seed"] for r in rows] == [r["seed"] for r in ref] == [10_000, 10_001, 10_002]
    for row, want in zip(rows, ref):
        assert row["steps"] == want["steps"] == 40
        for k in ("formation_error", "tracking_error", "min_separation", "return"):
            assert row[k] == pytest.approx(want[k], rel=1e-9, abs=1e-12), k
    assert len({r["return"] for r in rows}) == 3  # paper_disturbed: each seed its own episode


def test_dealt_start_slots_make_six_robots_episodes_differ():
    """six_robots has no random start or disturbance: undealt, every seed gives the same
    episode; dealt (``--deal-robots``), each seed's robots start in the slots
    :func:`dealt_order` gives, and the episodes differ (just after the first zone switch, at step
    243 of seeds 10000..10002, rewards from step 245: before it the formation is the same
    whoever holds which slot)."""
    policy = ReferencePolicy(formation_env.parallel_env("six_robots"))
    plain = benchmarl_baselines.run_lockstep(policy.act, "six_robots", 3, 10_000, max_cycles=260)
    assert len({r["return"] for r in plain}) == 1
    dealt = benchmarl_baselines.run_lockstep(policy.act, "six_robots", 3, 10_000, max_cycles=260,
                                             deal_robots=True)
    assert len({r["return"] for r in dealt}) == 3
    orders = [r["robot_order"] for r in dealt]
    assert orders == [benchmarl_baselines.dealt_order(s, 6).tolist() for s in (10_000, 10_001,
                                                                               10_002)]
    assert all(sorted(o) == list(range(6)) for o in orders) and len(set(map(tuple, orders))) == 3
    # the same start poses as a reset with that robot_order
    env = formation_env.parallel_env("six_robots")
    env.reset(seed=10_001, options={"robot_order": orders[1]})
    base = formation_env.parallel_env("six_robots")
    base.reset(seed=10_001)
    np.testing.assert_array_equal(env.sim.state[0, orders[1], :3], base.sim.state[0, :, :3])


@needs_benchmarl
def test_task_deals_robots_at_every_reset():
    """``FormationTask(deal_robots=True)``: the env under TorchRL deals the robots anew at each
    reset, from the seeded generator (``[seed, 13]``, as the evaluation draws)."""
    from formation_env.adapters.benchmarl import make_parallel_env

    env = make_parallel_env(dict(scenario="six_robots", deal_robots=True))
    base = env.unwrapped
    starts = []
    for seed in (5, None, None, 5):
        env.reset(seed=seed)
        starts.append(base.sim.state[0, :, :3].copy())
    assert not np.array_equal(starts[0], starts[1])
    assert not np.array_equal(starts[1], starts[2])
    np.testing.assert_array_equal(starts[0], starts[3])  # the same seed, the same deal
    plain = formation_env.parallel_env("six_robots")
    plain.reset(seed=5, options={"robot_order": benchmarl_baselines.dealt_order(5, 6)})
    np.testing.assert_array_equal(starts[0], plain.sim.state[0, :, :3])


def test_reference_refuses_the_barrier_filter(tmp_path):
    """control.safety = "cbf" filters with each env's own state, which one policy over the
    lockstep envs does not have: refused, naming the option."""
    path = tmp_path / "cbf.toml"
    path.write_text('extends = "paper"\n[control]\nsafety = "cbf"\n')
    with pytest.raises(ValueError, match="--scenario: .*control.safety = 'cbf'"):
        benchmarl_baselines.main(["reference", "--scenario", str(path), "--episodes", "1",
                                  "--out", str(tmp_path / "out")])


@needs_benchmarl
def test_whole_episode_through_the_task_env():
    """The TorchRL env a FormationTask gives BenchMARL, for a whole episode of the paper's
    controller: both switches, the end and the reset after it, with the infos passed on."""
    ref = reference_episode()
    task = FormationTask.from_scenario(SCENARIO, info_keys=("leader", "zone", "switch_events"))
    env = task.get_env_fun(num_envs=1, continuous_actions=True, seed=SEED, device="cpu")()
    td = torchrl_episode(env, STEPS + 5)
    check_torchrl_episode(td, ref)
