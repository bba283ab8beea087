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


def test_grid_variants_name_their_runs_and_plot_tells_labelled_folders_apart(tmp_path):
    """--variant NAME=FLAGS: each variant's runs get its flags and --exp-name NAME; plot.py LABEL=DIR --tag TAG
    tabulates any tag, the experiments prefixed with the label."""
    runner = [sys.executable, os.path.join(ROOT, "benchmark", "run_grid.py"), "--seeds", "1", "--root", str(tmp_path)]
    runner += ["--variant", "short=", "--variant", "long=--total-timesteps 400"]
    runner += ["--flags=--total-timesteps 300 --learning-starts 200 --batch-size 32 --no-cuda"]
    proc = subprocess.run(runner, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "2 of 2 runs complete" in proc.stdout, proc.stdout + proc.stderr
    runs = {d.split("__")[1]: str(tmp_path / "runs" / d) for d in os.listdir(tmp_path / "runs") if "__1__" in d}
    assert sorted(runs) == ["long", "short"]  # the variant's flags come after --flags: the later one counts
    assert [max(step for step, _ in scalars(runs[name])["charts/SPS"]) for name in ("short", "long")] == [300, 400]

    out = tmp_path / "plots"
    plot = [sys.executable, os.path.join(ROOT, "benchmark", "plot.py"), f"here={tmp_path / 'runs'}", "--out", str(out)]
    proc = subprocess.run(
        [*plot, "--tag", "charts/epsilon", "--last", "2"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    rows = [line.split(" | ") for line in (out / "results_charts_epsilon.md").read_text().splitlines()[2:]]
    for _, exp, _, final, _ in rows:
        epsilons = [v for _, v in scalars(runs[exp.removeprefix("here/")])["charts/epsilon"]][-2:]
        assert final == f"{np.mean(epsilons):.2f} ± 0.00"
    assert sorted(row[1] for row in rows) == ["here/long", "here/short"]
    assert (out / "CartPole-v1_charts_epsilon_steps.png").read_bytes()[:4] == b"\x89PNG"
