"""DQN against Double DQN, and the overestimation each makes: dqn.py with and without --double-dqn.

    python benchmark/double_dqn.py                     # CartPole-v1 and Acrobot-v1, seeds 1-10, 500k steps
    python benchmark/double_dqn.py --seeds 1 2 --total-timesteps 50000 --out /tmp/ddqn
    python benchmark/double_dqn.py --summarize-only    # the table and figures from the runs already there

Every run is `python dqn.py --env-id ENV --seed SEED --eval-frequency 10000 [--double-dqn]` with the
script's other defaults, made by benchmark/run_grid.py in --root (complete runs are skipped, interrupted
ones resumed). Each evaluation plays 10 episodes at ε = end_e on an environment of its own and logs
eval/q_estimate, the network's mean max_a Q(s, a) over the states it visited, and eval/discounted_return,
the mean discounted return that actually followed them; their gap is the overestimation.

Writes to --out: double_dqn.md, the final returns (the last evaluation's mean and the last 20 training
episodes', mean ± std over seeds, and on CartPole the seeds below 475), the gap at the end, and the
wall time of the runs; and {env}_overestimation.png, both estimates against steps, mean over seeds with
the seeds' min-max band.
"""

import argparse
import glob
import os
import subprocess
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from machine import machine
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

HERE = os.path.dirname(os.path.abspath(__file__))
EXPERIMENTS = {"dqn": [], "double_dqn": ["--double-dqn"]}  # exp name: extra flags
TAGS = ("eval/episodic_return", "eval/q_estimate", "eval/discounted_return", "charts/episodic_return", "charts/SPS")


def read(run_dir: str) -> dict:
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    out = {tag: np.array([(e.step, e.value) for e in acc.Scalars(tag)]) for tag in TAGS if tag in acc.Tags()["scalars"]}
    sps = acc.Scalars("charts/SPS")
    out["wall"] = sps[-1].wall_time - sps[0].wall_time
    return out


def runs(root: str, env_id: str, exp: str, seeds) -> list[dict]:
    found = []
    for seed in seeds:
        dirs = sorted(glob.glob(os.path.join(root, "runs", f"{env_id}__{exp}__{seed}__*")), key=os.path.getmtime)
        if dirs:
            found.append(read(dirs[-1]))
    return found


def mean_std(values) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "Acrobot-v1"])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(1, 11)))
    parser.add_argument("--total-timesteps", type=int, default=500000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--root", default=os.path.join(HERE, "results", "work", "double_dqn"))
    parser.add_argument("--out", default=os.path.join(HERE, "results", "double_dqn"))
    parser.add_argument("--summarize-only", action="store_true")
    cli = parser.parse_args()
    os.makedirs(cli.out, exist_ok=True)
    if not cli.summarize_only:
        for exp, extra in EXPERIMENTS.items():
            flags = " ".join(
                ["--exp-name", exp, "--eval-frequency", "10000", "--total-timesteps", str(cli.total_timesteps), *extra]
            )
            subprocess.run(
                [
                    sys.executable,
                    os.path.join(HERE, "run_grid.py"),
                    "--scripts",
                    "dqn.py",
                    "--envs",
                    *cli.envs,
                    "--seeds",
                    *map(str, cli.seeds),
                    "--workers",
                    str(cli.workers),
                    "--root",
                    cli.root,
                    f"--flags={flags}",
                ],
                check=True,
            )

    lines = [
        f"# dqn.py with and without --double-dqn, {cli.total_timesteps:,} steps, seeds {cli.seeds[0]}–{cli.seeds[-1]}",
        "",
        f"machine: {machine()}",
        "",
        "Final return: the last evaluation (10 episodes at ε = end_e, at the last step) and the last 20 training "
        "episodes, mean ± std over seeds. Gap: the last evaluation's q_estimate − discounted_return, and its mean "
        "over all evaluations of the run.",
        "",
        "| env | experiment | seeds | last evaluation | last 20 training episodes | seeds below 475 (last evaluation) "
        "| gap at the end | gap over the run | wall time a run |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    per_seed = []
    for env_id in cli.envs:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for (exp, _), color in zip(EXPERIMENTS.items(), ("tab:blue", "tab:red")):
            found = [r for r in runs(cli.root, env_id, exp, cli.seeds) if "eval/q_estimate" in r]
            if not found:
                continue
            last_eval = [r["eval/episodic_return"][-1, 1] for r in found]
            last_train = [r["charts/episodic_return"][-20:, 1].mean() for r in found]
            gap = [r["eval/q_estimate"][:, 1] - r["eval/discounted_return"][:, 1] for r in found]
            below = f"{sum(v < 475 for v in last_eval)} of {len(found)}" if env_id == "CartPole-v1" else "–"
            per_seed.append(
                f"- {env_id} {exp}: last evaluation {', '.join(f'{v:.1f}' for v in last_eval)}; last 20 "
                f"training episodes {', '.join(f'{v:.1f}' for v in last_train)}"
            )
            lines.append(
                f"| {env_id} | {exp} | {len(found)} | {mean_std(last_eval)} | {mean_std(last_train)} | {below} "
                f"| {mean_std([g[-1] for g in gap])} | {mean_std([np.nanmean(g) for g in gap])} "
                f"| {np.mean([r['wall'] for r in found]):.0f} s |"
            )
            n = min(len(r["eval/q_estimate"]) for r in found)
            steps = found[0]["eval/q_estimate"][:n, 0]
            for tag, style in (("eval/q_estimate", "-"), ("eval/discounted_return", "--")):
                values = np.stack([r[tag][:n, 1] for r in found])
                label = (
                    f"{exp}: {'max_a Q(s, a), estimated' if tag == 'eval/q_estimate' else 'discounted return, actual'}"
                )
                ax.plot(steps, values.mean(axis=0), style, color=color, label=label)
                ax.fill_between(steps, values.min(axis=0), values.max(axis=0), color=color, alpha=0.12)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("value of the states the evaluation visited")
        ax.set_title(f"{env_id}: estimated and actual values, {len(cli.seeds)} seeds (mean, min-max band)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(cli.out, f"{env_id}_overestimation.png"), dpi=100)
        plt.close(fig)
    lines += ["", f"Per seed ({cli.seeds[0]}–{cli.seeds[-1]}, in order):", *per_seed]
    with open(os.path.join(cli.out, "double_dqn.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
