"""Chooses dqn_polyak.py's default τ: a sweep of τ × env × seed at the scripts' defaults otherwise.

    python benchmark/tau_sweep.py                              # the README's table: ~25 min on 2 cores
    python benchmark/tau_sweep.py --taus 0.01 --seeds 1 --envs CartPole-v1 --total-timesteps 50000

Each run is an ordinary `python dqn_polyak.py --tau T --env-id E --seed S` (plus dqn.py itself as the
baseline), `--workers` at a time with one torch thread each. A run's result (the mean return of its
last 20 training episodes, read from its TensorBoard events, and its wall time) is a row of
benchmark/results/tau_sweep.csv, so an interrupted sweep resumes where it stopped and a rerun skips the
runs already there. Prints a markdown table: mean ± std over seeds.
"""

import argparse
import csv
import glob
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIELDS = ["script", "env_id", "seed", "tau", "total_timesteps", "flags", "last20_return", "wall_s"]
lock = threading.Lock()


def key(row):
    return row["script"], row["env_id"], str(row["seed"]), str(row["tau"]), str(row["total_timesteps"])


def run(job, opts, done):
    script, tau, env_id, seed = job
    row = dict(
        script=script, env_id=env_id, seed=seed, tau="" if tau is None else tau, total_timesteps=opts.total_timesteps
    )
    if key(row) in done:
        return done[key(row)]
    name = f"{env_id}__{script[:-3]}__tau{row['tau'] or '-'}__{seed}__{opts.total_timesteps}"
    work = os.path.join(ROOT, "benchmark", "results", "work", "tau_sweep", name)
    os.makedirs(work, exist_ok=True)
    flags = ["--env-id", env_id, "--seed", str(seed), "--total-timesteps", str(opts.total_timesteps), "--no-cuda"]
    flags += ["--tau", str(tau)] if tau is not None else []
    start = time.time()
    subprocess.run(
        [sys.executable, os.path.join(ROOT, script), *flags],
        cwd=work,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        check=True,
        stdout=subprocess.DEVNULL,
    )
    (run_dir,) = glob.glob(os.path.join(work, "runs", "*"))
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    returns = [e.value for e in acc.Scalars("charts/episodic_return")]
    row.update(flags=" ".join(flags), last20_return=float(np.mean(returns[-20:])), wall_s=round(time.time() - start, 1))
    with lock:
        new = not os.path.exists(opts.results)
        with open(opts.results, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=FIELDS)
            if new:
                writer.writeheader()
            writer.writerow(row)
    print(f"{name}: last-20 mean return {row['last20_return']:.2f} ({row['wall_s']} s)", flush=True)
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--taus", type=float, nargs="+", default=[0.001, 0.005, 0.01, 0.05])
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "Acrobot-v1"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--total-timesteps", type=int, default=500000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--results", default=os.path.join(ROOT, "benchmark", "results", "tau_sweep.csv"))
    opts = parser.parse_args()
    done = {}
    if os.path.exists(opts.results):
        with open(opts.results, newline="") as f:
            done = {key(row): row for row in csv.DictReader(f)}
    jobs = [("dqn_polyak.py", tau, env_id, seed) for tau in opts.taus for env_id in opts.envs for seed in opts.seeds]
    jobs += [("dqn.py", None, env_id, seed) for env_id in opts.envs for seed in opts.seeds]
    with ThreadPoolExecutor(opts.workers) as pool:
        results = list(pool.map(lambda job: run(job, opts, done), jobs))
    print(
        f"\n| τ ({opts.total_timesteps:,} steps, seeds {' '.join(map(str, opts.seeds))}) | "
        + " | ".join(opts.envs)
        + " |"
    )
    print("|---" * (len(opts.envs) + 1) + "|")
    for script, tau in [("dqn_polyak.py", str(tau)) for tau in opts.taus] + [("dqn.py", "")]:
        cells = []
        for env_id in opts.envs:
            values = [
                float(r["last20_return"])
                for r in results
                if r["script"] == script and str(r["tau"]) == tau and r["env_id"] == env_id
            ]
            cells.append(f"{np.mean(values):.2f} ± {np.std(values):.2f}")
        print(f"| {tau or 'dqn.py (hard copy every 500 steps)'} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
