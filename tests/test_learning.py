"""An agent actually learns: CartPole-v1 in 50k steps, on 3 seeds, with each classic-control script."""
import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import ROOT, run_dirs, scalars

# Short-run settings: a faster learning rate and schedule than the 500k-step defaults, the memory
# holding the whole run. Found by trying a few on CPU; each seed takes ~30 s on one core.
FAST = ["--total-timesteps", "50000", "--learning-starts", "1000", "--train-frequency", "2", "--learning-rate", "1e-3",
        "--batch-size", "64", "--exploration-fraction", "0.1", "--end-e", "0.01", "--buffer-size", "50000"]


@pytest.mark.parametrize("script", ["dqn.py", "dqn_polyak.py"])
def test_cartpole_is_learned_on_three_seeds(script, tmp_path):
    # the target network at the pace of these short runs: copied every 200 steps, or averaged with τ = 0.02
    flags = FAST + (["--target-network-frequency", "200"] if script == "dqn.py" else ["--tau", "0.02"])
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = []
    for seed in (1, 2, 3):  # all three at once: the machine's cores run them side by side
        os.makedirs(tmp_path / str(seed))
        procs.append(subprocess.Popen([sys.executable, os.path.join(ROOT, script), "--seed", str(seed), "--no-cuda",
                                       *flags], cwd=tmp_path / str(seed), env=env, stdout=subprocess.DEVNULL))
    assert [p.wait(timeout=900) for p in procs] == [0, 0, 0]
    last20 = []
    for seed in (1, 2, 3):
        (run_dir,) = run_dirs(tmp_path / str(seed))
        returns = [v for _, v in scalars(run_dir)["charts/episodic_return"]]
        last20.append(np.mean(returns[-20:]))
    # a random policy averages ~22 on CartPole-v1; 500 is the cap
    assert min(last20) >= 250 and np.mean(last20) >= 300, f"mean return of the last 20 episodes per seed: {last20}"
