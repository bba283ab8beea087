# DQN on Atari (ale-py), one file: the Nature CNN on 84x84x4 grayscale stacks, Mnih et al. 2015's preprocessing.
# Experience replay, a TD target from a separate target network, ε-greedy; the target network is a hard copy of
# the online one every `target_network_frequency` steps. The replay memory stores each frame once (≈7 KB a
# transition, 7 GB for 1M) and rebuilds the 4-frame stacks when it samples.
# Run `python dqn_atari.py --help` for the flags; README.md explains the algorithm and the logs.
import errno
import itertools
import os
import random
import shutil
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass

if __name__ == "__main__":  # Ctrl-C in the seconds the imports below take: end quietly, not with a traceback
    signal.signal(signal.SIGINT, signal.SIG_DFL)

import ale_py
import cv2
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

SCRIPT = os.path.basename(__file__)
NETWORK = "nature_cnn"  # saved with each model, so a model of another script's network is refused
STACK = 4  # frames in an observation
gym.register_envs(ale_py)


@dataclass
class Args:
    exp_name: str = SCRIPT[: -len(".py")]  # the name of this experiment (part of the run directory's name)
    seed: int = 1  # seed of the experiment (python, numpy, torch and the environments)
    torch_deterministic: bool = True  # if toggled, sets `torch.backends.cudnn.deterministic=True`
    cuda: bool = True  # if toggled, cuda is used when available
    torch_threads: int = 0  # CPU threads for torch (0: torch's default, one per core, fastest for this network)
    bf16: bool = False  # if toggled, gradient steps run in bf16 autocast: pays on AMD EPYC, barely on Intel AMX (README's Speed)
    capture_video: bool = False  # if toggled, records videos of the first environment's episodes to `videos/{run}/`
    save_model: bool = False  # if toggled, saves the model to `runs/{run}/{exp_name}.pt` and then evaluates it
    eval_episodes: int = 10  # the number of episodes of an evaluation (of the saved model, or periodic)
    eval_frequency: int = 0  # the environment steps between evaluations during training (0: none); 2 ms a step on 2 vCPUs
    eval_epsilon: float | None = None  # the epsilon of evaluations (None: end_e)
    eval_only: bool = False  # if toggled, trains nothing: evaluates the model at `--model-path`
    model_path: str = ""  # a model saved by `--save-model` (or a checkpoint), for `--eval-only`
    checkpoint_frequency: int = 250000  # steps between checkpoints to `runs/{run}/checkpoint.pt`, and at the end (0: none)
    checkpoint_buffer: bool = False  # if toggled, checkpoints hold the replay memory too (7 GB at 1M transitions)
    skip_failed_checkpoints: bool = False  # if toggled, a checkpoint that cannot be written (a full disk) is skipped
    resume: str = ""  # a checkpoint, or its run directory, to continue (same run directory, schedule and logs)

    # Algorithm specific arguments
    env_id: str = "BreakoutNoFrameskip-v4"  # the id of the environment (NoFrameskip-v4 or ALE/...-v5)
    total_timesteps: int = 10000000  # total environment steps of the experiment (summed over all environments)
    learning_rate: float = 1e-4  # the learning rate of the optimizer (Adam)
    num_envs: int = 1  # the number of parallel environments
    buffer_size: int = 1000000  # the replay memory size, in transitions
    gamma: float = 0.99  # the discount factor gamma
    tau: float = 1.0  # the target network update rate: θ⁻ ← τθ + (1−τ)θ⁻ (1 is a hard copy)
    target_network_frequency: int = 1000  # the environment steps between target network updates
    batch_size: int = 32  # the minibatch size of each gradient step, sampled uniformly from the replay memory
    start_e: float = 1.0  # the starting epsilon for exploration
    end_e: float = 0.01  # the final epsilon for exploration
    exploration_fraction: float = 0.10  # the fraction of `total_timesteps` over which epsilon falls to end_e
    double_dqn: bool = False  # if toggled, Double DQN: the online network picks the next action, θ⁻ values it
    learning_starts: int = 80000  # the environment step at which learning starts
    train_frequency: int = 4  # the environment steps between gradient steps


# ---------------------------------------------------------------- the network
class QNetwork(nn.Module):
    """The Nature DQN: three convolutions and a 512-unit layer over a stack of 84x84 frames."""

    def __init__(self, n_actions: int):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Conv2d(STACK, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(),
            nn.Linear(3136, 512), nn.ReLU(),
            nn.Linear(512, n_actions),
        )

    def forward(self, x):
        # uint8 frames in, scaled here so the replay memory keeps them as bytes; channels-last is the layout
        # oneDNN's and cuDNN's fastest convolutions use (the network is made channels-last too): reordered as bytes
        return self.layers(x.contiguous(memory_format=torch.channels_last) / 255.0)

    def greedy_actions(self, obs: np.ndarray) -> np.ndarray:
        """argmax_a Q(obs, a) for the acting step, as numpy actions for the environments."""
        with torch.no_grad():
            return self(torch.from_numpy(obs).to(self.layers[0].weight.device)).argmax(dim=1).cpu().numpy()


