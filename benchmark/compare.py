"""This project side by side with CleanRL 1.2.0 (and SB3's DQN), on this machine, in one invocation.

    python benchmark/compare.py --what speed       # CartPole-v1 500k steps and Breakout 7k steps, 3 rounds each
    python benchmark/compare.py --what speed --pairs 5 --cartpole-steps 100000 --envs cartpole --no-sb3
    python benchmark/compare.py --what speed --before HEAD~3 --envs cartpole   # our scripts at a revision too
    python benchmark/compare.py --what returns     # CartPole-v1, Acrobot-v1, MountainCar-v0, seeds 1-3, 500k steps
    python benchmark/compare.py --what atari-returns   # Breakout, seed 1, docs/results.md's 250k-step schedule (~75 min)

The references are installed by this script from the package registry, the first time, into the git-ignored
benchmark/.venvs/cleanrl-1.2.0: CleanRL 1.2.0 (`--no-deps --ignore-requires-python`: it declares Python < 3.11)
with what its dqn.py and dqn_atari.py import, at versions that work together (gymnasium 0.29.1, the API those
scripts were written for; ale-py 0.10.2; stable-baselines3 2.3.2 for their replay memory and Atari wrappers,
and for its own DQN; numpy 1.26.4) and the same torch as ours, so that all run the same kernels.

speed: rounds of runs, ours, CleanRL's, then SB3's (CartPole only), one after the other (never two at once), with
the same hyperparameters and thread settings: CartPole-v1 with dqn.py's defaults (CleanRL's are the same; SB3
is given them, its loss staying Huber with gradients clipped at norm 10) and OMP_NUM_THREADS=1 (one thread is
our default), Breakout with learning from step 1,000 (so 6,000 of 7,000 steps learn), a 100k memory and
torch's default threads. Each run's wall time (the whole process, start-up included) and learning-phase SPS
(from the wall-clock times of the runs' own TensorBoard points), and the median ratios over the rounds.
returns: both programs on the classic-control grid with their defaults, two runs at a time, then each run's
final return (the mean of its last 20 episodes), mean ± std over seeds, beside CleanRL's published figure.
atari-returns: both programs' dqn_atari.py on Breakout, seed 1, with the same flags (docs/results.md's 250k-step schedule,
fp32 since CleanRL has no bf16), both at once with one thread each; the mean of the last 100 episodes.
Outputs go to benchmark/results/compare_{speed,returns,atari_returns}.txt; run on an otherwise idle machine.
"""

import argparse
import contextlib
import glob
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from machine import machine  # benchmark/machine.py, beside this script
from plot import CLEANRL  # CleanRL's published results, by (env, experiment)
from tb import events, values  # benchmark/tb.py: the TensorBoard reader

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
VENV = os.path.join(HERE, ".venvs", "cleanrl-1.2.0")
PACKAGES = [
    "torch==2.13.0",
    "gymnasium==0.29.1",
    "numpy==1.26.4",
    "stable-baselines3==2.3.2",
    "ale-py==0.10.2",
    "opencv-python==4.10.0.84",
    "tensorboard==2.22.0",
    "setuptools",
]  # setuptools: 1.2.0 imports distutils
WORK = os.path.join(HERE, "results", "work", "compare")
NAMES = {"ours": "this project", "cleanrl": "CleanRL 1.2.0", "sb3": "SB3 2.3.2 DQN"}
SOURCES = {}  # program: the folder its scripts are run from, copied when the benchmark starts (see snapshot)


def snapshot(revisions: list[str]):
    """Copies our scripts as they are now (and as they are at each git revision given) into results/work, so
    that the rounds run the code of the benchmark's start, whatever is edited while they run."""
    for program, revision in [("ours", None), *((f"ours at {rev}", rev) for rev in revisions)]:
        folder = os.path.join(WORK, "sources", program.replace(" ", "_"))
        os.makedirs(folder, exist_ok=True)
        for script in ("dqn.py", "dqn_atari.py"):
            if revision:
                text = subprocess.run(
                    ["git", "show", f"{revision}:{script}"], cwd=ROOT, check=True, capture_output=True, text=True
                ).stdout
            else:
                text = open(os.path.join(ROOT, script)).read()
            with open(os.path.join(folder, script), "w") as f:
                f.write(text)
        SOURCES[program] = folder


