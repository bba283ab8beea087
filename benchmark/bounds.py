"""What bounds the speed ratio with CleanRL 1.2.0: each program's time split into acting and learning, side by side.

    python benchmark/bounds.py               # CartPole-v1 100k steps and Breakout 7k steps, 2 rounds (~12 min)
    python benchmark/bounds.py --rounds 3

1. Whole runs, alternating (ours, CleanRL, ours, CleanRL, ...), each program once as it is and once with
   learning switched off (--learning-starts = --total-timesteps, nothing else changed), same flags and threads
   as benchmark/compare.py's speed runs. From the wall-clock times of each run's own episode points past
   learning_starts + 1000: µs per environment step without learning (acting, the environment, storing,
   logging), and what learning adds, per gradient step ((with - without) x train_frequency: the sampling,
   the forward passes, backward, Adam, the target copies). For Breakout, ours with --bf16 too.
2. Our gradient step alone (td_update on a fixed minibatch, in this process): its wall time in a tight loop,
   and under torch.profiler how much of it is arithmetic (the matmul and convolution kernels, forward and
   backward) against everything else (the other ops, autograd, the optimizer's Python, dispatch).
Output: benchmark/results/bounds.txt. Run on an otherwise idle machine.
"""

import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch
from compare import WORK, cleanrl_python, learning_sps, output, timed_run  # benchmark/compare.py: the runs it times

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # the scripts, for part 2
ARITHMETIC = {"aten::addmm", "aten::mm", "aten::mkldnn_convolution", "aten::convolution_backward"}


def whole_runs(cli, out):
    cases = [
        ("CartPole-v1", "dqn", ["--total-timesteps", "100000"], 100000, 1, 10000, 10),
        (
            "BreakoutNoFrameskip-v4",
            "dqn_atari",
            ["--env-id", "BreakoutNoFrameskip-v4", "--total-timesteps", "7000", "--buffer-size", "100000"],
            7000,
            None,
            1000,
            4,
        ),
    ]
    for env_id, script, flags, total, threads, learning_starts, train_frequency in cases:
        programs = [("this project", "ours", []), ("CleanRL 1.2.0", "cleanrl", [])]
        programs += [("this project --bf16", "ours", ["--bf16"])] if script == "dqn_atari" else []
        times = {}  # (name, learning) -> µs per environment step past learning_starts + 1000, one per round
        for _ in range(cli.rounds):
            for name, program, extra in programs:
                for learning in (True, False) if not extra else (True,):
                    starts = learning_starts if learning else total
                    _, run_dir = timed_run(
                        program,
                        script,
                        [*flags, *extra, "--learning-starts", str(starts)],
                        os.path.join(WORK, "bounds", program),
                        threads,
                    )
                    # from the episode points: CleanRL logs charts/SPS only while it learns
                    sps = learning_sps(run_dir, learning_starts, "charts/episodic_return")
                    times.setdefault((name, learning), []).append(1e6 / sps)
        out(
            f"\n{script}.py on {env_id}: {' '.join(flags)}, learning from {learning_starts:,} (or never), one "
            f"gradient step every {train_frequency} steps; OMP_NUM_THREADS={threads or 'unset (torch default)'}; "
            f"median of {cli.rounds} rounds, µs per environment step past step {learning_starts + 1000:,}"
        )
        out("program | without learning | with learning | learning adds, per gradient step | rounds (with)")
        median = {key: statistics.median(values) for key, values in times.items()}
        for name, _, extra in programs:
            rounds = ", ".join(f"{t:,.1f}" for t in times[(name, True)])
            if extra:
                out(f"{name} | | {median[(name, True)]:,.1f} | | {rounds}")
            else:
                without, with_ = median[(name, False)], median[(name, True)]
                out(f"{name} | {without:,.1f} | {with_:,.1f} | {(with_ - without) * train_frequency:,.1f} | {rounds}")
        ours, ours_acting = median[("this project", True)], median[("this project", False)]
        theirs = median[("CleanRL 1.2.0", True)]
        out(
            f"ratio with learning: {theirs / ours:.2f}×. For 2×, ours would need {theirs / 2:,.1f} µs a step; "
            f"for 2.5×, {theirs / 2.5:,.1f}; ours spends {ours_acting:,.1f} without learning and "
            f"{ours - ours_acting:,.1f} on learning"
        )


def gradient_step(out):
    import dqn
    import dqn_atari
    from torch.profiler import ProfilerActivity, profile

    rng = np.random.default_rng(0)
    cases = []
    obs = torch.as_tensor(rng.standard_normal((2, 128, 4)), dtype=torch.float32)
    cases.append(
        (
            "dqn.py, CartPole-v1 shapes (4 -> 120 -> 84 -> 2, batch 128), 1 thread",
            1,
            lambda: dqn.QNetwork(4, 2, (120, 84)),
            (obs[0], torch.from_numpy(rng.integers(2, size=128)), torch.ones(128), obs[1], torch.zeros(128)),
            2.5e-4,
            [],
        )
    )
    frames = torch.from_numpy(rng.integers(0, 256, size=(2, 32, 4, 84, 84), dtype=np.uint8))
    atari_batch = (frames[0], torch.from_numpy(rng.integers(4, size=32)), torch.ones(32), frames[1], torch.zeros(32))
    for bf16 in (False, True):
        cases.append(
            (
                f"dqn_atari.py, the Nature CNN (batch 32), {'--bf16' if bf16 else 'fp32'}, "
                f"{torch.get_num_threads()} threads",
                0,
                lambda: dqn_atari.QNetwork(4).to(memory_format=torch.channels_last),
                atari_batch,
                1e-4,
                [bf16],
            )
        )
    out(
        "\nour gradient step alone (td_update on a fixed minibatch): median wall time of a call, and under "
        "torch.profiler the matmul and convolution kernels' share"
    )
    out("case | µs a call | arithmetic (matmul, convolution) | the rest")
    for name, threads, make, batch, lr, extra in cases:
        previous = torch.get_num_threads()
        if threads:
            torch.set_num_threads(threads)
        q_network, target_network = make(), make()
        target_network.load_state_dict(q_network.state_dict())
        optimizer = torch.optim.Adam(q_network.parameters(), lr=lr, fused=True)
        script = dqn if not extra else dqn_atari

        def step():
            script.td_update(q_network, target_network, optimizer, batch, 0.99, False, *extra)

        n = 2000 if not extra else 100
        for _ in range(n // 10):
            step()
        calls = []
        for _ in range(n):
            start = time.perf_counter()
            step()
            calls.append(time.perf_counter() - start)
        with profile(activities=[ProfilerActivity.CPU]) as p:
            for _ in range(n // 4):
                step()
        events = p.key_averages()
        kernels = sum(e.self_cpu_time_total for e in events if e.key in ARITHMETIC) / (n // 4)
        total = statistics.median(calls) * 1e6
        out(f"{name} | {total:,.0f} | {kernels:,.0f} ({100 * kernels / total:.0f}%) | {total - kernels:,.0f}")
        torch.set_num_threads(previous)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", default=os.path.join(HERE, "results", "bounds.txt"))
    cli = parser.parse_args()
    cleanrl_python()
    with output(cli.out) as out:
        gradient_step(out)
        whole_runs(cli, out)


if __name__ == "__main__":
    main()