# ---------------------------------------------------------------- the replay memory
class ReplayBuffer:
    """Each frame stored once, each environment's stream in its own column of a ring; stacks rebuilt on sampling.

    Every step, each environment writes one entry: the newest frame of the observation it returned, that
    observation's step in its episode (0 for a reset observation), and the action, reward and done of the
    transition that led to it (none for a reset). The stack of entry j is the frames of j-3..j, with those
    before the episode's start replaced by its first frame: exactly FrameStackObservation's padding.
    A transition is the pair of entries (j-1, j) of one column where j is not a reset. Reset entries take a
    slot too, so the memory holds slightly fewer than `size` transitions (one fewer per episode).
    """

    ARRAYS = ("frames", "t", "actions", "rewards", "dones")

    def __init__(self, size: int, num_envs: int, device: torch.device):
        self.capacity, self.num_envs, self.pos, self.count, self.device = max(size // num_envs, STACK + 1), num_envs, 0, 0, device
        self.frames = np.zeros((self.capacity, num_envs, 84, 84), dtype=np.uint8)
        self.t = np.zeros((self.capacity, num_envs), dtype=np.int32)
        self.actions = np.zeros((self.capacity, num_envs), dtype=np.uint8)  # ALE has at most 18 actions
        self.rewards = np.zeros((self.capacity, num_envs), dtype=np.float32)
        self.dones = np.zeros((self.capacity, num_envs), dtype=np.bool_)

    @staticmethod
    def bytes_per_entry() -> int:
        return 84 * 84 + 4 + 1 + 4 + 1  # frame, step in episode, action, reward, done

    def add(self, actions, rewards, next_obs, dones, autoreset):
        """One vector step; `autoreset[i]`: env i returned a reset observation, the first entry of a new stack."""
        p = self.pos
        self.frames[p] = next_obs[:, -1]
        self.t[p] = np.where(autoreset, 0, self.t[p - 1] + 1) if self.count else 0
        self.actions[p], self.rewards[p], self.dones[p] = actions, rewards, dones & ~autoreset
        self.pos = (p + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator):
        oldest = (self.pos - self.count) % self.capacity
        rows, envs = np.empty(0, np.int64), np.empty(0, np.int64)
        while len(rows) < batch_size:  # rejection: an entry is a transition if it is no reset and its stacks are kept
            age = rng.integers(0, self.count, size=2 * batch_size)
            env = rng.integers(0, self.num_envs, size=2 * batch_size)
            row = (oldest + age) % self.capacity
            t = self.t[row, env]
            ok = (t >= 1) & (age >= np.minimum(t, STACK))
            rows, envs = np.concatenate([rows, row[ok]]), np.concatenate([envs, env[ok]])
        rows, envs = rows[:batch_size, None], envs[:batch_size, None]
        t = self.t[rows, envs]
        back = np.arange(STACK - 1, -1, -1)  # 3, 2, 1, 0 frames back
        next_obs = self.frames[(rows - np.minimum(back, t)) % self.capacity, envs]
        obs = self.frames[(rows - 1 - np.minimum(back, t - 1)) % self.capacity, envs]
        rows, envs = rows[:, 0], envs[:, 0]
        arrays = (obs, self.actions[rows, envs].astype(np.int64), self.rewards[rows, envs], next_obs,
                  self.dones[rows, envs].astype(np.float32))
        return [torch.from_numpy(a).to(self.device, non_blocking=True) for a in arrays]

    def state_dict(self) -> dict:  # tensors sharing the arrays' memory: torch.save writes them without a copy
        return dict(pos=self.pos, count=self.count, **{k: torch.from_numpy(getattr(self, k)) for k in self.ARRAYS})

    def load_state_dict(self, state: dict):
        self.pos, self.count = state["pos"], state["count"]
        for k in self.ARRAYS:
            np.copyto(getattr(self, k), state[k].numpy())


# ---------------------------------------------------------------- the algorithm's steps
def linear_schedule(start_e: float, end_e: float, duration: float, t: int) -> float:
    return max(start_e + (end_e - start_e) * t / duration, end_e)


def select_actions(q_network, obs, epsilon: float, n_actions: int, rng: np.random.Generator):
    explore = rng.random(len(obs)) < epsilon
    if explore.all():  # while ε is high most steps need no forward pass
        return rng.integers(n_actions, size=len(obs))
    actions = q_network.greedy_actions(obs)
    if explore.any():
        actions[explore] = rng.integers(n_actions, size=explore.sum())
    return actions


def td_update(q_network, target_network, optimizer, batch, gamma: float, double_dqn: bool, bf16: bool):
    obs, actions, rewards, next_obs, dones = batch
    with torch.autocast(obs.device.type, dtype=torch.bfloat16, enabled=bf16):  # bf16 math, fp32 weights and Adam
        with torch.no_grad():  # semi-gradient: the target is a fixed regression label, no gradient flows into θ or θ⁻
            next_q = target_network(next_obs).float()  # Double DQN: θ picks the next action, θ⁻ values it
            next_action = (q_network(next_obs) if double_dqn else next_q).argmax(dim=1, keepdim=True)
            td_target = rewards + gamma * next_q.gather(1, next_action).squeeze(1) * (1 - dones)
        q_values = q_network(obs).float().gather(1, actions.unsqueeze(1)).squeeze(1)
    loss = F.mse_loss(q_values, td_target)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach(), q_values.detach()  # tensors: read (a host sync) only when logged


@torch.no_grad()
def update_target(target_network, q_network, tau: float):
    """θ⁻ ← τθ + (1−τ)θ⁻ in one fused op over parameters and float buffers (τ = 1 copies exactly)."""
    pairs = [*zip(target_network.parameters(), q_network.parameters()), *zip(target_network.buffers(), q_network.buffers())]
    for target, source in pairs:
        if not target.is_floating_point():  # counters (batch norm's) cannot be averaged: the online one's
            target.copy_(source)
    torch._foreach_lerp_(*zip(*[(t, s) for t, s in pairs if t.is_floating_point()]), tau)


def crossings(global_step: int, num_envs: int, period: int) -> int:
    """How many multiples of `period` the last step of all envs passed: keeps every frequency in env steps."""
    return global_step // period - (global_step - num_envs) // period


class EpisodicLife(gym.Wrapper):
    """A lost life ends the training episode (terminated) but not the game: the next reset only steps on."""

    def __init__(self, env):
        super().__init__(env)
        self.lives, self.game_over = 0, True

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.game_over = terminated or truncated
        lives = self.env.unwrapped.ale.lives()
        terminated = terminated or 0 < lives < self.lives
        self.lives = lives
        return obs, reward, terminated, truncated, info

    def reset(self, **kwargs):
        if self.game_over:
            obs, info = self.env.reset(**kwargs)
        else:  # lives remain: carry on from where the life was lost with one no-op step
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:
                obs, info = self.env.reset(**kwargs)
        self.lives = self.env.unwrapped.ale.lives()
        return obs, info


class FireReset(gym.Wrapper):
    """Presses FIRE after each reset, for games that wait for it (Breakout's ball is launched by FIRE)."""

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        obs, _, terminated, truncated, info = self.env.step(1)
        if terminated or truncated:
            obs, info = self.env.reset(**kwargs)
        return obs, info


def make_env(env_id: str, idx: int, capture_video: bool, run_name: str):
    def thunk():
        video = capture_video and idx == 0
        # frameskip=1: AtariPreprocessing skips frames itself (v5 ids skip 4 by default, which would skip twice)
        env = gym.make(env_id, frameskip=1, **({"render_mode": "rgb_array"} if video else {}))
        # statistics of the raw game: the score over all lives, unclipped
        env = gym.wrappers.RecordEpisodeStatistics(VideoRecorder(env, f"videos/{run_name}") if video else env)
        # up to 30 no-ops on reset, 4 frames a step with the max of the last two (sprites flicker), 84x84 gray
        env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84, grayscale_obs=True)
        env = EpisodicLife(env)
        if "FIRE" in env.unwrapped.get_action_meanings():
            env = FireReset(env)
        env = gym.wrappers.TransformReward(env, lambda r: float(np.sign(r)))  # one scale of TD error for all games
        return gym.wrappers.FrameStackObservation(env, STACK)  # uint8 (4, 84, 84), the first frame repeated at reset

    return thunk


