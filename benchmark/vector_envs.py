"""Does gymnasium's AsyncVectorEnv (one subprocess per env) pay against SyncVectorEnv for dqn.py?

    python benchmark/vector_envs.py
    python benchmark/vector_envs.py --envs Acrobot-v1 --num-envs 2 8 --steps 5000

Steps each vector env the way dqn.py does (the same wrappers, NEXT_STEP autoreset, actions from
numpy) with random actions, and prints environment steps per second (vector steps x num_envs) for
both, side by side. Only the environments are timed: no network, no learning. Run it on an
otherwise idle machine.
"""

import argparse
import os
import sys
import time

import gymnasium as gym
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dqn


def env_steps_per_second(vector_class, env_id: str, num_envs: int, steps: int) -> float:
    thunks = [dqn.make_env(env_id, i, False, "vector-bench") for i in range(num_envs)]
    envs = vector_class(thunks)
    rng = np.random.default_rng(0)
    envs.reset(seed=0)
    n = envs.single_action_space.n
    for _ in range(steps // 10):  # warm-up: worker start, first resets
        envs.step(rng.integers(n, size=num_envs))
    start = time.perf_counter()
    for _ in range(steps):
        envs.step(rng.integers(n, size=num_envs))
    elapsed = time.perf_counter() - start
    envs.close()
    return steps * num_envs / elapsed


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "Acrobot-v1", "MountainCar-v0"])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--steps", type=int, default=3000, help="vector steps per measurement")
    opts = parser.parse_args()
    print(f"{'env':<16} {'num_envs':>8} {'SyncVectorEnv':>14} {'AsyncVectorEnv':>15}   (environment steps/s)")
    for env_id in opts.envs:
        for num_envs in opts.num_envs:
            sync = env_steps_per_second(gym.vector.SyncVectorEnv, env_id, num_envs, opts.steps)
            async_ = env_steps_per_second(gym.vector.AsyncVectorEnv, env_id, num_envs, opts.steps)
            print(
                f"{env_id:<16} {num_envs:>8} {sync:>14,.0f} {async_:>15,.0f}   async/sync {async_ / sync:.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
