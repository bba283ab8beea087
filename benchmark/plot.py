"""Learning curves and a results table from runs' TensorBoard logs.

    python benchmark/plot.py runs/ --out benchmark/results/classic
    python benchmark/plot.py benchmark/results/work/grid/runs --envs CartPole-v1 --out /tmp/plots
    python benchmark/plot.py ours=DIR_A cleanrl=DIR_B --out /tmp/both     # two programs' runs, told apart
    python benchmark/plot.py runs/ --tag eval/q_estimate --out /tmp/q     # another tag than the return

Finds every run directory under the given paths (named {env_id}__{exp_name}__{seed}__{time}, as the
scripts name them; a path given as LABEL=PATH names its runs' experiments LABEL/exp_name), reads the
tag (charts/episodic_return unless --tag says otherwise) with benchmark/tb.py, groups the runs by
environment and experiment, and writes for each environment two PNGs: the mean over seeds of the
tag (each seed smoothed over 20 points) with the seeds' min-max band, against environment steps
({env}_steps.png) and against wall-clock time ({env}_time.png). results.md gets a markdown table of
the final value: mean ± std over seeds of each run's mean of its last --last points, and, on the
rows of this project's dqn.py and dqn_atari.py, CleanRL's published figure for its script of the
same name (none beside variants such as dqn_polyak, whose algorithm CleanRL did not publish).
Another --tag than the return names the files after it: {env}_{tag}_steps.png, results_{tag}.md.
"""

import argparse
import collections
import os
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from tb import events  # benchmark/tb.py: the TensorBoard reader

# CleanRL's published results, from its documentation (docs.cleanrl.dev/rl-algorithms/dqn/: 3 seeds; dqn.py
# at 500k steps, dqn_atari.py at 10M), by (env, experiment name)
CLEANRL = {
    ("CartPole-v1", "dqn"): "488.69 ± 16.11",
    ("Acrobot-v1", "dqn"): "-91.54 ± 7.20",
    ("MountainCar-v0", "dqn"): "-194.95 ± 8.48",
    ("BreakoutNoFrameskip-v4", "dqn_atari"): "366.9 ± 39.9 (10M steps)",
    ("PongNoFrameskip-v4", "dqn_atari"): "20.25 ± 0.41 (10M steps)",
}
RUN = re.compile(r"^(?P<env>.+)__(?P<exp>[^_].*?)__(?P<seed>\d+)__(?P<time>\d+)(-\d+)?$")  # -2: same second


def find_runs(paths):
    """(env_id, exp_name, seed, run_dir) of every run directory under the paths."""
    found = []
    for path in paths:
        for parent, _, files in os.walk(path):
            if any(f.startswith("events.out.tfevents") for f in files):
                rel = os.path.relpath(parent, path)
                rel = rel.split("runs" + os.sep, 1)[-1]  # ALE/Breakout-v5__... keeps its namespace
                match = RUN.match(rel.replace(os.sep, "/")) or RUN.match(os.path.basename(parent))
                if match:
                    found.append((match["env"], match["exp"], int(match["seed"]), parent))
    return found


def curve(run_dir, tag):
    """The tag's steps, seconds since the run's first point, and values."""
    logged = events(run_dir)
    points = logged.get(tag, [])
    first = min((tag_events[0].wall_time for tag_events in logged.values()), default=0)
    return (
        np.array([e.step for e in points]),
        np.array([e.wall_time - first for e in points]),
        np.array([e.value for e in points]),
    )


def smooth(values, window=20):
    out = np.cumsum(values, dtype=float)
    out[window:] = out[window:] - out[:-window]
    return out / np.minimum(np.arange(1, len(values) + 1), window)


def plot(env_id, groups, axis, out_dir, tag):
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for exp_name, runs in sorted(groups.items()):
        curves = [(x if axis == "steps" else t, smooth(r)) for _, (x, t, r) in sorted(runs.items()) if len(r)]
        if not curves:
            continue
        end = min(c[0][-1] for c in curves)
        grid = np.linspace(0, end, 200)
        ys = np.array([np.interp(grid, x, y) for x, y in curves])
        ax.plot(grid, ys.mean(0), label=f"{exp_name} ({len(curves)} seeds)")
        ax.fill_between(grid, ys.min(0), ys.max(0), alpha=0.2)
    ax.set_xlabel("environment steps" if axis == "steps" else "wall-clock time (s)")
    ax.set_ylabel(f"{tag} (20-point mean)")
    ax.set_title(env_id)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = os.path.join(out_dir, f"{env_id.replace('/', '-')}{suffix(tag)}_{axis}.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def published(env_id: str, exp_name: str, tag: str) -> str:
    """CleanRL's figure for the experiment's return (LABEL/dqn: for dqn's), else nothing."""
    return CLEANRL.get((env_id, exp_name.rpartition("/")[2]), "") if tag == "charts/episodic_return" else ""


def suffix(tag: str) -> str:
    return "" if tag == "charts/episodic_return" else "_" + tag.replace("/", "_")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="+", help="directories holding run directories (e.g. runs/), or LABEL=DIR")
    parser.add_argument("--tag", default="charts/episodic_return", help="the scalar drawn and tabulated")
    parser.add_argument("--out", default=os.path.join("benchmark", "results"))
    parser.add_argument("--envs", nargs="*", help="only these env ids")
    parser.add_argument("--exps", nargs="*", help="only these experiment names")
    parser.add_argument("--last", type=int, default=20, help="the final value is the mean of this many last points")
    opts = parser.parse_args()
    os.makedirs(opts.out, exist_ok=True)
    data = collections.defaultdict(lambda: collections.defaultdict(dict))
    for path in opts.paths:
        label, _, folder = path.rpartition("=")
        for env_id, exp_name, seed, run_dir in find_runs([folder]):
            if (opts.envs and env_id not in opts.envs) or (opts.exps and exp_name not in opts.exps):
                continue
            steps, seconds, values = curve(run_dir, opts.tag)
            if len(values):  # a run that never logged the tag (eval/ without --eval-frequency) is left out
                data[env_id][f"{label}/{exp_name}" if label else exp_name][seed] = (steps, seconds, values)
    if not data:
        raise SystemExit(f"plot.py: error: no run under {' '.join(opts.paths)} logged {opts.tag}.")
    rows = [
        f"| env | script | seeds | final {opts.tag} (mean ± std of last-{opts.last} means) | CleanRL (published) |",
        "|---|---|---|---|---|",
    ]
    for env_id in sorted(data):
        for axis in ("steps", "time"):
            print(plot(env_id, data[env_id], axis, opts.out, opts.tag))
        for exp_name, runs in sorted(data[env_id].items()):
            finals = [r[-opts.last :].mean() for _, (_, _, r) in sorted(runs.items()) if len(r)]
            rows.append(
                f"| {env_id} | {exp_name} | {' '.join(map(str, sorted(runs)))} | "
                f"{np.mean(finals):.2f} ± {np.std(finals):.2f} | {published(env_id, exp_name, opts.tag)} |"
            )
    table = "\n".join(rows) + "\n"
    with open(os.path.join(opts.out, f"results{suffix(opts.tag)}.md"), "w") as f:
        f.write(table)
    print(table)


if __name__ == "__main__":
    main()