def make_envs(args: Args, run_name: str, num_envs: int):
    envs = gym.vector.SyncVectorEnv([make_env(args.env_id, i, args.capture_video, run_name) for i in range(num_envs)])
    mode = envs.metadata.get("autoreset_mode")  # the loop relies on NEXT_STEP: an ended sub-env resets on the next step
    require(mode == gym.vector.AutoresetMode.NEXT_STEP, f"the vector env's autoreset mode is {mode}, expected NEXT_STEP.")
    return envs


@torch.no_grad()
def evaluate(q_network, args: Args, run_name: str) -> tuple[list, dict]:
    """Episodes on an env and a generator of their own (training's stay untouched): the returns, and the eval/ means.
    Their gap is the overestimation: q_estimate = max_a Q(s, a), discounted_return = the G = Σ γ^k r that followed."""
    envs, rng = make_envs(args, f"{run_name}-eval", 1), np.random.default_rng(args.seed + 100)
    obs, epsilon = envs.reset(seed=args.seed + 100)[0], args.end_e if args.eval_epsilon is None else args.eval_epsilon
    returns, lengths, estimates, discounted, episode = [], [], [], [], []  # episode: this episode's rewards
    while len(returns) < args.eval_episodes:
        q = q_network(torch.as_tensor(obs, device=q_network.layers[0].weight.device))[0].cpu().numpy()
        action = rng.integers(len(q), size=1) if rng.random() < epsilon else q.argmax(keepdims=True)
        obs, rewards, terminations, truncations, infos = envs.step(action)
        estimates.append(float(q.max()))
        episode.append(float(rewards[0]))
        if "episode" in infos:  # on Atari at the end of a game (all lives), unclipped
            returns, lengths = returns + infos["episode"]["r"].tolist(), lengths + infos["episode"]["l"].tolist()
        if terminations[0] or truncations[0]:
            discounted += list(itertools.accumulate(episode[::-1], lambda g, r: r + args.gamma * g))[::-1]
            cut = truncations[0] * min(len(episode), round(1 / max(1 - args.gamma, 1e-9)))  # G cut short there
            del estimates[len(estimates) - cut:], discounted[len(discounted) - cut:]
            obs, episode = envs.step(action)[0], []  # NEXT_STEP autoreset: this step only resets
    envs.close()
    print(("\r\033[K" if sys.stdout.isatty() else "") + f"eval on {args.env_id}: mean return {np.mean(returns):.2f} ± "
          f"{np.std(returns):.2f} over {len(returns)} episodes: {[round(r, 2) for r in returns]}", flush=True)
    tags = dict(episodic_return=returns, episodic_length=lengths, q_estimate=estimates, discounted_return=discounted)
    return returns, {tag: float(np.mean(x)) if x else float("nan") for tag, x in tags.items()}