def cleanrl_python() -> str:
    python = os.path.join(VENV, "bin", "python")
    if not os.path.exists(os.path.join(VENV, ".complete")):
        print(f"installing CleanRL 1.2.0 into {os.path.relpath(VENV, ROOT)} (once)", flush=True)
        subprocess.run([sys.executable, "-m", "venv", VENV], check=True)
        subprocess.run([python, "-m", "pip", "install", "-q", *PACKAGES], check=True)
        subprocess.run(
            [python, "-m", "pip", "install", "-q", "--no-deps", "--ignore-requires-python", "cleanrl==1.2.0"],
            check=True,
        )
        open(os.path.join(VENV, ".complete"), "w").close()
    return python


# Stable-Baselines3's DQN with dqn.py's defaults (SB3's own loss is Huber, with gradients clipped at norm 10):
# a second reference for CartPole-v1's speed; argv: the total steps
SB3_DQN = """import sys; from stable_baselines3 import DQN
DQN("MlpPolicy", "CartPole-v1", learning_rate=2.5e-4, buffer_size=10000, learning_starts=10000, batch_size=128, tau=1.0,
    gamma=0.99, train_freq=10, gradient_steps=1, target_update_interval=500, exploration_fraction=0.5,
    exploration_final_eps=0.05, policy_kwargs=dict(net_arch=[120, 84]), seed=1, device="cpu",
    tensorboard_log="runs").learn(int(sys.argv[1]))"""


def command(program: str, script: str, flags: list[str]) -> list[str]:
    """The same run in each program (CleanRL's scripts take booleans as `--cuda False`)."""
    if program in SOURCES:
        return [sys.executable, os.path.join(SOURCES.get(program, ROOT), f"{script}.py"), "--no-cuda", *flags]
    if program == "sb3":  # only CartPole-v1 with dqn.py's defaults
        return [cleanrl_python(), "-c", SB3_DQN, flags[flags.index("--total-timesteps") + 1]]
    # ale-py 0.10 registers its games when imported, which gymnasium 0.29 does not do: import it, then run the script
    launch = (
        f"import runpy{', ale_py' if script == 'dqn_atari' else ''}; runpy.run_module('cleanrl.{script}', "
        "run_name='__main__', alter_sys=True)"
    )
    return [cleanrl_python(), "-c", launch, "--cuda", "False", *flags]


def timed_run(
    program: str, script: str, flags: list[str], cwd: str, threads: int | None, name: str = ""
) -> tuple[float, str]:
    """Runs one program to the end in `cwd`; returns its wall time and its run directory (the new one whose
    name starts with `name`: another run may be going on in the same directory)."""
    os.makedirs(cwd, exist_ok=True)
    before = set(glob.glob(os.path.join(cwd, "runs", "*")))
    env = dict(os.environ, **({"OMP_NUM_THREADS": str(threads)} if threads else {}))
    if not threads:
        env.pop("OMP_NUM_THREADS", None)
    start = time.perf_counter()
    with open(os.path.join(cwd, f"{program.replace(' ', '_')}.log"), "a") as log:
        subprocess.run(
            command(program, script, flags), cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT, check=True
        )
    seconds = time.perf_counter() - start
    (run_dir,) = [
        d for d in set(glob.glob(os.path.join(cwd, "runs", "*"))) - before if os.path.basename(d).startswith(name)
    ]
    return seconds, run_dir


def learning_sps(run_dir: str, learning_starts: int, tag: str = "charts/SPS") -> float:
    """Steps per second between the first and last `tag` points past learning_starts + 1000 (ours and CleanRL
    log charts/SPS every 100 steps while learning, SB3 rollout/ep_rew_mean every 4 episodes; the first thousand
    steps are left to warm up)."""
    points = [(e.step, e.wall_time) for e in events(run_dir).get(tag, []) if e.step > learning_starts + 1000]
    return (points[-1][0] - points[0][0]) / (points[-1][1] - points[0][1])


