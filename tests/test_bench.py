"""Smoke test of the benchmark script: ``--quick`` runs and produces numbers, never a time."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_quick_benchmark_produces_positive_finite_figures(tmp_path):
    out, raw = tmp_path / "performance.md", tmp_path / "figures.json"
    subprocess.run([sys.executable, "-m", "benchmarks.bench", "--quick", "--out", str(out),
                    "--json", str(raw)], cwd=ROOT, check=True, capture_output=True, timeout=300)
    res = json.loads(raw.read_text())
    figures = [res["parallel_env"]["rate"]]
    for group in ("batched", "scaling"):
        assert res[group], group
        for fig in res[group].values():
            figures += [fig["rate"], fig["peak_memory_bytes"], fig["episode_steps"]]
    assert set(res["batched"]) >= {"1", "64"} and set(res["scaling"]) >= {"3", "10"}
    if res["machine"]["backend"] == "numba":  # the numpy backend measured beside it
        assert set(res["numpy_backend"]) == {"parallel_env", "batched/64"}
        figures += [fig["rate"] for fig in res["numpy_backend"].values()]
    assert all(math.isfinite(x) and x > 0 for x in figures), figures
    text = out.read_text()
    assert "python -m benchmarks.bench" in text and res["machine"]["numpy"] in text
    assert "| 64 |" in text  # the batched table


def test_scaled_scenarios_are_valid_and_switch_leaders():
    from benchmarks.bench import scaled_scenario
    from formation_env.core.simulation import Simulation

    for n in (3, 10, 100):
        s = scaled_scenario(n)
        assert s.num_robots == n and len(s.zones) == 3
        sim = Simulation(s, 1)
        sim.reset(seeds=[0])
        events = []
        while sim.time[0] < s.episode_time:  # the paper's controller along the path
            events += sim.step(sim.reference_torques())
        assert [e["to_zone"] for e in events] == ["B", "C"]
        assert not sim.measurements()["collision"].any()
