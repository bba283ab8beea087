"""Runs a grid of experiments, scripts × variants × env ids × seeds, as ordinary command lines, N at a time.

    python benchmark/run_grid.py --scripts dqn.py dqn_polyak.py \\
        --envs CartPole-v1 Acrobot-v1 MountainCar-v0 --seeds 1 2 3 --workers 2
    python benchmark/run_grid.py --scripts dqn_atari.py --envs BreakoutNoFrameskip-v4 --seeds 1 \\
        --flags="--total-timesteps 200000 --bf16" --workers 1 --threads 2
    python benchmark/run_grid.py --variant dqn= --variant "double_dqn=--double-dqn" --flags="--eval-frequency 10000"

--variant NAME=FLAGS (repeated) crosses the grid with variants: a variant's runs get its FLAGS after --flags,
and --exp-name NAME, so that each variant's runs are told apart (in runs/, by plot.py, in TensorBoard).

Each run is `python SCRIPT --env-id ENV --seed SEED FLAGS...` started in --root (default: the repo's
root), so it logs to --root/runs/ like any run; each worker process gets OMP_NUM_THREADS=--threads.
A run already complete there (its TensorBoard SPS reached its total steps) is skipped; one that
stopped midway with a checkpoint is resumed from it. Prints a line a run, and the runs' directories.

    python benchmark/run_grid.py --scripts dqn.py dqn_polyak.py --envs CartPole-v1 Acrobot-v1 \\
        --seeds 1 2 3 4 5 --root sweeps/tau --backend slurm --partition cpu --time 01:00:00 --wait

--backend slurm hands the same grid to Slurm instead: one job array, one array task a run, submitted
with sbatch. Task i runs this script with --task i, which does for run i what the local backend does
(skips it if complete, resumes it from its checkpoint, else runs the same command line), on
--threads CPUs with OMP_NUM_THREADS=--threads, so runs/ looks the same. Only the runs not yet
complete are submitted. The batch script is written to --root/runs/slurm/ (readable, and `sbatch
FILE` submits it again), each task's log beside it. --wait blocks until the array ends and prints
which runs completed and which failed; without it the job id is printed and the runner returns:
run the same command again later to see the state and resubmit what is left.
"""

import argparse
import glob
import os
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from tb import events  # benchmark/tb.py: the TensorBoard reader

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
    sps = events(run_dir, keep=1).get("charts/SPS")
    return sps[-1].step if sps else 0


def flags_of(job, opts) -> list[str]:
    """The run's flags: --flags, then its variant's flags and name."""
    _, (variant, variant_flags), _, _ = job
    return shlex.split(opts.flags) + shlex.split(variant_flags) + (["--exp-name", variant] if variant else [])


def exp_name(job, opts) -> str:
    flags = flags_of(job, opts)
    return flags[flags.index("--exp-name") + 1] if "--exp-name" in flags else job[0][:-3]


def describe(job) -> str:
    script, (variant, _), env_id, seed = job
    return f"{script}{' ' + variant if variant else ''} {env_id} seed {seed}"


def run_log(root: str, env_id: str, exp: str, seed: int) -> str:
    return os.path.join(root, "runs", f"{env_id}__{exp}__{seed}.log".replace("/", "-"))


def complete(job, opts) -> bool:
    script, _, env_id, seed = job
    run_dir = existing_run(opts.root, env_id, exp_name(job, opts), seed)
    return bool(run_dir) and steps_logged(run_dir) >= total_steps(script, flags_of(job, opts))


def run(job, opts):
    script, _, env_id, seed = job
    flags = flags_of(job, opts)
    exp = exp_name(job, opts)
    run_dir = existing_run(opts.root, env_id, exp, seed)
    name = describe(job)
    cmd = [sys.executable, os.path.join(ROOT, script), "--env-id", env_id, "--seed", str(seed), *flags]
    if complete(job, opts):
        print(f"{name}: complete, skipped ({os.path.relpath(run_dir, opts.root)})", flush=True)
        return run_dir
    if run_dir and os.path.exists(os.path.join(run_dir, "checkpoint.pt")):
        cmd += ["--resume", run_dir]
    start = time.time()
    env = dict(os.environ, OMP_NUM_THREADS=str(opts.threads))
    log = run_log(opts.root, env_id, exp, seed)
    os.makedirs(os.path.dirname(log), exist_ok=True)
    with open(log, "w") as out:
        code = subprocess.run(cmd, cwd=opts.root, env=env, stdout=out, stderr=subprocess.STDOUT).returncode
    if code != 0:
        print(f"{name}: FAILED (exit {code}), see {log}", flush=True)
        return None
    run_dir = existing_run(opts.root, env_id, exp, seed)
    print(f"{name}: done in {time.time() - start:.0f} s ({os.path.relpath(run_dir, opts.root)})", flush=True)
    return run_dir


def fail(message: str):
    raise SystemExit(f"run_grid.py: error: {message}")


