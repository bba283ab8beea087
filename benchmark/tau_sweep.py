"""Chooses dqn_polyak.py's default τ: a sweep of τ × env × seed at the scripts' defaults otherwise.

    python benchmark/tau_sweep.py                              # the README's table: ~25 min on 2 cores
    python benchmark/tau_sweep.py --taus 0.01 --seeds 1 --envs CartPole-v1 --total-timesteps 50000

Each run is an ordinary `python dqn_polyak.py --tau T --env-id E --seed S` (plus dqn.py itself as the
baseline), `--workers` at a time with one torch thread each. A run's result (the mean return of its
last 20 training episodes, read from its TensorBoard events) is kept in benchmark/results/tau_sweep/,
so an interrupted sweep resumes where it stopped. Prints a markdown table: mean ± std over seeds.
"""
import argparse
import glob
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(job, opts):
    script, tau, env_id, seed = job
    name = f"{env_id}__{script[:-3]}__tau{tau}__{seed}__{opts.total_timesteps}"
    result_path = os.path.join(opts.results, name + ".json")
    if os.path.exists(result_path):
        with open(result_path) as f:
            return json.load(f)
    work = os.path.join(ROOT, "benchmark", "results", "work", "tau_sweep", name)
    os.makedirs(work, exist_ok=True)
    flags = ["--env-id", env_id, "--seed", str(seed), "--total-timesteps", str(opts.total_timesteps), "--no-cuda"]
    if tau is not None:
        flags += ["--tau", str(tau)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run([sys.executable, os.path.join(ROOT, script), *flags], cwd=work, env=env, check=True,
                   stdout=subprocess.DEVNULL)
    (run_dir,) = glob.glob(os.path.join(work, "runs", "*"))
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    returns = [e.value for e in acc.Scalars("charts/episodic_return")]
    result = dict(script=script, tau=tau, env_id=env_id, seed=seed, last20=float(np.mean(returns[-20:])))
    with open(result_path, "w") as f:
        json.dump(result, f)
    print(f"{name}: last-20 mean return {result['last20']:.2f}", flush=True)
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--taus", type=float, nargs="+", default=[0.001, 0.005, 0.01, 0.05])
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "Acrobot-v1"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--total-timesteps", type=int, default=500000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--results", default=os.path.join(ROOT, "benchmark", "results", "tau_sweep"))
    opts = parser.parse_args()
    os.makedirs(opts.results, exist_ok=True)
    jobs = [("dqn_polyak.py", tau, env_id, seed) for tau in opts.taus for env_id in opts.envs for seed in opts.seeds]
    jobs += [("dqn.py", None, env_id, seed) for env_id in opts.envs for seed in opts.seeds]
    with ThreadPoolExecutor(opts.workers) as pool:
        results = list(pool.map(lambda job: run(job, opts), jobs))
    print(f"\n| τ ({opts.total_timesteps:,} steps, seeds {' '.join(map(str, opts.seeds))}) | "
          + " | ".join(opts.envs) + " |")
    print("|---" * (len(opts.envs) + 1) + "|")
    rows = [("dqn_polyak.py", tau) for tau in opts.taus] + [("dqn.py", None)]
    for script, tau in rows:
        cells = []
        for env_id in opts.envs:
            values = [r["last20"] for r in results if r["script"] == script and r["tau"] == tau and r["env_id"] == env_id]
            cells.append(f"{np.mean(values):.2f} ± {np.std(values):.2f}")
        label = f"{tau}" if tau is not None else "dqn.py (hard copy every 500 steps)"
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
