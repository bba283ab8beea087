"""Where the time of a whole CartPole-v1 run goes, in this project's dqn.py and in CleanRL 1.2.0's, side by side.

    python benchmark/profile_compare.py                  # 60k steps each (learning from 10k), one thread
    python benchmark/profile_compare.py --steps 100000

Runs each program once under cProfile, one after the other, with OMP_NUM_THREADS=1 (CleanRL from the
environment benchmark/compare.py installs), and prints for both the same parts of a run (the environment
step; acting and the gradient steps together, as CleanRL's loop is module-level code whose forward passes
cannot be told apart; storing; sampling; logging), each as the cumulative time of the calls that make it and
as µs per environment step, and what remains (start-up, the loop itself, CleanRL's target update). cProfile adds a cost to every Python call, so the parts are inflated
against an unprofiled run (the more Python calls a part makes, the more): compare the two programs part by
part, not with benchmark/compare.py's wall times. Then each program's 20 functions of most own time.
Output: benchmark/results/profile_compare.txt. Run on an otherwise idle machine.
"""

import argparse
import os
import pstats
import subprocess
import sys
import tempfile

from compare import command  # benchmark/compare.py: the same command lines it times
from machine import machine

HERE = os.path.dirname(os.path.abspath(__file__))

# part: (function names of ours, of CleanRL's), as pstats names them: (file suffix, function name)
PARTS = {
    "environment step (SyncVectorEnv.step)": ([("sync_vector_env.py", "step")], [("vector_env.py", "step")]),
    # CleanRL's loop is module-level code: its acting and learning forward passes are the same kind of call
    "acting and gradient steps (forwards, loss, backward, Adam)": (
        [("dqn.py", "select_actions"), ("dqn.py", "td_update")],
        [
            ("module.py", "_wrapped_call_impl"),
            ("discrete.py", "sample"),
            ("_tensor.py", "backward"),
            ("optimizer.py", "wrapper"),
            ("functional.py", "mse_loss"),
            ("_compile.py", "_fn"),
        ],
    ),
    "storing a transition": ([("dqn.py", "add")], [("buffers.py", "add")]),
    "sampling a minibatch": ([("dqn.py", "sample")], [("buffers.py", "sample")]),
    "target update (CleanRL's: inline, in the rest)": ([("dqn.py", "update_target")], []),
    "TensorBoard and console": (
        [("dqn.py", "step"), ("dqn.py", "episodes"), ("dqn.py", "evaluate")],
        [("writer.py", "add_scalar"), ("{built-in method builtins.print}", "")],
    ),
}


def cumulative(stats: pstats.Stats, names) -> float:
    total = 0.0
    for (filename, _, function), (_, _, _, cumtime, _) in stats.stats.items():
        for suffix, name in names:
            if (function == suffix and not name) or (filename.endswith(suffix) and function == name):
                total += cumtime
    return total


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60000)
    cli = parser.parse_args()
    lines = [
        f"# python benchmark/profile_compare.py {' '.join(sys.argv[1:])}",
        f"machine: {machine()}",
        f"CartPole-v1, dqn.py defaults but --total-timesteps {cli.steps}, OMP_NUM_THREADS=1, under cProfile",
        "",
    ]
    profiles = {}
    with tempfile.TemporaryDirectory() as tmp:
        for program in ("ours", "cleanrl"):
            cmd = command(program, "dqn", ["--total-timesteps", str(cli.steps)])
            out = os.path.join(tmp, f"{program}.prof")
            run = cmd[1:] if program == "ours" else ["-m", "cleanrl.dqn", *cmd[3:]]  # cProfile takes -m, not -c
            cmd = [cmd[0], "-m", "cProfile", "-o", out, *run]
            subprocess.run(
                cmd,
                cwd=tmp,
                env=dict(os.environ, OMP_NUM_THREADS="1"),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                check=True,
            )
            profiles[program] = pstats.Stats(out)
        lines.append(f"{'part':<60} | {'ours: s, µs a step':>20} | {'CleanRL: s, µs a step':>22}")
        totals = {p: s.total_tt for p, s in profiles.items()}
        parts = {p: {} for p in profiles}
        for part, names in PARTS.items():
            for (program, stats), these in zip(profiles.items(), names):
                parts[program][part] = cumulative(stats, these)
            o, c = parts["ours"][part], parts["cleanrl"][part]
            lines.append(f"{part:<60} | {o:8.2f} {1e6 * o / cli.steps:11.1f} | {c:9.2f} {1e6 * c / cli.steps:12.1f}")
        rest = {p: totals[p] - sum(parts[p].values()) for p in profiles}
        lines.append(
            f"{'the rest (start-up, the loop itself, ...)':<60} | {rest['ours']:8.2f} "
            f"{1e6 * rest['ours'] / cli.steps:11.1f} | {rest['cleanrl']:9.2f} "
            f"{1e6 * rest['cleanrl'] / cli.steps:12.1f}"
        )
        lines.append(
            f"{'whole run (profiled)':<60} | {totals['ours']:8.2f} {1e6 * totals['ours'] / cli.steps:11.1f} "
            f"| {totals['cleanrl']:9.2f} {1e6 * totals['cleanrl'] / cli.steps:12.1f}"
        )
        for program, stats in profiles.items():
            lines += ["", f"{program}: the 20 functions of most own time (tottime s, calls, function)"]
            top = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:20]
            for (filename, line, function), (_, calls, tottime, _, _) in top:
                lines.append(f"  {tottime:7.2f} {calls:>9,} {os.path.basename(filename)}:{line}({function})")
    with open(os.path.join(HERE, "results", "profile_compare.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
