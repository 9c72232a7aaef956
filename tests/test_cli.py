"""The command lines as users meet them: help with defaults, ``error:`` lines instead of
tracebacks, outputs that do not overwrite other runs, and missing extras named in one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, code=None):
    cmd = [sys.executable, *(("-c", code) if code else args)]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("script", ["training/train_residual.py", "training/train_leader.py"])
def test_training_help_gives_every_option_a_help_text_and_default(script):
    from training import cli, train_leader, train_residual

    cls = {"training/train_residual.py": train_residual.Args,
           "training/train_leader.py": train_leader.Args}[script]
    parser = cli.dataclass_parser(cls, "x")
    options = [a for a in parser._actions if a.option_strings != ["-h", "--help"]]
    assert options and all(a.help for a in options)
    text = parser.format_help()
    assert text.count("(default:") == len(options)
    assert "the scenario's full path" in text or "the whole path" in text  # --max-cycles' comment


@pytest.mark.parametrize("script", ["training/train_residual.py", "training/train_leader.py"])
def test_bad_scenario_is_an_error_line(script):
    out = _run(script, "--scenario", "papr")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "error: --scenario: scenario: 'papr' is neither a built-in" in out.stderr


def test_evaluate_missing_model_dir_is_an_error_line(tmp_path):
    out = _run("training/evaluate.py", str(tmp_path / "missing"))
    assert out.returncode != 0 and "Traceback" not in out.stderr
    assert out.stderr.startswith("error: policy:")


def test_scripted_writes_each_scenario_to_its_own_directory():
    from baselines import scripted

    assert scripted.default_out("paper") == Path("out/paper")
    assert scripted.default_out("six_robots") == Path("out/six_robots")  # not out/paper
    assert scripted.default_out("my/dir/six.toml") == Path("out/six")
    assert scripted.build_parser().parse_args(["--scenario", "six_robots"]).out is None


def test_bench_does_not_rewrite_the_docs_unless_asked():
    from benchmarks import bench

    src = (ROOT / "benchmarks" / "bench.py").read_text()
    assert "out = DOC if args.write_docs else args.out" in src
    assert bench.COMMAND.endswith("--write-docs")


@pytest.mark.parametrize("call", ["formation_env.make_sb3_vec_env('paper', num_envs=2)",
                                  "formation_env.wrappers.LeaderSelectVecEnv('paper', 2).sb3()"])
def test_sb3_adapters_without_sb3_name_the_extra(call):
    code = ("import sys; sys.modules['stable_baselines3'] = None\n"
            "import formation_env, formation_env.wrappers\n"
            f"try:\n    {call}\nexcept ModuleNotFoundError as e:\n    print(e)\n")
    out = _run(code=code)
    assert out.returncode == 0, out.stderr
    assert "needs stable_baselines3, which is not installed: pip install " \
           "'formation-env[train]'" in out.stdout


def test_scripted_without_plot_names_the_extra():
    code = ("import sys; sys.modules['matplotlib'] = None\n"
            "from formation_env import extras\n"
            "extras.available = lambda m: m != 'matplotlib'\n"
            "from baselines import scripted\n"
            "sys.exit(scripted.main(['--max-steps', '2', '--no-progress']))\n")
    out = _run(code=code)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "python -m baselines.scripted needs matplotlib" in out.stderr
    assert "formation-env[plot]" in out.stderr


# --- smaller rough edges (issue 29, item 9) -----------------------------------------------------


def test_reset_option_typo_is_refused_with_the_key_it_meant():
    import formation_env

    env = formation_env.parallel_env("paper")
    with pytest.raises(ValueError, match=r"unknown key 'pose'; did you mean 'poses'\?"):
        env.reset(seed=0, options={"pose": [[0, 0, 0]] * 3})
    with pytest.raises(ValueError, match="did you mean 'robot_order'"):
        env.reset(seed=0, options={"robot_orders": [0, 1, 2]})
    with pytest.warns(UserWarning, match="not used"):  # parallel_api_test's key: tolerated
        env.reset(seed=0, options={"options": 1})


def test_display_names_as_agents_are_explained():
    import numpy as np

    import formation_env

    env = formation_env.parallel_env("paper")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="missing agent 'robot_0' and unknown agent 'red'.*"
                                         "display names"):
        env.step({n: np.zeros(2) for n in ("red", "green", "pink")})


def test_scenario_errors_name_the_full_path_and_the_working_directory(tmp_path, monkeypatch):
    import formation_env

    bad = tmp_path / "sub" / "bad.toml"
    bad.parent.mkdir()
    bad.write_text('extends = "paper"\ndt = -1\n')
    with pytest.raises(ValueError, match=f"^{bad.resolve()}: dt: "):
        formation_env.load_scenario(str(bad))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=f"relative to the working directory {tmp_path}"):
        formation_env.load_scenario("missing.toml")
    with pytest.raises(ValueError, match=r"^paper\.toml|^scenario"):  # built-ins keep their name
        formation_env.load_scenario("paper", dt=-1)


def test_training_progress_stops_at_the_total_and_prints_learning_figures():
    from types import SimpleNamespace

    from training import train_residual

    class Bar:
        def __init__(self, total=None):
            self.n, self.total = 0, total

        def update(self, k):
            self.n += k

        def close(self):
            pass

    class Base:  # SB3's ProgressBarCallback's interface, as the capped bar uses it
        def _on_training_start(self):
            self.pbar = Bar()

    cb = train_residual.capped_progress_bar(Base, 150_000)
    cb.training_env = SimpleNamespace(num_envs=96)  # slots: 150,000 is no multiple of 96
    cb._on_training_start()
    for _ in range(1664):  # 159,744 slot-steps, the whole last rollout
        cb._on_step()
    assert cb.pbar.n == 150_000 and cb.pbar.total == 150_000
    model = SimpleNamespace(num_timesteps=4096, ep_info_buffer=[{"r": 1.0, "l": 800},
                                                                 {"r": 0.5, "l": 400}])
    assert train_residual.learning_line(model) == (
        "step 4,096: mean episode return 0.750, length 600 (2 recent episodes)")
    model.ep_info_buffer = []
    assert "no episode finished yet" in train_residual.learning_line(model)
