"""Speed and memory of dqn_atari.py on Breakout, on this machine's CPU.

    python benchmark/speed_atari.py                       # fp32 and --bf16, torch's default threads and one
    python benchmark/speed_atari.py --config=--bf16 --steps 20000 --learning-starts 5000
    python benchmark/speed_atari.py --memory-only         # peak RSS with a full 1M replay memory

Each config is an ordinary `python dqn_atari.py` run with learning starting early, so that both phases
are timed: SPS before learning starts (acting and storing only) and once it has (one gradient step per
4 env steps), from the wall-clock times of its TensorBoard SPS points, and its peak RSS. Then a separate
process fills a default-size (1M) replay memory completely and reports its peak RSS with the networks
and optimizer: what a default 10M-step run holds at most. Run on an otherwise idle machine.
"""

import argparse
import glob
import os
import shlex
import subprocess
import sys
import time

from machine import machine  # benchmark/machine.py, beside this script
from tb import events  # benchmark/tb.py: the TensorBoard reader

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


FILL = """
import resource, sys, time
import numpy as np, torch
sys.path.insert(0, {root!r})
import dqn_atari
q, t = dqn_atari.QNetwork(4), dqn_atari.QNetwork(4)
opt = torch.optim.Adam(q.parameters(), lr=1e-4, fused=True)
buffer = dqn_atari.ReplayBuffer(1_000_000, 1, torch.device("cpu"))
rng = np.random.default_rng(0)
frame = rng.integers(0, 255, (1, 4, 84, 84), dtype=np.uint8)
start = time.time()
for i in range(1_000_000):
    buffer.add(np.zeros(1), np.zeros(1), frame, np.zeros(1, bool), np.array([i % 1000 == 0]))
dqn_atari.td_update(q, t, opt, buffer.sample(32, rng), 0.99, False, False)
print(f"{{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6:.2f}} {{buffer.frames.nbytes / 1e9:.2f}} {{time.time() - start:.0f}}")
"""


def phase_sps(run_dir: str, learning_starts: int):
    points = [(e.step, e.wall_time) for e in events(run_dir)["charts/SPS"]]

    def sps(lo, hi):
        inside = [(s, w) for s, w in points if lo <= s <= hi]
        (s0, w0), (s1, w1) = inside[0], inside[-1]
        return (s1 - s0) / (w1 - w0)

    return sps(500, learning_starts), sps(learning_starts + 500, points[-1][0])


def run_config(flags: list[str], opts, work: str):
    cmd = [
        sys.executable,
        os.path.join(ROOT, "dqn_atari.py"),
        "--no-cuda",
        "--total-timesteps",
        str(opts.steps),
        "--learning-starts",
        str(opts.learning_starts),
        "--buffer-size",
        str(opts.buffer_size),
        *flags,
    ]
    os.makedirs(work, exist_ok=True)
    proc = subprocess.Popen(cmd, cwd=work, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    assert status == 0, f"{' '.join(cmd)} failed"
    run_dir = max(glob.glob(os.path.join(work, "runs", "*")), key=os.path.getmtime)  # the newest: this run
    before, after = phase_sps(run_dir, opts.learning_starts)
    return before, after, usage.ru_maxrss / 1e6


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--config",
        action="append",
        help="extra flags of one configuration, as --config='--bf16' "
        "(repeatable; default: fp32 and --bf16, with torch's default threads and with one)",
    )
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--learning-starts", type=int, default=3000)
    parser.add_argument("--buffer-size", type=int, default=100000)
    parser.add_argument("--memory-only", action="store_true")
    opts = parser.parse_args()
    opts.configs = opts.config or ["", "--bf16", "--torch-threads 1", "--bf16 --torch-threads 1"]
    import torch

    print(f"torch {torch.__version__}, {machine()}", flush=True)
    if not opts.memory_only:
        for i, config in enumerate(opts.configs):
            before, after, rss = run_config(
                shlex.split(config), opts, os.path.join(ROOT, "benchmark", "results", "work", "speed_atari", str(i))
            )
            print(
                f"dqn_atari.py {config or '(defaults)':<26} SPS before learning {before:6.0f} | "
                f"once learning {after:6.1f} | peak RSS {rss:.2f} GB (buffer {opts.buffer_size:,})",
                flush=True,
            )
    start = time.time()
    out = subprocess.run([sys.executable, "-c", FILL.format(root=ROOT)], capture_output=True, text=True, check=True)
    rss, frames, _ = out.stdout.split()
    print(
        f"full default replay memory (1,000,000 transitions): frames {frames} GB, process peak RSS {rss} GB "
        f"(filled in {time.time() - start:.0f} s)"
    )


if __name__ == "__main__":
    main()
