"""Every Python block of the README runs as written (from the repository root), except the
BenchMARL one, a training run of minutes in BenchMARL's own venv (tests/test_benchmarl.py trains
the same task); and the README stays short."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", TEXT, re.S)


def test_readme_is_short():
    assert len(TEXT.splitlines()) <= 270
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_python_block_runs_as_written(index, monkeypatch, capsys):
    code = BLOCKS[index]
    if "benchmarl" in code:
        pytest.skip("a BenchMARL training run (its own venv; tests/test_benchmarl.py)")
    if "make_sb3_vec_env" in code:
        pytest.importorskip("stable_baselines3")
    monkeypatch.chdir(ROOT)
    exec(compile(code, f"README.md block {index}", "exec"), {"__name__": "__readme__"})
    if "ReferencePolicy" in code and "print(" in code:
        leader, closest = capsys.readouterr().out.split()
        assert leader == "robot_2" and float(closest) == pytest.approx(1.764, abs=1e-3)
