"""An agent actually learns: CartPole-v1 in 50k steps, on 3 seeds, with each classic-control script.

The same seed gives different float results on different CPUs (Intel and AMD run different kernels), so the
run a seed makes is a different one on another machine: the test judges what every run shows with room to
spare, not one CPU's random stream. Each run's final network is evaluated greedily (--save-model, 10 episodes
at ε = 0.01) and the criteria sit far below what these runs reach: over 16 runs of this configuration
(seeds 1-8, both scripts, an Intel Xeon), the evaluation means were 500 on 10, the others 213-486, and a
random policy scores ~22. A DQN run on CartPole may still collapse late, so one seed may be weak as long as it
learned something (twice a random policy's score); the mean over the three must reach 200.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import ROOT, run_dirs, scalars

pytestmark = pytest.mark.slow  # the fast tier (pytest -m 'not slow') leaves these out

# Short-run settings: a faster learning rate and schedule than the 500k-step defaults, the memory holding the
# whole run; each seed takes ~30 s on one core.
FAST = [
    "--total-timesteps",
    "50000",
    "--learning-starts",
    "1000",
    "--train-frequency",
    "2",
    "--learning-rate",
    "1e-3",
    "--batch-size",
    "64",
    "--exploration-fraction",
    "0.1",
    "--end-e",
    "0.01",
    "--buffer-size",
    "50000",
    "--save-model",
    "--eval-episodes",
    "10",
    "--checkpoint-frequency",
    "0",
]


@pytest.mark.parametrize("script", ["dqn.py", "dqn_polyak.py"])
def test_cartpole_is_learned_on_three_seeds(script, tmp_path):
    # the target network at the pace of these short runs: copied every 200 steps, or averaged with τ = 0.02
    flags = FAST + (["--target-network-frequency", "200"] if script == "dqn.py" else ["--tau", "0.02"])
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = []
    for seed in (1, 2, 3):  # all three at once: the machine's cores run them side by side
        os.makedirs(tmp_path / str(seed))
        procs.append(
            subprocess.Popen(
                [sys.executable, os.path.join(ROOT, script), "--seed", str(seed), "--no-cuda", *flags],
                cwd=tmp_path / str(seed),
                env=env,
                stdout=subprocess.DEVNULL,
            )
        )
    assert [p.wait(timeout=900) for p in procs] == [0, 0, 0]
    evaluation = []
    for seed in (1, 2, 3):
        (run_dir,) = run_dirs(tmp_path / str(seed))
        returns = [v for _, v in scalars(run_dir)["eval/episodic_return"]]
        assert len(returns) == 10
        evaluation.append(np.mean(returns))
    assert np.mean(evaluation) >= 200 and min(evaluation) >= 50, f"greedy evaluation per seed: {evaluation}"