# ---------------------------------------------------------------- main: set up, then the training loop
def main(args: Args):
    act_space, checkpoint, model = check_and_load(args)  # every input, before anything is made
    run_name = checkpoint["run_name"] if checkpoint else new_run(args, create=model is None)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    rng = np.random.default_rng(args.seed)  # exploration and minibatch sampling

    q_network = QNetwork(act_space.n).to(device, memory_format=torch.channels_last)
    if model is not None:
        q_network.load_state_dict(model["q_network"])
        return dict(q_network=q_network, eval_returns=evaluate(q_network, args, run_name)[0])
    envs = make_envs(args, run_name, args.num_envs)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=device.type in ("cpu", "cuda"))
    target_network = QNetwork(act_space.n).to(device, memory_format=torch.channels_last)
    target_network.load_state_dict(q_network.state_dict())
    replay_buffer = ReplayBuffer(args.buffer_size, args.num_envs, device)
    parts = dict(q_network=q_network, target_network=target_network, optimizer=optimizer, replay_buffer=replay_buffer)
    global_step, exploration_steps, learning_starts = 0, args.exploration_fraction * args.total_timesteps, args.learning_starts
    recent_returns, best = deque(maxlen=20), dict(value=-np.inf, step=0)  # the progress line's; the best evaluation
    if checkpoint is not None:
        global_step, exploration_steps, learning_starts = restore(checkpoint, parts, rng, recent_returns, best, args)
    checkpoint = None  # let the memory-mapped file go
    writer, start = open_log(args, run_name, global_step, device), (time.time(), global_step)

    def save():
        save_checkpoint(f"runs/{run_name}/checkpoint.pt", parts, args, run_name=run_name, global_step=global_step,
                        exploration_steps=exploration_steps, recent_returns=list(recent_returns), best=best, rng=rng)

    with Interrupt() as interrupt:
        obs, _ = envs.reset(seed=args.seed + global_step)  # a resume starts new episodes, seeded apart
        autoreset = np.zeros(args.num_envs, dtype=bool)  # which sub-envs reset on this step instead of acting
        replay_buffer.add(np.zeros(args.num_envs), np.zeros(args.num_envs), obs, autoreset, ~autoreset)  # first frames
        loss = q_values = None
        for global_step in range(global_step + args.num_envs, args.total_timesteps + args.num_envs, args.num_envs):
            epsilon = linear_schedule(args.start_e, args.end_e, exploration_steps, global_step)
            actions = select_actions(q_network, obs, epsilon, act_space.n, rng)
            next_obs, rewards, terminations, truncations, infos = envs.step(actions)
            # A sub-env that ended last step was reset by this one (final obs -> reset obs): not a transition.
            # Truncated episodes keep done=False so their last transition bootstraps; terminated ones do not.
            replay_buffer.add(actions, rewards, next_obs, terminations, autoreset)  # a reset starts a new stack
            autoreset, obs = terminations | truncations, next_obs
            if "episode" in infos:
                log_episodes(writer, infos, global_step, recent_returns)

            if global_step > learning_starts:
                for _ in range(crossings(global_step, args.num_envs, args.train_frequency)):
                    batch = replay_buffer.sample(args.batch_size, rng)
                    loss, q_values = td_update(q_network, target_network, optimizer, batch, args.gamma, args.double_dqn, args.bf16)
                for _ in range(crossings(global_step, args.num_envs, args.target_network_frequency)):
                    update_target(target_network, q_network, args.tau)
            if args.eval_frequency and (crossings(global_step, args.num_envs, args.eval_frequency) or
                                        global_step >= args.total_timesteps):  # and at the end
                log_evaluation(writer, q_network, args, run_name, global_step, best)
            if crossings(global_step, args.num_envs, 100):
                log_step(writer, args, global_step, start, recent_returns, epsilon, loss, q_values)
            if args.checkpoint_frequency and crossings(global_step, args.num_envs, args.checkpoint_frequency):
                save()
            if interrupt.signum:
                break
        if interrupt.signum or args.checkpoint_frequency and not crossings(global_step, args.num_envs, args.checkpoint_frequency):
            save()  # the last step's checkpoint, unless the loop has just written it
    log_step(writer, args, global_step, start, recent_returns)
    envs.close()
    if args.save_model and not interrupt.signum:
        save_model(q_network, args, run_name, writer)
    writer.close()
    if interrupt.signum:
        print(f"checkpoint written at step {global_step:,}; resume with: "
              f"python {SCRIPT} --resume runs/{run_name}/checkpoint.pt", flush=True)
        raise SystemExit(128 + interrupt.signum)
    return dict(run_name=run_name, **parts)  # what was trained, for tests and notebooks that call main()


