"""What one evaluation (--eval-frequency, or --save-model's) costs on this machine's CPU, per step and per episode.

    python benchmark/eval_cost.py                          # dqn_atari.py on Breakout and dqn.py on CartPole-v1
    python benchmark/eval_cost.py --episodes 3 --threads 1

Each script's `evaluate` plays --episodes episodes with an untrained network (ε = end_e), as a run's
evaluation does: an Atari episode is a whole game. A trained agent plays longer episodes at about the same
cost per step, so the time per step is the figure to scale by. Run on an otherwise idle machine.
"""

import argparse
import os
import sys
import time

import torch
from machine import machine  # benchmark/machine.py, beside this script

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dqn
import dqn_atari

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--episodes", type=int, default=10)
parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
cli = parser.parse_args()
if cli.threads:
    torch.set_num_threads(cli.threads)
print(f"machine: {machine()}; torch threads: {torch.get_num_threads()}")
for mod, network in (
    (dqn_atari, lambda: dqn_atari.QNetwork(4).to(memory_format=torch.channels_last)),
    (dqn, lambda: dqn.QNetwork(4, 2, (120, 84))),
):
    args = mod.parse_args(["--eval-episodes", str(cli.episodes)])
    start = time.perf_counter()
    returns, means = mod.evaluate(network(), args, "eval-cost")
    seconds = time.perf_counter() - start
    steps = round(means["episodic_length"] * len(returns) / (4 if mod is dqn_atari else 1))  # Atari: 4 frames a step
    print(
        f"{mod.SCRIPT} on {args.env_id}: {cli.episodes} episodes, {steps:,} steps in {seconds:.1f} s: "
        f"{1000 * seconds / steps:.2f} ms a step, {seconds / cli.episodes:.1f} s an episode"
    )
