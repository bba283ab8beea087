"""Times the default run of dqn.py (or dqn_polyak.py): CartPole-v1, 500k steps, CPU, one torch thread.

    python benchmark/speed_classic.py                     # dqn.py, seeds 1 2 3
    python benchmark/speed_classic.py --script dqn_polyak.py --seeds 1
    python benchmark/speed_classic.py -- --env-id Acrobot-v1   # extra flags after --

Prints, per seed, the wall time, the steps per second and the mean return of the last 20 training
episodes (read back from the run's TensorBoard events), then the mean over seeds. The runs are kept
under benchmark/results/work/speed_classic/ (git ignores it). Run it on an otherwise idle machine:
the figures are wall-clock.
"""

import argparse
import glob
import os
import subprocess
import sys
import time

from machine import machine  # benchmark/machine.py, beside this script
from tb import events, values  # benchmark/tb.py: the TensorBoard reader

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def last_returns(run_dir: str, n: int = 20) -> list[float]:
    return values(run_dir, "charts/episodic_return")[-n:]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", default="dqn.py")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("extra", nargs="*", help="flags passed on to the script (after --)")
    opts = parser.parse_args()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    print(machine(), flush=True)
    results = []
    work = os.path.join(ROOT, "benchmark", "results", "work", "speed_classic")
    os.makedirs(work, exist_ok=True)
    # start-up (imports, env and network set-up, Adam's first call): a 1,000-step run without learning
    cmd = [
        sys.executable,
        os.path.join(ROOT, opts.script),
        "--total-timesteps",
        "1000",
        "--learning-starts",
        "1000",
        "--checkpoint-frequency",
        "0",
        "--no-cuda",
        *opts.extra,
    ]
    start = time.perf_counter()
    subprocess.run(cmd, cwd=work, env=env, check=True, stdout=subprocess.DEVNULL)
    print(f"{opts.script} start-up and 1,000 steps: {time.perf_counter() - start:.1f} s", flush=True)
    for seed in opts.seeds:
        cmd = [sys.executable, os.path.join(ROOT, opts.script), "--seed", str(seed), "--no-cuda", *opts.extra]
        start = time.perf_counter()
        subprocess.run(cmd, cwd=work, env=env, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - start
        run_dir = max(glob.glob(os.path.join(work, "runs", "*")), key=os.path.getmtime)  # the newest: this run
        steps = events(run_dir)["charts/SPS"][-1].step
        returns = last_returns(run_dir)
        results.append((wall, steps / wall, sum(returns) / len(returns)))
        print(
            f"{opts.script} seed {seed}: {wall:6.1f} s wall, {steps / wall:6,.0f} SPS (incl. start-up), "
            f"mean return of the last 20 episodes {results[-1][2]:.2f}",
            flush=True,
        )
    n = len(results)
    print(
        f"{opts.script} mean over {n} seeds: {sum(r[0] for r in results) / n:.1f} s, "
        f"{sum(r[1] for r in results) / n:,.0f} SPS, last-20 return {sum(r[2] for r in results) / n:.2f}"
    )


if __name__ == "__main__":
    main()
