"""What the tests share: running a script as a user does, reading its TensorBoard and W&B logs back."""

import glob
import os
import struct
import subprocess
import sys

import gymnasium as gym
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmark"))
from tb import scalars  # noqa: E402, F401 (benchmark/tb.py, the TensorBoard reader the tools use; tests import it from here)


def run_script(script: str, *flags: str, cwd, timeout: float = 600, check: bool = True):
    """`python SCRIPT FLAGS...` in `cwd` on the CPU with one thread; returns the CompletedProcess."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, script), "--no-cuda", *flags],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if check:
        assert proc.returncode == 0, f"{script} {' '.join(flags)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


def run_dirs(cwd) -> list[str]:
    return sorted(glob.glob(os.path.join(str(cwd), "runs", "*")), key=os.path.getmtime)


def wandb_records(path: str) -> list:
    """The records of a W&B run file (run-ID.wandb, a LevelDB-style log of protobuf records), in order."""
    from wandb.proto.wandb_internal_pb2 import Record

    data = open(path, "rb").read()
    assert data[:4] == b":W&B", f"{path} is not a W&B run file"
    records = []
    pos = 7  # after the file's header; then blocks of 32 KiB, each record's pieces with a 7-byte header
    chunk = b""
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        if left < 7 or kind == 0:  # the rest of the block is padding
            pos += left
            continue
        chunk += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # a whole record, or its last piece
            records.append(Record.FromString(chunk))
            chunk = b""
    return records


class CountingEnv(gym.Env):
    """A deterministic env whose observation says where it is: (env uid, episode, step in episode).

    Episode k of the env seeded with s lasts LENGTHS[(k + s) % 5] steps; registered with
    max_episode_steps=5, so the 6- and 7-step episodes are truncated at step 5 by the TimeLimit while
    the others terminate. The reward of the step that reaches t is t + 10 * episode.
    """

    LENGTHS = (2, 6, 3, 7, 4)
    MAX_STEPS = 5
    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:  # the vector env seeds sub-env i with seed + i: that is its uid
            self.uid, self.episode = seed, -1
        self.episode += 1
        self.t = 0
        self.length = self.LENGTHS[(self.episode + self.uid) % 5]
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), float(self.t + 10 * self.episode), self.t >= self.length, False, {}

    def _obs(self):
        return np.array([self.uid, self.episode, self.t], dtype=np.float32)

    @classmethod
    def expected_transitions(cls, seed: int, num_envs: int, iterations: int):
        """The real transitions, in the order the vector env makes them: (obs, reward, next_obs, done)."""
        state = [dict(uid=seed + i, episode=0, t=0, pending_reset=False) for i in range(num_envs)]
        out = []
        for _ in range(iterations):
            for s in state:
                if s["pending_reset"]:  # this step is the sub-env's reset: no transition
                    s.update(episode=s["episode"] + 1, t=0, pending_reset=False)
                    continue
                length = cls.LENGTHS[(s["episode"] + s["uid"]) % 5]
                obs = (s["uid"], s["episode"], s["t"])
                s["t"] += 1
                terminated = s["t"] >= length
                out.append((obs, s["t"] + 10 * s["episode"], (s["uid"], s["episode"], s["t"]), float(terminated)))
                if terminated or s["t"] >= cls.MAX_STEPS:
                    s["pending_reset"] = True
        return out


gym.register("CountingEnv-v0", entry_point=CountingEnv, max_episode_steps=CountingEnv.MAX_STEPS)


class FixedEpisodeEnv(gym.Env):
    """Every episode the same: 9 steps, observation (t / 9, 1 - t / 9), reward 1 for action 1, else 0.

    With one env, a reset step follows each episode, so step 10·k ends on a fresh episode's first
    observation, exactly what a resumed run starts from: such a checkpoint loses nothing of the env.
    """

    LENGTH = 9
    observation_space = gym.spaces.Box(0, 1, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), float(action), self.t >= self.LENGTH, False, {}

    def _obs(self):
        return np.array([self.t / self.LENGTH, 1 - self.t / self.LENGTH], dtype=np.float32)


gym.register("FixedEpisodeEnv-v0", entry_point=FixedEpisodeEnv)