# ---------------------------------------------------------------- plumbing: checks, loading, checkpoints, logs, video
def require(condition, message: str):
    if not condition:
        raise SystemExit(f"{SCRIPT}: error: {message}")


CHECKS = [  # (flags, holds when the value is valid, what the value must be)
    ("total_timesteps num_envs buffer_size batch_size target_network_frequency train_frequency eval_episodes",
     lambda v: v > 0, "a positive integer"),
    ("checkpoint_frequency eval_frequency torch_threads", lambda v: v >= 0, "0 or more"),
    ("learning_rate", lambda v: 0 < v < float("inf"), "a positive number"),  # written so that nan fails too
    ("seed", lambda v: 0 <= v < 2**32, "in [0, 2**32 - 1]"),  # numpy's legacy seeding takes no more
    ("exp_name", lambda v: v not in ("", ".", "..") and not {"/", "\0"} & set(v), "a file name (no '/')"),
    ("exploration_fraction tau", lambda v: 0 < v <= 1, "in (0, 1]"),
    ("gamma start_e end_e eval_epsilon", lambda v: v is None or 0 <= v <= 1, "in [0, 1]"),
]


def check_and_load(args: Args):
    """One sentence for every bad input, before anything is made; returns the game's action space and the
    checkpoint (--resume) or model (--eval-only) to start from."""
    for names, valid, phrase in CHECKS:
        for name in names.split():
            require(valid(getattr(args, name)), f"--{name.replace('_', '-')} must be {phrase}, got {getattr(args, name)}.")
    require(args.batch_size <= args.buffer_size,
            f"--batch-size ({args.batch_size}) must not exceed --buffer-size ({args.buffer_size}).")
    require(args.learning_starts >= args.batch_size, f"--learning-starts ({args.learning_starts}) must be at least "
            f"--batch-size ({args.batch_size}), so that the first minibatch can be sampled.")
    require(args.model_path or not args.eval_only, "--eval-only needs --model-path PATH, a model saved by --save-model.")
    checkpoint = check_saved(args, load(args.resume, "--resume"), "--resume") if args.resume and not args.eval_only else None
    model = check_saved(args, load(args.model_path, "--model-path"), "--model-path") if args.eval_only else None
    act_space = check_env(args.env_id)
    if model is None:
        check_memory(args.buffer_size, ReplayBuffer.bytes_per_entry())
        warn_if_nothing_is_learned(args)
    return act_space, checkpoint, model


def check_env(env_id: str):
    """Make the game once to see that it is an Atari game this script can run; returns its action space."""
    try:
        env = gym.make(env_id, frameskip=1)
    except gym.error.Error as e:
        require(False, f"unknown Atari environment id '{env_id}' ({e}); ids look like BreakoutNoFrameskip-v4 or ALE/Pong-v5.")
    except TypeError:  # gym.make passed frameskip to an env that has no such argument: not an ALE game
        require(False, f"{env_id} is not an Atari game: use dqn.py for vector observations.")
    env.close()
    require(hasattr(env.unwrapped, "ale"), f"{env_id} is not an Atari game: use dqn.py for vector observations.")
    return env.action_space


