"""benchmark/run_grid.py and benchmark/plot.py on a tiny grid: two 300-step runs."""
import os
import subprocess
import sys

from helpers import ROOT

GRID = [sys.executable, os.path.join(ROOT, "benchmark", "run_grid.py"), "--scripts", "dqn.py", "--envs", "CartPole-v1",
        "--seeds", "1", "2", "--workers", "2",
        "--flags=--total-timesteps 300 --learning-starts 200 --batch-size 32 --no-cuda"]


def test_grid_runs_skips_complete_runs_and_plots(tmp_path):
    first = subprocess.run([*GRID, "--root", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stdout + first.stderr
    assert first.stdout.count(": done in ") == 2 and "2 of 2 runs complete" in first.stdout
    run_dirs = sorted(d for d in os.listdir(tmp_path / "runs") if os.path.isdir(tmp_path / "runs" / d))
    assert [d.split("__")[:3] for d in run_dirs] == [["CartPole-v1", "dqn", "1"], ["CartPole-v1", "dqn", "2"]]
    again = subprocess.run([*GRID, "--root", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and again.stdout.count("complete, skipped") == 2
    assert sorted(d for d in os.listdir(tmp_path / "runs") if os.path.isdir(tmp_path / "runs" / d)) == run_dirs

    out = tmp_path / "plots"
    plot = subprocess.run([sys.executable, os.path.join(ROOT, "benchmark", "plot.py"), str(tmp_path / "runs"),
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert plot.returncode == 0, plot.stderr
    rows = [line for line in (out / "results.md").read_text().splitlines() if line.startswith("| CartPole")]
    assert len(rows) == 1 and rows[0].startswith("| CartPole-v1 | dqn | 1 2 | ") and "488.69 ± 16.11" in rows[0]
    for name in ("CartPole-v1_steps.png", "CartPole-v1_time.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10000