def speed(cli, out):
    cases = [
        ("CartPole-v1", "dqn", ["--total-timesteps", str(cli.cartpole_steps)], 1, 10000),
        (
            "BreakoutNoFrameskip-v4",
            "dqn_atari",
            [
                "--env-id",
                "BreakoutNoFrameskip-v4",
                "--total-timesteps",
                str(cli.atari_steps),
                "--learning-starts",
                "1000",
                "--buffer-size",
                "100000",
            ],
            None,
            1000,
        ),
    ]
    for env_id, script, flags, threads, learning_starts in cases:
        if env_id.split("-")[0].lower().removesuffix("noframeskip") not in cli.envs:
            continue
        programs = [*SOURCES, *(["cleanrl"] if cli.cleanrl else [])]
        programs += ["sb3"] if script == "dqn" and cli.sb3 else []
        out(f"\n{script}.py on {env_id}: {' '.join(flags)}; OMP_NUM_THREADS={threads or 'unset (torch default)'}")
        out(
            "round | "
            + " | ".join(f"{NAMES.get(p, p)}: wall s, learning SPS" for p in programs)
            + " | ours faster than "
            + ", ".join(NAMES.get(p, p) for p in programs[1:])
            + ": ratio of wall times, of SPS"
        )
        ratios = {p: ([], []) for p in programs[1:]}
        for pair in range(1, cli.pairs + 1):
            results = {}
            for program in programs:  # ours, theirs, ours, theirs, ...
                seconds, run_dir = timed_run(
                    program, script, flags, os.path.join(WORK, "speed", program.replace(" ", "_")), threads
                )
                tag = "rollout/ep_rew_mean" if program == "sb3" else "charts/SPS"
                results[program] = seconds, learning_sps(run_dir, learning_starts, tag)
            (ours, ours_sps) = results["ours"]
            for p in programs[1:]:
                ratios[p][0].append(results[p][0] / ours)
                ratios[p][1].append(ours_sps / results[p][1])
            out(
                f"{pair} | "
                + " | ".join(f"{results[p][0]:.1f}, {results[p][1]:,.0f}" for p in programs)
                + " | "
                + "; ".join(f"{ratios[p][0][-1]:.2f}×, {ratios[p][1][-1]:.2f}×" for p in programs[1:])
            )
        for p in programs[1:]:
            out(
                f"median over {cli.pairs} rounds: ours is {statistics.median(ratios[p][0]):.2f}× faster than {NAMES.get(p, p)} "
                f"in wall time, {statistics.median(ratios[p][1]):.2f}× in learning-phase SPS"
            )


def returns(cli, out):
    envs, seeds = ["CartPole-v1", "Acrobot-v1", "MountainCar-v0"], [1, 2, 3]
    jobs = [(program, env_id, seed) for env_id in envs for seed in seeds for program in ("ours", "cleanrl")]

    def one(job):
        program, env_id, seed = job
        cwd, done = (
            os.path.join(WORK, "returns", program),
            os.path.join(WORK, "returns", program, f"{env_id}__{seed}.done"),
        )
        if not os.path.exists(done):
            seconds, run_dir = timed_run(
                program, "dqn", ["--env-id", env_id, "--seed", str(seed)], cwd, 1, f"{env_id}__dqn__{seed}__"
            )
            with open(done, "w") as f:
                f.write(f"{run_dir}\n{seconds:.1f}\n")
        run_dir, seconds = open(done).read().split()
        return job, values(run_dir, "charts/episodic_return")[-20:], float(seconds)

    with ThreadPoolExecutor(cli.workers) as pool:
        finals = {job: (np.mean(last), seconds) for job, last, seconds in pool.map(one, jobs)}
    out(
        f"\nfinal return (mean ± std over seeds {seeds} of each run's last-20-episode mean), both programs' dqn.py "
        f"defaults, 500k steps, {cli.workers} runs at a time; each seed's in parentheses"
    )
    out("| env | this project's dqn.py | CleanRL 1.2.0 dqn.py, run here | CleanRL published (3 seeds) |")
    out("|---|---|---|---|")
    for env_id in envs:
        cells = []
        for program in ("ours", "cleanrl"):
            values = [finals[(program, env_id, seed)][0] for seed in seeds]
            cells.append(f"{np.mean(values):.2f} ± {np.std(values):.2f} ({', '.join(f'{v:.1f}' for v in values)})")
        out(f"| {env_id} | {cells[0]} | {cells[1]} | {CLEANRL.get((env_id, 'dqn'), '')} |")