def check_memory(buffer_size: int, bytes_per_entry: int):
    """Refuse a replay memory the machine cannot hold now, instead of failing (or swapping) later in the run."""
    try:
        with open("/proc/meminfo") as f:
            available = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        return  # not Linux: nothing to compare with
    need = buffer_size * bytes_per_entry  # and ~1 GB for torch, the envs and the batches
    require(need + 1.0e9 <= available, f"--buffer-size {buffer_size:,} needs {need / 1e9:.1f} GB of replay memory "
            f"(+1 GB for the rest), but this machine has {available / 1e9:.1f} GB available: lower --buffer-size "
            f"(e.g. --buffer-size {max(int((available - 1.5e9) / bytes_per_entry), 0)}).")


def warn_if_nothing_is_learned(args: Args):
    last_step = -(-args.total_timesteps // args.num_envs) * args.num_envs  # the loop's last step
    if args.learning_starts >= last_step:  # allowed: filling the memory, a random baseline, timing start-up
        print(f"{SCRIPT}: warning: --learning-starts {args.learning_starts} is not below the run's last step "
              f"{last_step} (--total-timesteps, --num-envs): this run acts and fills the memory, and learns nothing.",
              file=sys.stderr, flush=True)


def load(path: str, flag: str) -> dict:
    """A model (--model-path) or a checkpoint (--resume, which takes its run directory too) of this script.
    A checkpoint holds a model, so --eval-only takes one as well."""
    resume, what = flag == "--resume", "checkpoint" if flag == "--resume" else "model"
    path = os.path.join(path, "checkpoint.pt") if resume and os.path.isdir(path) else path
    require(os.path.isfile(path), f"{flag} {path} {'is a directory' if os.path.isdir(path) else 'does not exist'} "
            f"({what}s are written to runs/RUN/{'checkpoint.pt' if resume else 'EXP_NAME.pt by --save-model'}).")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:
        saved = require(False, f"{flag} {path} is not a readable {what} file (truncated, corrupted or not a torch file).")
    require(isinstance(saved, dict) and {"script", "network", "args", "q_network"} <= saved.keys(),
            f"{flag} {path} is not a {what} saved by {SCRIPT}.")
    require(saved["script"] == SCRIPT if resume else saved["network"] == NETWORK, f"{flag} {path} is a {what} saved "
            f"by {saved['script']}: {'resume' if resume else 'evaluate'} it with that script.")
    return saved


# On a resume these flags come from the command line; --total-timesteps (which may only be raised) and the
# evaluation's flags default to the checkpoint's; every other flag is the algorithm or a shape, fixed by it.
RUN_FLAGS = set("cuda torch_threads bf16 capture_video save_model eval_only model_path checkpoint_frequency "
                "checkpoint_buffer skip_failed_checkpoints resume torch_deterministic".split())
CHANGEABLE = {"total_timesteps", "eval_frequency", "eval_episodes", "eval_epsilon"}


def parse_args(argv=None) -> Args:
    """The command line. On --resume the checkpoint's flags are the defaults but for RUN_FLAGS, on --eval-only the
    model's environment and network are: so what is typed is what differs from them."""
    args = tyro.cli(Args, args=argv)
    path, flag = (args.model_path, "--model-path") if args.eval_only else (args.resume, "--resume")
    if path:
        saved_args = load(path, flag)["args"]
        own = asdict(args).keys() - {"env_id", "hidden_sizes"} if args.eval_only else RUN_FLAGS
        args = tyro.cli(Args, args=argv, default=Args(**{**saved_args, **{k: getattr(args, k) for k in own}}))
    return args


def check_saved(args: Args, saved: dict, flag: str) -> dict:
    """A resumed run keeps the checkpoint's algorithm and shapes; a model is evaluated on its environment and network."""
    resume, what = flag == "--resume", "checkpoint" if flag == "--resume" else "model"
    fixed = saved["args"].keys() - RUN_FLAGS - CHANGEABLE if resume else {"env_id", "hidden_sizes"}
    why = "a resumed run keeps its algorithm and shapes" if resume else "a model is evaluated where it was trained"
    for name in fixed & saved["args"].keys():
        require(getattr(args, name) == saved["args"][name], f"--{name.replace('_', '-')} {getattr(args, name)} differs "
                f"from the {what}'s {saved['args'][name]}: {why} (leave the flag out).")
    require(not resume or args.total_timesteps >= saved["global_step"], f"--total-timesteps {args.total_timesteps} is "
            f"below the checkpoint's step {saved.get('global_step')}: it may only be raised, to extend the run.")
    return saved


def save_checkpoint(path: str, parts: dict, args: Args, rng: np.random.Generator, **counters):
    state = {name: part.state_dict() for name, part in parts.items() if name != "replay_buffer" or args.checkpoint_buffer}
    state.update(counters, script=SCRIPT, network=NETWORK, args=asdict(args), rng=rng.bit_generator.state,
                 python_rng=random.getstate(), torch_rng=torch.get_rng_state(),
                 cuda_rng=torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [])
    write(path, state, f"the checkpoint of step {counters['global_step']:,}", args.skip_failed_checkpoints)


def write(path: str, state: dict, what: str, keep_going: bool = False):
    """To a temporary file, synced, then renamed over the old one: a crash at any instant leaves the previous
    file or the new one, never half of one."""
    try:
        with open(f"{path}.tmp", "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(f"{path}.tmp", path)
    except (OSError, RuntimeError) as e:  # torch.save follows a full disk's OSError with a RuntimeError
        write_failed(e, what, f"{path}.tmp", keep_going)


def write_failed(error: Exception, what: str, partial: str = "", keep_going: bool = False):
    """A write that failed (a full disk, a quota): the partial file goes, one sentence says what failed, how much
    room there is and what is intact, then the run stops, or goes on if asked to."""
    cause = error if isinstance(error, OSError) else error.__context__
    if not isinstance(cause, OSError):
        raise error
    written = os.path.getsize(partial) if os.path.isfile(partial) else 0
    if os.path.isfile(partial):
        os.remove(partial)
    run_dir = os.path.dirname(partial)
    kept = os.path.join(run_dir, "checkpoint.pt")
    intact = (f"the checkpoint of step {torch.load(kept, weights_only=True, mmap=True)['global_step']:,} is intact; "
              f"make room, then resume with --resume {run_dir}{' --save-model' if what == 'the model' else ''}"
              if os.path.exists(kept) else "no checkpoint of this run exists" if partial else
              "the run's last checkpoint is intact; make room, then resume with --resume runs/RUN")
    replaced = partial.removesuffix(".tmp")  # its last version is about the size this one needs
    need = os.path.getsize(replaced) if partial and os.path.exists(replaced) else written
    room = (f"{'about' if need > written else 'more than'} {need / 1e6:.2f} MB needed, " if need else "") + \
        f"{shutil.disk_usage(run_dir or '.').free / 1e6:.2f} MB free"
    message = f"could not write {what}{f' to {partial}' if partial else ''} ({cause.strerror}; {room}): {intact}"
    if keep_going:
        print(f"{SCRIPT}: warning: {message}; the run goes on (--skip-failed-checkpoints).", file=sys.stderr, flush=True)
    else:
        require(False, message + ".")


def restore(checkpoint: dict, parts: dict, rng: np.random.Generator, recent_returns: deque, best: dict, args: Args):
    """Puts a checkpoint's weights, optimizer, memory (if it has one) and random states back; returns the step, the
    ε schedule's length (a resume that extends the run keeps it) and the step learning starts at."""
    for name, part in parts.items():
        if checkpoint.get(name) is not None:  # None: a memory not saved (--no-checkpoint-buffer)
            part.load_state_dict(checkpoint[name])
    if os.path.exists(tmp := f"runs/{checkpoint['run_name']}/checkpoint.pt.tmp"):
        os.remove(tmp)  # a write the run was killed in
    rng.bit_generator.state = checkpoint["rng"]
    random.setstate(checkpoint["python_rng"])
    torch.set_rng_state(checkpoint["torch_rng"])
    if checkpoint["cuda_rng"]:
        torch.cuda.set_rng_state_all(checkpoint["cuda_rng"])
    recent_returns.extend(checkpoint["recent_returns"])
    best.update(checkpoint.get("best", {}))
    step = checkpoint["global_step"]  # without its memory a resumed run fills it again before learning
    return step, checkpoint["exploration_steps"], args.learning_starts + step * (checkpoint.get("replay_buffer") is None)


class Interrupt:
    """Ctrl-C or SIGTERM: finish the step, checkpoint, exit; a second one exits at once. Leaving the block, however
    it is left, puts the handlers from before back."""
    signum = 0

    def __enter__(self):
        self.previous = {sig: signal.signal(sig, self.handle) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)  # None: not set from Python

    def handle(self, signum, frame):
        if self.signum:
            os._exit(128 + signum)
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: checkpointing after this step (again to quit at once)", flush=True)


def new_run(args: Args, create: bool) -> str:
    """runs/{env}__{exp}__{seed}__{unix time}, created here and only here: a run started in the same second (a
    sweep) gets a suffix instead of sharing a directory; --eval-only makes none."""
    name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    for run_name in [name, *(f"{name}-{k}" for k in range(2, 1000))]:
        try:
            if create:
                os.makedirs(f"runs/{run_name}")
            return run_name
        except FileExistsError:
            pass
    require(False, f"runs/{name} and 998 suffixed directories exist already: clean up runs/.")


def open_log(args: Args, run_name: str, start_step: int, device) -> SummaryWriter:
    # a resumed run drops what the old run logged after its checkpoint: one continuous step axis
    writer = SummaryWriter(f"runs/{run_name}", purge_step=start_step + 1 if start_step else None)
    if not start_step:  # a resumed run has them already
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))
        hp = {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in asdict(args).items()}
        for summary in hparams(hp, {"charts/episodic_return": float("nan"), "eval/episodic_return": float("nan")}):
            writer.file_writer.add_summary(summary)
    print(f"{SCRIPT}: run {run_name} on {device}{f', resumed at step {start_step:,}' if start_step else ''}; "
          f"logs in runs/{run_name} (tensorboard --logdir runs)", flush=True)
    return writer


