"""Runs a grid of experiments, scripts × env ids × seeds, as ordinary command lines, N at a time.

    python benchmark/run_grid.py --scripts dqn.py dqn_polyak.py \\
        --envs CartPole-v1 Acrobot-v1 MountainCar-v0 --seeds 1 2 3 --workers 2
    python benchmark/run_grid.py --scripts dqn_atari.py --envs BreakoutNoFrameskip-v4 --seeds 1 \\
        --flags="--total-timesteps 200000 --bf16" --workers 1 --threads 2

Each run is `python SCRIPT --env-id ENV --seed SEED FLAGS...` started in --root (default: the repo's
root), so it logs to --root/runs/ like any run; each worker process gets OMP_NUM_THREADS=--threads.
A run already complete there (its TensorBoard SPS reached its total steps) is skipped; one that
stopped midway with a checkpoint is resumed from it. Prints a line a run, and the runs' directories.
"""
import argparse
import glob
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def total_steps(script: str, flags: list[str]) -> int:
    """The run's --total-timesteps: from the flags, else the script's default (as its --help states it)."""
    if "--total-timesteps" in flags:
        return int(flags[flags.index("--total-timesteps") + 1])
    sys.path.insert(0, ROOT)
    module = __import__(script[:-3])
    return module.Args().total_timesteps


def existing_run(root: str, env_id: str, exp_name: str, seed: int):
    runs = sorted(glob.glob(os.path.join(root, "runs", f"{env_id}__{exp_name}__{seed}__*")), key=os.path.getmtime)
    return runs[-1] if runs else None


def steps_logged(run_dir: str) -> int:
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 1})
    acc.Reload()
    return acc.Scalars("charts/SPS")[-1].step if "charts/SPS" in acc.Tags()["scalars"] else 0


def run(job, opts):
    script, env_id, seed = job
    flags = shlex.split(opts.flags)
    exp_name = flags[flags.index("--exp-name") + 1] if "--exp-name" in flags else script[:-3]
    total = total_steps(script, flags)
    run_dir = existing_run(opts.root, env_id, exp_name, seed)
    name = f"{script} {env_id} seed {seed}"
    cmd = [sys.executable, os.path.join(ROOT, script), "--env-id", env_id, "--seed", str(seed), *flags]
    if run_dir and steps_logged(run_dir) >= total:
        print(f"{name}: complete, skipped ({os.path.relpath(run_dir, opts.root)})", flush=True)
        return run_dir
    if run_dir and os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
        cmd += ["--resume", run_dir]
    start = time.time()
    env = dict(os.environ, OMP_NUM_THREADS=str(opts.threads))
    log = os.path.join(opts.root, "runs", f"{env_id}__{exp_name}__{seed}.log".replace("/", "-"))
    os.makedirs(os.path.dirname(log), exist_ok=True)
    with open(log, "w") as out:
        code = subprocess.run(cmd, cwd=opts.root, env=env, stdout=out, stderr=subprocess.STDOUT).returncode
    if code != 0:
        print(f"{name}: FAILED (exit {code}), see {log}", flush=True)
        return None
    run_dir = existing_run(opts.root, env_id, exp_name, seed)
    print(f"{name}: done in {time.time() - start:.0f} s ({os.path.relpath(run_dir, opts.root)})", flush=True)
    return run_dir


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scripts", nargs="+", default=["dqn.py"])
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--flags", default="", help='extra flags for every run, one string: --flags="--no-cuda"')
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of each run")
    parser.add_argument("--root", default=ROOT, help="the directory the runs start in (their runs/ is there)")
    opts = parser.parse_args()
    opts.root = os.path.abspath(opts.root)
    jobs = [(script, env_id, seed) for script in opts.scripts for env_id in opts.envs for seed in opts.seeds]
    with ThreadPoolExecutor(opts.workers) as pool:
        done = list(pool.map(lambda job: run(job, opts), jobs))
    failed = done.count(None)
    print(f"{len(done) - failed} of {len(done)} runs complete in {os.path.join(opts.root, 'runs')}")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