def slurm(jobs, opts) -> int:
    """Submits the runs not yet complete as one job array; with --wait, reports on them when it ends."""
    sbatch = shutil.which("sbatch")
    if sbatch is None:
        fail(
            "--backend slurm needs Slurm's sbatch, which is not on PATH: run this where you submit jobs "
            "(a cluster's login node), or use --backend local."
        )
    todo = [i for i, job in enumerate(jobs) if not complete(job, opts)]
    if not todo:
        print(f"all {len(jobs)} runs are complete in {os.path.join(opts.root, 'runs')}: nothing to submit")
        return 0
    folder = os.path.join(opts.root, "runs", "slurm")
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, time.strftime("grid-%Y%m%d-%H%M%S.sbatch"))
    grid = [
        "--scripts",
        *opts.scripts,
        "--envs",
        *opts.envs,
        "--seeds",
        *map(str, opts.seeds),
        f"--flags={opts.flags}",
        *[f"--variant={variant}" for variant in opts.variant or []],
        "--threads",
        str(opts.threads),
        "--root",
        opts.root,
    ]
    options = [
        "--job-name=dqn-grid",
        f"--array={','.join(map(str, todo))}",
        f"--cpus-per-task={opts.threads}",
        f"--output={folder}/%A_%a.log",
        f"--chdir={opts.root}",
    ]
    options += [f"--{name}={getattr(opts, name)}" for name in ("partition", "time", "mem") if getattr(opts, name)]
    with open(path, "w") as f:
        f.write(
            "#!/bin/bash\n# Written by benchmark/run_grid.py --backend slurm: one array task a run of the grid below.\n"
            "# Task i does for run i what the local backend does: skips it if complete, resumes it from its\n"
            "# checkpoint, else runs it. So `sbatch THIS_FILE` again finishes what is left.\n"
        )
        f.writelines(f"#   task {i}: {describe(job)}\n" for i, job in enumerate(jobs))
        f.writelines(f"#SBATCH {option}\n" for option in options)
        if opts.sbatch_args:
            f.write(f"#SBATCH {opts.sbatch_args}\n")
        f.write(f"export OMP_NUM_THREADS={opts.threads}\n")
        f.write(shlex.join([sys.executable, os.path.abspath(__file__), *grid]) + ' --task "$SLURM_ARRAY_TASK_ID"\n')
    proc = subprocess.Popen(
        [sbatch, "--parsable", *(["--wait"] if opts.wait else []), path],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    job_id = proc.stdout.readline().strip().split(";")[0]
    if not job_id:
        error = [line.removeprefix("sbatch: error: ") for line in proc.stderr.read().strip().splitlines()]
        fail(f"sbatch refused the job array ({'; '.join(error) or f'exit {proc.wait()}'}); the batch script is {path}.")
    others = f" (the other {len(jobs) - len(todo)} are complete)" if len(todo) < len(jobs) else ""
    print(f"submitted job array {job_id}: {len(todo)} of {len(jobs)} runs{others}; batch script {path}", flush=True)
    if not opts.wait:
        print(
            f"`squeue -j {job_id}` shows its tasks; run this command again to see which runs completed and to "
            f"resubmit the others."
        )
        return 0
    proc.wait()
    failed = [i for i in todo if not complete(jobs[i], opts)]
    print(
        f"job array {job_id} ended: {len(todo) - len(failed)} of {len(todo)} submitted runs complete "
        f"({len(jobs) - len(failed)} of {len(jobs)} in the grid)"
    )
    for i in failed:
        _, _, env_id, seed = jobs[i]
        print(
            f"  FAILED: {describe(jobs[i])}: task log {folder}/{job_id}_{i}.log, run log "
            f"{run_log(opts.root, env_id, exp_name(jobs[i], opts), seed)}"
        )
    return 1 if failed else 0


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scripts", nargs="+", default=["dqn.py"])
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--flags", default="", help='extra flags for every run, one string: --flags="--no-cuda"')
    parser.add_argument(
        "--variant",
        action="append",
        metavar="NAME=FLAGS",
        help='a variant, its runs named NAME and given FLAGS: --variant "double_dqn=--double-dqn"; repeat it for more',
    )
    parser.add_argument("--workers", type=int, default=2, help="runs at a time (local backend)")
    parser.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of each run (and its Slurm CPUs)")
    parser.add_argument("--root", default=ROOT, help="the directory the runs start in (their runs/ is there)")
    parser.add_argument("--backend", choices=["local", "slurm"], default="local")
    parser.add_argument("--partition", help="Slurm partition (sbatch --partition)")
    parser.add_argument("--time", help="Slurm time limit of each run, e.g. 01:00:00 (sbatch --time)")
    parser.add_argument("--mem", help="Slurm memory of each run, e.g. 4G (sbatch --mem)")
    parser.add_argument("--sbatch-args", default="", help='more sbatch options, one string: --sbatch-args="--qos=long"')
    parser.add_argument("--wait", action="store_true", help="Slurm: block until the array ends, then report")
    parser.add_argument("--task", type=int, help=argparse.SUPPRESS)  # a Slurm array task: run i of the grid
    opts = parser.parse_args()
    opts.root = os.path.abspath(opts.root)
    given = [tuple(variant.split("=", 1)) for variant in opts.variant or []]
    if any(len(variant) != 2 or not variant[0] for variant in given):
        fail("--variant takes NAME=FLAGS, e.g. --variant double_dqn=--double-dqn (dqn= for none).")
    variants = given or [(None, "")]
    jobs = [
        (script, variant, env_id, seed)
        for script in opts.scripts
        for variant in variants
        for env_id in opts.envs
        for seed in opts.seeds
    ]
    if opts.variant and len(opts.scripts) > 1:
        fail("--variant names the runs of one script: give one of --scripts, or run the grid once per script.")
    if opts.task is not None:
        sys.exit(0 if run(jobs[opts.task], opts) else 1)
    if opts.backend == "slurm":
        sys.exit(slurm(jobs, opts))
    with ThreadPoolExecutor(opts.workers) as pool:
        done = list(pool.map(lambda job: run(job, opts), jobs))
    failed = done.count(None)
    print(f"{len(done) - failed} of {len(done)} runs complete in {os.path.join(opts.root, 'runs')}")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