def log_episodes(writer, infos: dict, global_step: int, recent_returns: deque):
    ended = infos["_episode"]
    for episodic_return, length in zip(infos["episode"]["r"][ended], infos["episode"]["l"][ended]):
        writer.add_scalar("charts/episodic_return", episodic_return, global_step)
        writer.add_scalar("charts/episodic_length", length, global_step)
        recent_returns.append(float(episodic_return))


def log_step(writer, args: Args, global_step: int, start: tuple, recent_returns, epsilon=None, loss=None, q_values=None):
    """Every 100 steps CleanRL's scalars and the progress line: redrawn in place every 0.1% of the run on a
    terminal, a new line every 10% in a log file. Without epsilon: the run's last progress line."""
    sps = (global_step - start[1]) / max(time.time() - start[0], 1e-9)
    total, tty, final = args.total_timesteps, sys.stdout.isatty(), epsilon is None
    if not final:
        writer.add_scalar("charts/SPS", sps, global_step)
        writer.add_scalar("charts/epsilon", epsilon, global_step)
        if loss is not None:
            writer.add_scalar("losses/td_loss", loss.item(), global_step)
            writer.add_scalar("losses/q_values", q_values.mean().item(), global_step)
        per = 1000 if tty else 10
        if global_step >= total or per * global_step // total == per * (global_step - 100) // total:
            return  # the 100% line is the final one
    mean = f"{np.mean(recent_returns):9.2f}" if recent_returns else "        -"
    eta = f"{(left := round((total - global_step) / max(sps, 1e-9))) // 3600:02d}:{left // 60 % 60:02d}:{left % 60:02d}"
    line = (f"step {global_step:>{len(f'{total:,}')},}/{total:,} {100 * global_step / total:5.1f}% | {sps:6,.0f} SPS"
            f" | mean return (last 20) {mean} | ETA {eta}")
    print("\r" + line if tty else line, end="\n" if final or not tty else "", flush=True)