def atari_returns(cli, out):
    env_id, seed = "BreakoutNoFrameskip-v4", 1
    flags = [
        "--env-id",
        env_id,
        "--seed",
        str(seed),
        "--total-timesteps",
        str(cli.atari_returns_steps),
        "--learning-starts",
        "20000",
        "--exploration-fraction",
        "0.2",
        "--buffer-size",
        "100000",
    ]

    def one(program):
        cwd = os.path.join(WORK, "atari_returns", program)
        done = os.path.join(cwd, f"{env_id}__{seed}__{cli.atari_returns_steps}.done")
        if not os.path.exists(done):
            seconds, run_dir = timed_run(program, "dqn_atari", flags, cwd, 1, f"{env_id}__dqn_atari__{seed}__")
            with open(done, "w") as f:
                f.write(f"{run_dir}\n{seconds:.1f}\n")
        run_dir, seconds = open(done).read().split()
        episodes = values(run_dir, "charts/episodic_return")
        return program, episodes, float(seconds)

    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(one, ["ours", "cleanrl"]))
    out(
        f"\n{env_id}, seed {seed}, both programs' dqn_atari.py with {' '.join(flags[4:])}, fp32, OMP_NUM_THREADS=1, "
        "both at once"
    )
    out("| program | mean of the last 100 episodes (whole games) | best 100-episode mean | episodes | wall time |")
    out("|---|---|---|---|---|")
    for program, episodes, seconds in results:
        means = np.convolve(episodes, np.ones(100) / 100, mode="valid") if len(episodes) >= 100 else [np.nan]
        out(
            f"| {'this project' if program == 'ours' else 'CleanRL 1.2.0'} | {np.mean(episodes[-100:]):.2f} | "
            f"{np.max(means):.2f} | {len(episodes)} | {seconds / 60:.0f} min |"
        )


@contextlib.contextmanager
def output(path: str):
    """A function that prints a line and appends it to `path`, after the command line and the machine."""
    with open(path, "w") as f:

        def out(line):
            print(line, flush=True)
            f.write(line + "\n")
            f.flush()

        out(
            f"# python benchmark/{os.path.basename(sys.argv[0])}{''.join(' ' + a for a in sys.argv[1:])}, "
            f"{time.strftime('%Y-%m-%d')}"
        )
        out(f"machine: {machine()}")
        yield out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--what", choices=["speed", "returns", "atari-returns"], required=True)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--cartpole-steps", type=int, default=500000)
    parser.add_argument("--atari-steps", type=int, default=7000)
    parser.add_argument("--envs", nargs="+", default=["cartpole", "breakout"], help="speed: which of the two")
    parser.add_argument("--no-sb3", dest="sb3", action="store_false", help="speed: leave SB3 out of CartPole-v1")
    parser.add_argument("--atari-returns-steps", type=int, default=250000)
    parser.add_argument("--workers", type=int, default=2, help="returns: runs at a time")
    parser.add_argument("--out", default=None, help="default: benchmark/results/compare_{what}.txt")
    parser.add_argument(
        "--before",
        metavar="REV",
        nargs="*",
        default=[],
        help="speed: our scripts at these git revisions too, in each round",
    )
    parser.add_argument("--no-cleanrl", dest="cleanrl", action="store_false", help="speed: leave CleanRL out")
    cli = parser.parse_args()
    cleanrl_python()
    snapshot(cli.before)
    with output(cli.out or os.path.join(HERE, "results", f"compare_{cli.what.replace('-', '_')}.txt")) as out:
        {"speed": speed, "returns": returns, "atari-returns": atari_returns}[cli.what](cli, out)


if __name__ == "__main__":
    main()
