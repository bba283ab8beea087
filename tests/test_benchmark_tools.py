"""benchmark/run_grid.py and benchmark/plot.py on a tiny grid: two 300-step runs."""

import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import ROOT, scalars

pytestmark = pytest.mark.slow  # the fast tier (pytest -m 'not slow') leaves these out

GRID = [
    sys.executable,
    os.path.join(ROOT, "benchmark", "run_grid.py"),
    "--scripts",
    "dqn.py",
    "dqn_polyak.py",
    "--envs",
    "CartPole-v1",
    "--seeds",
    "1",
    "2",
    "--workers",
    "2",
    "--flags=--total-timesteps 300 --learning-starts 200 --batch-size 32 --no-cuda",
]


def test_grid_runs_skips_complete_runs_and_plots(tmp_path):
    first = subprocess.run([*GRID, "--root", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stdout + first.stderr
    assert first.stdout.count(": done in ") == 4 and "4 of 4 runs complete" in first.stdout
    run_dirs = sorted(d for d in os.listdir(tmp_path / "runs") if os.path.isdir(tmp_path / "runs" / d))
    assert [d.split("__")[:3] for d in run_dirs] == [
        ["CartPole-v1", exp, seed] for exp in ("dqn", "dqn_polyak") for seed in ("1", "2")
    ]
    again = subprocess.run([*GRID, "--root", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and again.stdout.count("complete, skipped") == 4
    assert sorted(d for d in os.listdir(tmp_path / "runs") if os.path.isdir(tmp_path / "runs" / d)) == run_dirs

    out = tmp_path / "plots"
    plot = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmark", "plot.py"), str(tmp_path / "runs"), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert plot.returncode == 0, plot.stderr
    rows = [
        line.split(" | ") for line in (out / "results.md").read_text().splitlines() if line.startswith("| CartPole")
    ]
    for (_, exp, seeds, final, cleanrl), name in zip(rows, ("dqn", "dqn_polyak")):
        # the final return is the runs' own: mean ± std over seeds of each run's last-20-episode mean
        finals = [
            np.mean([v for _, v in scalars(str(tmp_path / "runs" / d))["charts/episodic_return"]][-20:])
            for d in run_dirs
            if d.split("__")[1] == name
        ]
        assert (exp, seeds, final) == (name, "1 2", f"{np.mean(finals):.2f} ± {np.std(finals):.2f}")
        # CleanRL published dqn.py only: its figure stands beside our dqn.py, not beside the variant
        assert cleanrl.strip(" |") == ("488.69 ± 16.11" if name == "dqn" else "")
    assert len(rows) == 2
    for name in ("CartPole-v1_steps.png", "CartPole-v1_time.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10000