def save_model(q_network, args: Args, run_name: str, writer):
    model_path = f"runs/{run_name}/{args.exp_name}.pt"
    write(model_path, dict(script=SCRIPT, network=NETWORK, args=asdict(args), q_network=q_network.state_dict()), "the model")
    print(f"model saved to {model_path}")
    if not args.eval_frequency:  # CleanRL's final evaluation: each episode at steps 0, 1, ... (else the loop's last one)
        for idx, episodic_return in enumerate(evaluate(q_network, args, run_name)[0]):
            writer.add_scalar("eval/episodic_return", episodic_return, idx)


def log_evaluation(writer, q_network, args: Args, run_name: str, global_step: int, best: dict):
    means = evaluate(q_network, args, run_name)[1]
    for tag, value in means.items():
        writer.add_scalar(f"eval/{tag}", value, global_step)
    if means["episodic_return"] > best["value"]:
        best.update(value=means["episodic_return"], step=global_step)
        write(f"runs/{run_name}/{args.exp_name}_best.pt", dict(script=SCRIPT, network=NETWORK, args=asdict(args),
              q_network=q_network.state_dict(), best=best), f"the best model (step {global_step:,})")


class VideoRecorder(gym.Wrapper):
    """Writes episodes 0, 1, 8, 27, ..., 1000, 2000, ... (gymnasium's capped cubic schedule) to MP4 files with
    OpenCV, as gymnasium's RecordVideo would with moviepy."""

    def __init__(self, env, folder: str):
        super().__init__(env)
        self.folder, self.episode, self.video = folder, -1, None

    def reset(self, **kwargs):
        result = self.env.reset(**kwargs)
        self.close(episode_only=True)
        self.episode += 1
        k = self.episode
        if round(k ** (1 / 3)) ** 3 == k if k < 1000 else k % 1000 == 0:
            os.makedirs(self.folder, exist_ok=True)
            self.video = cv2.VideoWriter(os.path.join(self.folder, f"episode-{k}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                         self.env.metadata.get("render_fps") or 30, self.env.render().shape[1::-1])
        return self.write(result)

    def step(self, action):
        return self.write(self.env.step(action))

    def write(self, result):
        if self.video is not None:
            self.video.write(self.env.render()[..., ::-1])  # OpenCV wants BGR
        return result

    def close(self, episode_only=False):
        if self.video is not None:
            self.video.release()
            self.video = None
        if not episode_only:
            super().close()


if __name__ == "__main__":
    # TensorBoard's writer thread meets a full disk first; the next write in the loop raises its error again, below
    threading.excepthook = lambda hook: None if issubclass(hook.exc_type, OSError) else threading.__excepthook__(hook)
    try:
        main(parse_args())
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        write_failed(e, "the TensorBoard log")
