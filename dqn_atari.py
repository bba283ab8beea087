# DQN on Atari (ale-py) in one file: the Nature CNN on stacks of 84x84 gray frames, with
# Mnih et al. 2015's preprocessing, experience replay, a TD target from a target network
# (a copy of the online one every `target_network_frequency` steps) and ε-greedy acting.
# The replay memory stores each frame once (7 GB for 1M transitions), not four times.
#
# Part 1, to the end of `main`, is DQN: the flags with their checks, the network, the replay
# memory, the algorithm's steps, and `main` with the loop. Part 2 is run support (checks,
# checkpoints, interrupts, logging, video), the same text in the three scripts: it works from
# what part 1 declares, so a change to DQN is made in part 1 alone. README.md explains the
# algorithm and the logs.
import itertools
import os
import random
from dataclasses import dataclass

import ale_py
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

SCRIPT = os.path.basename(__file__)
STACK = 4  # the frames in an observation
gym.register_envs(ale_py)


@dataclass
class Args:
    exp_name: str = SCRIPT[: -len(".py")]  # the experiment's name, the second part of the run directory's name
    seed: int = 1  # the seed of python, numpy, torch and the environments
    torch_deterministic: bool = True  # cudnn picks deterministic algorithms (--no-torch-deterministic: the fastest)
    cuda: bool = True  # runs on the GPU when there is one (--no-cuda: on the CPU)
    torch_threads: int = 0  # torch's CPU threads (0: torch's choice, one per core: the fastest)
    track: bool = False  # logs to Weights & Biases too
    wandb_project_name: str = "cleanRL"  # the W&B project
    wandb_entity: str | None = None  # the W&B team (None: your account)
    bf16: bool = False  # gradient steps compute in bfloat16, the weights stay float32 (docs/speed.md)
    capture_video: bool = False  # records episodes of the first environment to `videos/{run}/`
    save_model: bool = False  # at the end, evaluates the network and saves it to `runs/{run}/{exp_name}.pt`
    eval_episodes: int = 10  # the games of an evaluation
    eval_frequency: int = 0  # the steps between evaluations during training (0: none)
    eval_epsilon: float | None = None  # the epsilon of evaluations (None: end_e)
    eval_only: bool = False  # trains nothing: evaluates the model of `--model-path`
    model_path: str = ""  # with --eval-only, a model that `--save-model` saved, or a checkpoint
    checkpoint_frequency: int = 250000  # the steps between checkpoints (0: only at an interrupt)
    checkpoint_buffer: bool = False  # checkpoints hold the replay memory (7 GB for 1M; without, a resume refills it)
    resume: str = ""  # a run directory, or its checkpoint, to go on with: every flag is the run's unless typed (FLAGS)

    # Algorithm specific arguments
    env_id: str = "BreakoutNoFrameskip-v4"  # the game's id (NoFrameskip-v4 or ALE/...-v5)
    total_timesteps: int = 10000000  # the env steps of the run, all envs together
    learning_rate: float = 1e-4  # Adam's learning rate
    num_envs: int = 1  # the environments stepped together
    buffer_size: int = 1000000  # the transitions the replay memory holds
    gamma: float = 0.99  # the discount factor
    tau: float = 1.0  # the target's update rate (1: a copy)
    target_network_frequency: int = 1000  # the steps between target updates
    batch_size: int = 32  # the transitions in a minibatch
    start_e: float = 1.0  # epsilon at the start
    end_e: float = 0.01  # epsilon at the end of its schedule
    exploration_fraction: float = 0.10  # the fraction of the run epsilon falls over
    double_dqn: bool = False  # Double DQN (van Hasselt et al. 2016): θ picks the next action, θ⁻ values it
    learning_starts: int = 80000  # the step at which learning starts
    train_frequency: int = 4  # the steps between gradient steps


# Each flag of Args has its line here, which part 2 reads before anything is made: what a resume
# does with the flag, then, where some values are wrong, a test of the value v (given all the
# flags a) and what the value must be. A resume's rules:
# - "run": the run's own, from its checkpoint; a resume that types another value is refused;
# - "model": a "run" flag that an evaluation also takes from the model (what its network was made for);
# - "kept": the run's, from its checkpoint, unless the resume's command line types another value;
# - "now": this command line's alone.
# A flag added to Args without a line here is refused at start-up, so none goes unchecked.
FLAGS = {
    "exp_name": ("run", lambda v, a: v not in ("", ".", "..") and "/" not in v, "a file name (no '/')"),
    "seed": ("run", lambda v, a: 0 <= v < 2**32, "in [0, 2**32 - 1]"),  # numpy's legacy seeding takes no more
    "torch_deterministic": ("kept",),
    "cuda": ("kept",),
    "torch_threads": ("kept", lambda v, a: v >= 0, "0 or more"),
    "track": ("kept",),
    "wandb_project_name": ("kept",),
    "wandb_entity": ("kept",),
    "bf16": ("kept",),
    "capture_video": ("kept",),
    "save_model": ("kept",),
    "eval_episodes": ("kept", lambda v, a: v > 0, "a positive integer"),
    "eval_frequency": ("kept", lambda v, a: v >= 0, "0 or more"),
    "eval_epsilon": ("kept", lambda v, a: v is None or 0 <= v <= 1, "in [0, 1]"),
    "eval_only": ("now", lambda v, a: not v or a.model_path, "given with --model-path, the model to evaluate"),
    "model_path": ("now", lambda v, a: not v or a.eval_only, "given with --eval-only, which evaluates it"),
    "checkpoint_frequency": ("kept", lambda v, a: v >= 0, "0 or more"),
    "checkpoint_buffer": ("kept",),
    "resume": ("now",),
    "env_id": ("model",),
    "total_timesteps": ("kept", lambda v, a: v > 0, "a positive integer"),
    "learning_rate": ("run", lambda v, a: 0 < v < float("inf"), "a positive number"),  # nan fails it too
    "num_envs": ("run", lambda v, a: v > 0, "a positive integer"),
    "buffer_size": ("run", lambda v, a: v > 0, "a positive integer"),
    "gamma": ("run", lambda v, a: 0 <= v <= 1, "in [0, 1]"),
    "tau": ("run", lambda v, a: 0 < v <= 1, "in (0, 1]"),
    "target_network_frequency": ("run", lambda v, a: v > 0, "a positive integer"),
    "batch_size": ("run", lambda v, a: 0 < v <= a.buffer_size, "in [1, --buffer-size ({buffer_size})]"),
    "start_e": ("run", lambda v, a: 0 <= v <= 1, "in [0, 1]"),
    "end_e": ("run", lambda v, a: 0 <= v <= 1, "in [0, 1]"),
    "exploration_fraction": ("run", lambda v, a: 0 < v <= 1, "in (0, 1]"),
    "double_dqn": ("run",),
    "learning_starts": ("run", lambda v, a: v >= a.batch_size, "at least --batch-size ({batch_size})"),
    "train_frequency": ("run", lambda v, a: v > 0, "a positive integer"),
}


# ---------------- the network
class QNetwork(nn.Module):
    """The Nature DQN: three convolutions and a 512-unit layer."""

    def __init__(self, n_actions: int):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Conv2d(STACK, 32, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
            nn.Linear(3136, 512),
            nn.ReLU(),
            nn.Linear(512, n_actions),
        )

    def forward(self, x):
        # Bytes in, so that the replay memory keeps bytes. Channels-last is the layout
        # of the fastest convolutions (main makes the network so): reordered as bytes.
        x = x.contiguous(memory_format=torch.channels_last)
        return self.layers(x / 255.0)


# ---------------- the replay memory
class ReplayBuffer:
    """Each frame once, each env's stream in a column of a ring; stacks rebuilt on sampling.

    Every step each env writes one entry: the newest frame of the observation it returned,
    that observation's step in its episode (0 for a reset one), and the action, reward and
    done that led to it. The stack of entry j is the frames j-3..j, those from before the
    episode's start replaced by its first frame, as FrameStackObservation pads. Transitions
    are the entry pairs (j-1, j) of a column where j is no reset: reset entries take a slot
    too, so the memory holds a little fewer than `size` transitions.
    """

    def __init__(self, size: int, num_envs: int, device: torch.device):
        self.capacity = max(size // num_envs, STACK + 1)
        self.num_envs = num_envs
        self.device = device
        self.pos = 0  # where the next entry goes
        self.count = 0  # how many are stored
        self.frames = np.zeros((self.capacity, num_envs, 84, 84), dtype=np.uint8)
        self.t = np.zeros((self.capacity, num_envs), dtype=np.int32)
        self.actions = np.zeros((self.capacity, num_envs), dtype=np.uint8)  # 18 at most
        self.rewards = np.zeros((self.capacity, num_envs), dtype=np.float32)
        self.dones = np.zeros((self.capacity, num_envs), dtype=np.bool_)

    def add(self, actions, rewards, next_obs, dones, autoreset):
        """One vector step; where autoreset[i], env i's entry starts a new episode."""
        p = self.pos
        self.frames[p] = next_obs[:, -1]
        if self.count:
            self.t[p] = np.where(autoreset, 0, self.t[p - 1] + 1)
        else:
            self.t[p] = 0
        self.actions[p] = actions
        self.rewards[p] = rewards
        self.dones[p] = dones & ~autoreset
        self.pos = (p + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator):
        oldest = (self.pos - self.count) % self.capacity
        rows = np.empty(0, np.int64)
        envs = np.empty(0, np.int64)
        # rejection: an entry is a transition if it is no reset and its stacks are kept
        while len(rows) < batch_size:
            age = rng.integers(0, self.count, size=2 * batch_size)
            env = rng.integers(0, self.num_envs, size=2 * batch_size)
            row = (oldest + age) % self.capacity
            t = self.t[row, env]
            ok = (t >= 1) & (age >= np.minimum(t, STACK))
            rows = np.concatenate([rows, row[ok]])
            envs = np.concatenate([envs, env[ok]])
        rows = rows[:batch_size, None]
        envs = envs[:batch_size, None]
        t = self.t[rows, envs]
        back = np.arange(STACK - 1, -1, -1)  # 3, 2, 1, 0 frames back
        next_obs = self.frames[(rows - np.minimum(back, t)) % self.capacity, envs]
        obs = self.frames[(rows - 1 - np.minimum(back, t - 1)) % self.capacity, envs]
        rows = rows[:, 0]
        envs = envs[:, 0]
        actions = self.actions[rows, envs].astype(np.int64)
        dones = self.dones[rows, envs].astype(np.float32)
        arrays = (obs, actions, self.rewards[rows, envs], next_obs, dones)
        return tuple(torch.from_numpy(a).to(self.device) for a in arrays)

    def state_dict(self) -> dict:
        """Every field set in __init__ but the device, for a checkpoint; the arrays as tensors
        that share their memory, so that a checkpoint writes them without a copy."""
        state = {}
        for name, value in vars(self).items():
            if isinstance(value, np.ndarray):
                state[name] = torch.from_numpy(value)
            elif isinstance(value, np.generic):  # a NumPy scalar, kept as a Python number
                state[name] = value.item()
            elif name != "device":
                state[name] = value
        return state

    def load_state_dict(self, state: dict):
        """Puts a checkpoint's memory back; raises ValueError, naming the field, where the
        checkpoint's fields, shapes or dtypes are not those this memory has."""
        mine = self.state_dict()
        missing = sorted(mine.keys() - state.keys())
        if missing:
            raise ValueError(f"it has no field `{missing[0]}`, which this ReplayBuffer has")
        extra = sorted(state.keys() - mine.keys())
        if extra:
            raise ValueError(f"it has a field `{extra[0]}`, which this ReplayBuffer lacks")
        for name, value in state.items():
            if isinstance(value, torch.Tensor) and isinstance(mine[name], torch.Tensor):
                saved = f"{value.dtype} {tuple(value.shape)}"
                here = f"{mine[name].dtype} {tuple(mine[name].shape)}"
            else:
                saved = type(value).__name__
                here = type(mine[name]).__name__
            if saved != here:
                raise ValueError(f"its field `{name}` is {saved}, where this ReplayBuffer has {here}")
        for name, value in state.items():
            if isinstance(value, torch.Tensor):
                np.copyto(getattr(self, name), value.numpy())
            else:
                setattr(self, name, value)


# ---------------- the algorithm's steps
def linear_schedule(start_e: float, end_e: float, duration: float, t: int):
    return max(start_e + (end_e - start_e) * t / duration, end_e)


def select_actions(q_network, obs, epsilon: float, n_actions: int, rng, device):
    """ε-greedy: a random action with probability ε, else argmax_a Q(obs, a)."""
    explore = rng.random(len(obs)) < epsilon
    if explore.all():  # every env explores (most steps while ε is high): no forward pass is needed
        return rng.integers(n_actions, size=len(obs))
    obs = torch.as_tensor(obs, device=device)
    with torch.no_grad():
        actions = q_network(obs).argmax(dim=1).cpu().numpy()
    if explore.any():
        actions[explore] = rng.integers(n_actions, size=explore.sum())
    return actions


def td_update(q_network, target_network, optimizer, batch, gamma, double_dqn, bf16):
    obs, actions, rewards, next_obs, dones = batch
    # bf16: the arithmetic in bfloat16, the weights and Adam in float32
    with torch.autocast(obs.device.type, dtype=torch.bfloat16, enabled=bf16):
        # The TD target is a fixed label: no gradient flows into it.
        with torch.no_grad():
            next_q_values = target_network(next_obs).float()
            if double_dqn:
                # Double DQN: θ picks the next action, θ⁻ values it.
                next_actions = q_network(next_obs).argmax(dim=1, keepdim=True)
                next_values = next_q_values.gather(1, next_actions).squeeze(1)
            else:
                next_values = next_q_values.max(dim=1).values
            td_target = rewards + gamma * next_values * (1 - dones)
        q_values = q_network(obs).float().gather(1, actions.unsqueeze(1)).squeeze(1)
    loss = F.mse_loss(q_values, td_target)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    # They are returned as tensors: reading a value waits for the device, so only logging reads them.
    return loss.detach(), q_values.detach()


@torch.no_grad()
def update_target(target_network, q_network, tau: float):
    """θ⁻ ← τθ + (1−τ)θ⁻; τ = 1 copies θ exactly."""
    for target_param, param in zip(target_network.parameters(), q_network.parameters()):
        target_param.lerp_(param, tau)


def crossings(global_step: int, num_envs: int, period: int) -> int:
    """How many multiples of `period` the last vector step passed (periods count env steps): 0 or 1 with one env,
    up to `num_envs // period + 1` when the envs together pass several periods in one step."""
    return global_step // period - (global_step - num_envs) // period


class EpisodicLife(gym.Wrapper):
    """A lost life ends the training episode (terminated), not the game."""

    def __init__(self, env):
        super().__init__(env)
        self.lives = 0
        self.game_over = True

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
        else:  # lives remain: a no-op step goes on from where the life was lost
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:
                obs, info = self.env.reset(**kwargs)
        self.lives = self.env.unwrapped.ale.lives()
        return obs, info


class FireReset(gym.Wrapper):
    """Presses FIRE after each reset, for games that wait for it (Breakout)."""

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        obs, _, terminated, truncated, info = self.env.step(1)
        if terminated or truncated:
            obs, info = self.env.reset(**kwargs)
        return obs, info


def make_env(env_id: str, idx: int, capture_video: bool, run_name: str):
    def thunk():
        # frameskip=1: AtariPreprocessing skips frames (v5 ids would skip twice)
        if capture_video and idx == 0:
            env = gym.make(env_id, frameskip=1, render_mode="rgb_array")
            env = VideoRecorder(env, f"videos/{run_name}")
        else:
            env = gym.make(env_id, frameskip=1)
        # the statistics of the whole game: all lives, rewards unclipped
        env = gym.wrappers.RecordEpisodeStatistics(env)
        # up to 30 no-ops on reset; 4 frames a step, the max of the last two
        # (sprites flicker); 84x84 gray
        env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84)
        env = EpisodicLife(env)
        if "FIRE" in env.unwrapped.get_action_meanings():
            env = FireReset(env)
        # rewards clipped to their sign: one scale of TD error for all games
        env = gym.wrappers.TransformReward(env, lambda r: float(np.sign(r)))
        # (4, 84, 84) bytes, the first frame repeated at a reset
        return gym.wrappers.FrameStackObservation(env, STACK)

    return thunk


def make_envs(args: Args, run_name: str, num_envs: int):
    thunks = [make_env(args.env_id, i, args.capture_video, run_name) for i in range(num_envs)]
    # the loop relies on NEXT_STEP autoreset (see main)
    return gym.vector.SyncVectorEnv(thunks, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)


def check_env(args: Args):
    """Makes the game once, to see that this script can run it; returns the spaces."""
    env_id = args.env_id
    try:
        env = gym.make(env_id, frameskip=1)
    except ModuleNotFoundError:  # an id of the form module:Env imports the module
        require(False, f"{env_id} names the module {env_id.split(':')[0]}, which cannot be imported: install it.")
    except gym.error.Error as e:
        require(False, f"unknown Atari environment id '{env_id}' ({e}); ids look like ALE/Pong-v5.")
    except TypeError:  # frameskip went to an env that takes no such argument
        require(False, f"{env_id} is not an Atari game: use dqn.py for vector observations.")
    env.close()
    require(hasattr(env.unwrapped, "ale"), f"{env_id} is not an Atari game: use dqn.py for vector observations.")
    obs_space = gym.spaces.Box(0, 255, (STACK, 84, 84), np.uint8)  # after the preprocessing
    return obs_space, env.action_space


@torch.no_grad()
def evaluate(q_network, args: Args, run_name: str):
    """Plays `eval_episodes` games on an env of its own: the returns, and the eval/
    means. q_estimate - discounted_return (mean max_a Q(s, a) minus the mean
    G = Σ γ^k r that followed s) is the overestimation."""
    envs = make_envs(args, f"{run_name}-eval", 1)
    rng = np.random.default_rng(args.seed + 100)
    epsilon = args.end_e if args.eval_epsilon is None else args.eval_epsilon
    device = next(q_network.parameters()).device
    obs, _ = envs.reset(seed=args.seed + 100)
    returns = []
    lengths = []
    estimates = []
    discounted = []
    episode_estimates = []
    episode_rewards = []
    while len(returns) < args.eval_episodes:
        obs = torch.as_tensor(obs, device=device)
        q_values = q_network(obs)[0].float().cpu().numpy()
        if rng.random() < epsilon:
            action = rng.integers(len(q_values), size=1)
        else:
            action = q_values.argmax(keepdims=True)
        obs, rewards, terminations, truncations, infos = envs.step(action)
        episode_estimates.append(float(q_values.max()))
        episode_rewards.append(float(rewards[0]))
        if "episode" in infos:  # at the end of a game (all lives), unclipped
            returns += infos["episode"]["r"].tolist()
            lengths += infos["episode"]["l"].tolist()
        if terminations[0] or truncations[0]:
            discount = lambda g, r: r + args.gamma * g
            returns_to_go = list(itertools.accumulate(episode_rewards[::-1], discount))[::-1]
            kept = len(episode_rewards)
            if truncations[0]:  # G is cut short in the last 1/(1−γ) states
                kept = max(kept - round(1 / max(1 - args.gamma, 1e-9)), 0)
            estimates += episode_estimates[:kept]
            discounted += returns_to_go[:kept]
            episode_estimates = []
            episode_rewards = []
            obs, _, _, _, _ = envs.step(action)  # NEXT_STEP: this step only resets
    envs.close()
    mean = f"{np.mean(returns):.2f} ± {np.std(returns):.2f}"
    show(f"eval: mean return {mean} over {len(returns)} episodes: {[round(r, 2) for r in returns]}")
    tags = dict(episodic_return=returns, episodic_length=lengths)
    tags.update(q_estimate=estimates, discounted_return=discounted)
    means = {tag: float(np.mean(x)) if x else float("nan") for tag, x in tags.items()}
    return returns, means


# ---------------- main: set up, then the loop
# Part 2 takes these names from part 1: SCRIPT, Args and FLAGS, QNetwork, ReplayBuffer (with its
# state_dict and load_state_dict), check_env, evaluate and main's `parts`. Where a change goes:
# - the network: QNetwork; acting, learning and evaluation all call its forward, and a checkpoint
#   or model is loaded only into a network whose parameters have the same names and shapes;
# - the loss or the TD target: td_update;
# - the replay memory: ReplayBuffer; a field set in __init__ is checkpointed and restored with the
#   others by state_dict and load_state_dict;
# - a flag: a field of Args and its line in FLAGS (its check, and what a resume does with it);
# - a logged tag: logger.writer.add_scalar("group/tag", value, global_step) in the loop below.
def main(args: Args):
    obs_space, act_space, checkpoint, model = check_and_load(args)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    rng = np.random.default_rng(args.seed)  # for exploration and minibatches

    q_network = QNetwork(act_space.n).to(device, memory_format=torch.channels_last)
    if args.eval_only:
        load_part(q_network, model["q_network"], f"the network of {args.model_path}")
        returns, _ = evaluate(q_network, args, run_name_of(args))
        return {"q_network": q_network, "eval_returns": returns}
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True)
    target_network = QNetwork(act_space.n).to(device, memory_format=torch.channels_last)
    target_network.load_state_dict(q_network.state_dict())
    replay_buffer = ReplayBuffer(args.buffer_size, args.num_envs, device)
    check_memory(replay_buffer, args.buffer_size)  # refused now if this machine cannot hold it
    run_dir = run_dir_of(args.resume) if args.resume else new_run(args)
    envs = make_envs(args, name_of(run_dir), args.num_envs)  # the run's videos go to videos/{its name}/

    # what a checkpoint saves with each one's state_dict and a resume loads back
    parts = dict(q_network=q_network, target_network=target_network, optimizer=optimizer, replay_buffer=replay_buffer)
    global_step = 0
    exploration_steps = args.exploration_fraction * args.total_timesteps
    learning_starts = args.learning_starts
    logger = Logger(args, run_dir)  # TensorBoard, progress, evaluations
    if args.resume:
        global_step, exploration_steps, learning_starts = restore(checkpoint, parts, rng, logger, envs)
    checkpoint = None  # lets the memory-mapped file go

    # While this block runs, the run directory is locked against a second process. Ctrl-C, SIGTERM
    # or SIGHUP (a closed terminal) makes the loop write a checkpoint after the step and stop; a
    # second one quits at once.
    with Run(run_dir, parts, rng, logger, exploration_steps) as run:
        logger.open(global_step, device)
        obs, _ = envs.reset(seed=args.seed + global_step)  # seeded apart on a resume
        # Each env's first observation is the first entry of its first episode in the memory.
        nothing = np.zeros(args.num_envs)
        first = np.ones(args.num_envs, dtype=bool)
        replay_buffer.add(nothing, nothing, obs, ~first, first)  # no action, reward or done led to it
        autoreset = np.zeros(args.num_envs, dtype=bool)  # the envs this step resets
        loss = None
        q_values = None
        for global_step in range(global_step + args.num_envs, args.total_timesteps + args.num_envs, args.num_envs):
            epsilon = linear_schedule(args.start_e, args.end_e, exploration_steps, global_step)
            actions = select_actions(q_network, obs, epsilon, act_space.n, rng, device)
            next_obs, rewards, terminations, truncations, infos = envs.step(actions)
            # An env whose episode ended on the last step was reset by this
            # one (NEXT_STEP autoreset): its "transition" from the episode's
            # last observation to the new first one never happened; its entry
            # starts a new stack. A terminated episode ends with done=1; a
            # truncated one's last transition has done=0, so it bootstraps.
            replay_buffer.add(actions, rewards, next_obs, terminations, autoreset)
            autoreset = terminations | truncations
            # An env that has just ended shows its last observation: the
            # next step resets it and ignores its action.
            obs = next_obs
            logger.episodes(infos, global_step)

            if global_step > learning_starts:
                # Loops, because with several envs one step can pass 0, 1 or more multiples of a period.
                for _ in range(crossings(global_step, args.num_envs, args.train_frequency)):
                    batch = replay_buffer.sample(args.batch_size, rng)
                    loss, q_values = td_update(
                        q_network, target_network, optimizer, batch, args.gamma, args.double_dqn, args.bf16
                    )
                for _ in range(crossings(global_step, args.num_envs, args.target_network_frequency)):
                    update_target(target_network, q_network, args.tau)

            logger.evaluate(q_network, global_step)  # if due
            logger.step(global_step, epsilon, loss, q_values)  # every 100 steps
            if run.signum or due(args, global_step, args.checkpoint_frequency):
                run.checkpoint(global_step)
            if run.signum:
                break
        logger.progress(global_step, final=True)
        envs.close()
        if args.save_model and global_step >= args.total_timesteps:  # at the end, not when a signal stopped it sooner
            save_model(q_network, run, global_step)  # evaluated, then written: the run is then complete
        run.close(global_step)  # the logs closed, and the line that says how to go on
    return dict(run_dir=run_dir, **parts)  # for tests and notebooks


# ================================================================ part 2: run support
# The same text in dqn.py, dqn_polyak.py and dqn_atari.py (benchmark/sync_part2.py copies it from dqn.py):
# input checks, loading, checkpoints, interrupts, logging and video. It works from the names that part 1
# declares (listed above main) and holds no list of flags or of memory fields; its imports are here.
import errno
import fcntl
import hashlib
import math
import shlex
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, fields

import av
from torch.utils.tensorboard import SummaryWriter

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # frames are drawn off screen: no display, and no SDL warnings

with open(__file__, encoding="utf-8") as source:  # part 1's text identifies the code that wrote a checkpoint
    PART1 = hashlib.sha256(source.read().split("\n# " + "=" * 64 + " part 2")[0].encode()).hexdigest()[:16]


def require(condition, message: str):
    """Unless the condition holds, stops the script with one sentence."""
    if not condition:
        raise SystemExit(f"{SCRIPT}: error: {message}")


def option(name: str) -> str:
    return "--" + name.replace("_", "-")


def parse_args(argv=None) -> Args:
    """The command line. A resume's defaults are its checkpoint's flags but the "now" ones, an evaluation's are the
    model's "model" flags; a typed flag counts as typed whatever its value (check_and_load refuses a changed one)."""
    unmatched = sorted({field.name for field in fields(Args)} ^ FLAGS.keys())
    if unmatched:  # a flag added to Args or removed from it, and not in FLAGS
        require(False, f"{option(unmatched[0])} is in Args or FLAGS, not both: each field of Args has its FLAGS line.")
    args = tyro.cli(Args, args=argv)
    if args.eval_only and args.model_path:
        saved = load(args.model_path, "--model-path", "model")
        rules = ("model",)
    elif args.resume and not args.eval_only:
        saved = load(args.resume, "--resume", "checkpoint")
        rules = ("run", "model", "kept")
    else:
        return args
    defaults = {name: value for name, value in saved["args"].items() if name in FLAGS and FLAGS[name][0] in rules}
    return tyro.cli(Args, args=argv, default=Args(**defaults))


def check_and_load(args: Args):
    """One sentence for a bad input, before anything is made; the env's spaces, the checkpoint and the model."""
    values = asdict(args)
    for name, (_, *check) in FLAGS.items():
        if check:  # a test of the value, and what the value must be
            valid, phrase = check
            message = f"{option(name)} must be {phrase.format(**values)}, got {values[name]!r}."
            require(valid(values[name], args), message)
    if args.track:
        try:
            import wandb  # only --track needs it
        except ImportError:
            require(False, "--track logs to Weights & Biases, which is not installed: pip install wandb")
        offline = os.environ.get("WANDB_MODE") in ("offline", "dryrun", "disabled")  # no account needed
        login = "run `wandb login`, or set WANDB_API_KEY, or WANDB_MODE=offline to log here and sync later"
        require(offline or wandb.login(prompt=False, verify=False), f"--track has no W&B API key here: {login}.")
    checkpoint = None
    model = None
    if args.eval_only:
        model = load(args.model_path, "--model-path", "model")
        check_same(args, model, ("model",), "the model's", "a model is evaluated where it was trained")
    elif args.resume:
        checkpoint = load(args.resume, "--resume", "checkpoint")
        check_same(args, checkpoint, ("run", "model"), "the checkpoint's", "a resumed run keeps its algorithm")
        for name in sorted(checkpoint["args"].keys() - FLAGS.keys()):
            show(f"{option(name)} of the checkpoint is not a flag of {SCRIPT}: it is ignored")
        for name in sorted(FLAGS.keys() - checkpoint["args"].keys()):
            show(f"{option(name)} is not in the checkpoint: the run goes on with {getattr(args, name)!r}")
        run_dir = run_dir_of(args.resume)
        require(writable(run_dir), f"{run_dir} cannot be written here (read-only, or not yours): resume it elsewhere.")
        take_lock(run_dir).close()  # refused now if another process trains the run
    else:
        too_long = len(run_name_of(args).encode()) + 9 > 255  # a name's limit, with room for -999 and -eval (videos)
        require(not too_long, "--exp-name is too long: the run directory's name would pass 255 bytes.")
        require(writable("runs"), f"runs/ cannot be written in {os.getcwd()} (read-only, or not yours): run elsewhere.")
    if args.capture_video:
        require(writable("videos"), f"videos/ cannot be written in {os.getcwd()}: run elsewhere, or without it.")
    saved = model or checkpoint
    if saved is not None and saved.get("part1") != PART1:
        path = args.model_path if args.eval_only else args.resume
        show(f"note: part 1 of {SCRIPT} is not the code that wrote {path}: it goes on where the network and memory fit")
    obs_space, act_space = check_env(args)
    return obs_space, act_space, checkpoint, model


def check_same(args: Args, saved: dict, rules: tuple, whose: str, why: str):
    """Refuses a typed flag of those rules whose value is not the saved one."""
    for name in sorted(saved["args"].keys() & FLAGS.keys()):
        value = getattr(args, name)
        same = FLAGS[name][0] not in rules or value == saved["args"][name]
        require(same, f"{option(name)} {value} differs from {whose} {saved['args'][name]}: {why} (leave the flag out).")


def check_memory(memory, buffer_size: int):
    """Refuses a replay memory that the machine cannot hold now (on Linux). NumPy's zeros take no memory until they
    are written, so the arrays' sizes are known, whatever fields the memory has, before any of it is used."""
    if not os.path.exists("/proc/meminfo"):
        return
    with open("/proc/meminfo") as f:
        available = [int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:")][0]
    need = sum(a.nbytes for a in vars(memory).values() if isinstance(a, np.ndarray))  # and 1 GB for torch and the rest
    fits = max(int(buffer_size * (available - 1.5e9) / need), 0)
    sizes = f"{need / 1e9:.1f} GB of replay memory (+1 GB), but {available / 1e9:.1f} GB are available"
    lower = f"lower --buffer-size (e.g. --buffer-size {fits})"
    require(need + 1e9 <= available, f"--buffer-size {buffer_size:,} needs {sizes}: {lower}.")


def load(path: str, flag: str, what: str) -> dict:
    """A checkpoint or a model of these scripts (given a run directory: its checkpoint), or one sentence."""
    if os.path.isdir(path):
        path = os.path.join(path, "checkpoint.pt")
    require(os.path.exists(path), f"{flag} {path} does not exist.")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:
        saved = None
    require(saved is not None, f"{flag} {path} is not a readable {what} file (truncated, corrupted or not torch's).")
    ours = isinstance(saved, dict) and {"args", "q_network"} <= saved.keys()
    require(ours, f"{flag} {path} is not a {what} of these DQN scripts: it holds no flags and network.")
    if what == "checkpoint":
        model = f"evaluate it with --eval-only --model-path {path}, or resume its run directory"
        require("optimizer" in saved, f"--resume {path} is a saved model, not a checkpoint: {model}.")
        older = "resume it with the version that wrote it, or start a new run"
        require("part1" in saved, f"--resume {path} was written by an older version of {SCRIPT}: {older}.")
    return saved


def load_part(part, state: dict, whose: str):
    """Loads a saved state into a network, an optimizer or the replay memory, or stops with one sentence saying what
    differs (of a network, its first parameter whose name or shape is not this one's)."""
    kind = type(part).__name__
    if isinstance(part, nn.Module):
        mine = {key: tuple(value.shape) for key, value in part.state_dict().items()}
        theirs = {key: tuple(getattr(value, "shape", ())) for key, value in state.items()}
        key = next((key for key in [*mine, *theirs] if mine.get(key) != theirs.get(key)), None)
        shapes = f"{theirs.get(key, 'absent')} there, {mine.get(key, 'absent')} here"
        require(key is None, f"{whose} is not this {kind}: its {key} is {shapes}; use the script that wrote it.")
    try:
        part.load_state_dict(state)
    except (ValueError, RuntimeError, KeyError) as error:
        require(False, f"{whose} does not fit this script's {kind} ({error}): use the script that wrote it.")


def restore(checkpoint: dict, parts: dict, rng, logger, envs):
    """Puts a checkpoint back; returns the step, the ε schedule's length and the step at which learning starts."""
    learning_starts = logger.args.learning_starts
    for name, part in parts.items():
        if name in checkpoint:
            load_part(part, checkpoint[name], f"the checkpoint's {name}")
        elif isinstance(part, ReplayBuffer):  # saved with --checkpoint-buffer only
            learning_starts += checkpoint["global_step"]
            refilled = f"it is refilled, and learning resumes at step {learning_starts:,}"
            show(f"the checkpoint holds no replay memory: {refilled}")
        else:
            require(False, f"the checkpoint has no {name}, which this script's main has: use the script that wrote it.")
    rng.bit_generator.state = checkpoint["rng"]
    random.setstate(checkpoint["python_rng"])
    torch.set_rng_state(checkpoint["torch_rng"])
    if "cuda_rng" in checkpoint and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(checkpoint["cuda_rng"])
    logger.recent_returns.extend(checkpoint["recent_returns"])
    logger.best = checkpoint["best"]
    logger.wandb_id = checkpoint["wandb_id"]
    logger.first_env_episodes = checkpoint["first_env_episodes"]
    if logger.args.capture_video:  # the first env's videos go on from the episode at which the run stopped
        envs.envs[0].set_wrapper_attr("video_episode", checkpoint["first_env_episodes"] - 1)
    step = checkpoint["global_step"]
    model_path = os.path.join(logger.run_dir, f"{logger.args.exp_name}.pt")
    saved = os.path.exists(model_path) and torch.load(model_path, weights_only=True).get("global_step") == step
    if step >= logger.args.total_timesteps and (saved or not logger.args.save_model):  # nothing to do: left as it is
        show(f"{logger.run_dir} is complete at step {step:,}; extend it with: {command(logger.run_dir, 2 * step)}")
        raise SystemExit(0)
    return step, checkpoint["exploration_steps"], learning_starts


def due(args: Args, global_step: int, every: int) -> bool:
    """Every `every` steps (0: never) and at the last step: checkpoints and evaluations."""
    if not every:
        return False
    return global_step >= args.total_timesteps or crossings(global_step, args.num_envs, every) > 0


def checkpoint_step(run_dir: str):
    """The step of the run's checkpoint on disk, or None where there is none."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.exists(path):
        return None
    return torch.load(path, weights_only=True, mmap=True)["global_step"]


def write(path: str, state: dict, what: str):
    """Atomic: a crash leaves the old file or the new one, never half. A full disk stops the run with a sentence."""
    try:
        with open(f"{path}.tmp", "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(f"{path}.tmp", path)
    except (OSError, RuntimeError) as error:  # torch.save wraps the OSError of a full disk in a RuntimeError
        cause = error if isinstance(error, OSError) else error.__context__
        if not isinstance(cause, OSError):
            raise
        if os.path.exists(f"{path}.tmp"):
            os.remove(f"{path}.tmp")
        require(
            False, f"could not write {what} to {path} ({cause.strerror}): make room; {intact(os.path.dirname(path))}."
        )


def intact(run_dir: str) -> str:
    """What is left to go on from after a failure: the checkpoint on disk and the command that resumes it."""
    step = checkpoint_step(run_dir)
    if step is None:
        return "no checkpoint of this run exists"
    return f"the checkpoint of step {step:,} is intact; resume with: {command(run_dir)}"


def writable(path: str) -> bool:
    """Whether `path`, or the folder that would hold it, can be written (not read-only, not another user's)."""
    while not os.path.exists(path):
        path = os.path.dirname(os.path.abspath(path))
    return os.access(path, os.W_OK)


def take_lock(run_dir: str):
    """The run's lock, held until it is closed or the process ends (kill -9 too); one sentence if another has it."""
    lock = open(os.path.join(run_dir, ".lock"), "a+")  # noqa: SIM115 (kept open: the lock lasts while it is)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        require(False, f"{run_dir} is being trained by process {lock.read()}: a run has one process at a time.")
    lock.truncate(0)
    lock.write(str(os.getpid()))
    lock.flush()
    return lock


def command(run_dir: str, total_timesteps: int = 0) -> str:
    """The command that resumes the run (and extends it to `total_timesteps`), for the shell that started it."""
    script = sys.argv[0] if os.path.basename(sys.argv[0]) == SCRIPT else SCRIPT
    extend = f" --total-timesteps {total_timesteps}" if total_timesteps else ""
    return f"python {shlex.quote(script)} --resume {shlex.quote(run_dir)}{extend}"


class Run:
    """While a run trains: its directory locked, its checkpoints, and its signals. Ctrl-C, SIGTERM or SIGHUP (a closed
    terminal) sets `signum`, so that the loop checkpoints after the step and stops; a second one quits at once.
    Leaving the block unlocks and puts the handlers from before back."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    signum = 0

    def __init__(self, run_dir: str, parts: dict, rng, logger, exploration_steps: float):
        self.run_dir = run_dir
        self.parts = parts
        self.rng = rng
        self.logger = logger
        self.args = logger.args  # the run's flags
        self.exploration_steps = exploration_steps

    def __enter__(self):
        self.lock = take_lock(self.run_dir)
        if os.path.exists(os.path.join(self.run_dir, "checkpoint.pt.tmp")):  # a write that was killed
            os.remove(os.path.join(self.run_dir, "checkpoint.pt.tmp"))
        self.previous = {sig: signal.signal(sig, self.handle) for sig in self.SIGNALS}
        return self

    def __exit__(self, kind, error, traceback):
        for sig, handler in self.previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # None: not set from Python
        self.lock.close()
        if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT):  # TensorBoard's, a video's
            what = error.filename or "the TensorBoard log"
            require(False, f"could not write {what} ({error.strerror}): make room; {intact(self.run_dir)}.")

    def handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.signum:
            show(f"\n{name} again: quitting at once, without a checkpoint of this step; {intact(self.run_dir)}")
            os._exit(128 + signum)
        self.signum = signum
        show(f"\n{name}: the run stops after this step, with a checkpoint ({name} again: it quits at once)")

    def checkpoint(self, global_step: int):
        """Everything a resume needs to go on exactly where this step left off (but a network that diverged)."""
        for part in self.parts.values():
            if isinstance(part, nn.Module) and not all(torch.isfinite(p).all() for p in part.parameters()):
                diverged(self.logger, global_step, "the network's weights", "nan or inf")
        keep = self.args.checkpoint_buffer  # the memory's arrays share their memory with the tensors: no copy
        state = {
            name: part.state_dict() for name, part in self.parts.items() if keep or not isinstance(part, ReplayBuffer)
        }
        state.update(args=asdict(self.args), part1=PART1, global_step=global_step)
        state.update(exploration_steps=self.exploration_steps, recent_returns=list(self.logger.recent_returns))
        state.update(best=self.logger.best, wandb_id=self.logger.wandb_id)
        state.update(first_env_episodes=self.logger.first_env_episodes)
        state.update(rng=self.rng.bit_generator.state, python_rng=random.getstate(), torch_rng=torch.get_rng_state())
        if torch.cuda.is_available():
            state["cuda_rng"] = torch.cuda.get_rng_state_all()
        write(os.path.join(self.run_dir, "checkpoint.pt"), state, f"the checkpoint of step {global_step:,}")

    def close(self, global_step: int):
        """Closes the logs. After a signal: a checkpoint of this step if there is none yet, the command that resumes
        the run, and the signal's exit status; else the command that extends the run."""
        self.logger.close()
        saved = checkpoint_step(self.run_dir) == global_step
        if self.signum and not saved:
            self.checkpoint(global_step)
        if self.signum:
            show(f"checkpoint written at step {global_step:,}; resume with: {command(self.run_dir)}")
            raise SystemExit(128 + self.signum)
        if saved:
            extend = command(self.run_dir, 2 * global_step)
            show(f"checkpoint of step {global_step:,} in {self.run_dir}; extend the run with: {extend}")


def run_name_of(args: Args) -> str:
    return f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"


def new_run(args: Args) -> str:
    """Creates runs/{env}__{exp}__{seed}__{time}, suffixed where a run started in the same second has it."""
    name = run_name_of(args)
    for run_name in [name, *(f"{name}-{k}" for k in range(2, 1000))]:
        try:
            os.makedirs(f"runs/{run_name}")
            return f"runs/{run_name}"
        except FileExistsError:
            pass
    require(False, f"runs/{name} and 998 suffixed directories exist already: clean up runs/.")


def name_of(run_dir: str) -> str:
    """The run's name: its path under runs/ (`ALE/Pong-v5__...` for an ALE id), or its folder's name elsewhere."""
    name = os.path.relpath(run_dir, "runs")
    return os.path.basename(os.path.abspath(run_dir)) if name.startswith("..") else name


def run_dir_of(resume: str) -> str:
    """--resume's run directory: the one given, or the one that holds the checkpoint given, wherever it is."""
    if os.path.isdir(resume):
        return resume
    return os.path.dirname(resume) or "."


def show(line: str, end: str = "\n"):
    """Prints a line, on a terminal over the progress line; a closed output (a `| head`) is dropped, not the run."""
    if sys.stdout.isatty():
        line = "\r\033[K" + line
    try:
        print(line, end=end, flush=True)
    except OSError:  # BrokenPipeError, or EIO from a terminal that is gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


class Logger:
    """TensorBoard (and W&B, with --track) with CleanRL's tags, the progress line, the evaluations and best model."""

    def __init__(self, args: Args, run_dir: str):
        self.args = args
        self.run_dir = run_dir
        self.recent_returns = deque(maxlen=20)  # the progress line's mean return
        self.best = {"value": -np.inf, "step": 0}  # the best evaluation so far
        self.wandb_id = None  # the W&B run, which a resume continues
        self.first_env_episodes = 0  # the episodes the first env finished: a resumed run's videos go on from there

    def open(self, global_step: int, device):
        """The log, from this step on: a resumed run drops what the old one logged after its checkpoint."""
        self.start_time = time.time()
        self.start_step = global_step
        self.shown = self.start_time  # when the last progress line was printed
        if self.args.track:  # before the writer, whose scalars W&B then gets too
            import wandb

            self.wandb = wandb.init(
                project=self.args.wandb_project_name,
                entity=self.args.wandb_entity,
                sync_tensorboard=True,
                config=asdict(self.args),
                name=name_of(self.run_dir),
                save_code=True,
                id=self.wandb_id,  # None: a new run; a resumed run's: that run, continued
                resume="allow",
            )
            self.wandb_id = self.wandb.id
        self.writer = SummaryWriter(self.run_dir, purge_step=global_step + 1 if global_step else None)
        resumed = f", resumed at step {global_step:,}" if global_step else ""
        if not global_step:  # the flags, as a table in the TEXT tab (a resumed run has it)
            rows = "\n".join(f"|{name}|{value}|" for name, value in asdict(self.args).items())
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + rows)
        logdir = os.path.relpath(os.path.dirname(os.path.abspath(self.run_dir)))  # the folder that holds the run
        show(f"{SCRIPT}: run {self.run_dir} on {device}{resumed}: tensorboard --logdir {logdir}")

    def episodes(self, infos: dict, global_step: int):
        """Each training episode that ended on this step."""
        if "episode" not in infos:
            return
        self.first_env_episodes += int(infos["_episode"][0])
        for i in np.flatnonzero(infos["_episode"]):
            self.writer.add_scalar("charts/episodic_return", infos["episode"]["r"][i], global_step)
            self.writer.add_scalar("charts/episodic_length", infos["episode"]["l"][i], global_step)
            self.recent_returns.append(float(infos["episode"]["r"][i]))

    def step(self, global_step: int, epsilon: float, loss, q_values):
        """Every 100 steps CleanRL's scalars; the progress line every 0.1% on a terminal, every 10% into a file."""
        if not crossings(global_step, self.args.num_envs, 100):
            return
        self.writer.add_scalar("charts/SPS", self.sps(global_step), global_step)
        self.writer.add_scalar("charts/epsilon", epsilon, global_step)
        if loss is not None:
            td_loss = loss.item()
            q_mean = q_values.mean().item()
            if not math.isfinite(td_loss + q_mean):  # diverged: stopped, the last checkpoint kept
                diverged(self, global_step, "the TD loss and mean Q-value", f"{td_loss}, {q_mean}")
            self.writer.add_scalar("losses/td_loss", td_loss, global_step)
            self.writer.add_scalar("losses/q_values", q_mean, global_step)
        total = self.args.total_timesteps
        parts = 1000 if sys.stdout.isatty() else 10
        next_part = parts * global_step // total > parts * (global_step - 100) // total
        late = not sys.stdout.isatty() and time.time() - self.shown >= 300  # a log file: every 10%, or 5 minutes
        if global_step < total and (next_part or late):
            self.progress(global_step, final=False)  # the 100% line is the last one

    def sps(self, global_step: int) -> float:
        return (global_step - self.start_step) / max(time.time() - self.start_time, 1e-9)

    def progress(self, global_step: int, final: bool):
        total = self.args.total_timesteps
        mean = f"{np.mean(self.recent_returns):9.2f}" if self.recent_returns else "        -"
        minutes, seconds = divmod(round((total - global_step) / max(self.sps(global_step), 1e-9)), 60)
        eta = f"{minutes // 60:02d}:{minutes % 60:02d}:{seconds:02d}"
        width = len(f"{total:,}")  # the step right-aligned: the columns stay put
        line = f"step {global_step:>{width},}/{total:,} {100 * global_step / total:5.1f}%"
        line += f" | {self.sps(global_step):6,.0f} SPS | mean return (last 20) {mean} | ETA {eta}"
        end = "\n"
        if sys.stdout.isatty() and not final:
            end = ""  # redrawn in place
        show(line, end)
        self.shown = time.time()

    def evaluate(self, q_network, global_step: int):
        """Every `eval_frequency` steps and at the last step: the means under eval/, and the best model saved."""
        if not due(self.args, global_step, self.args.eval_frequency):
            return
        _, means = evaluate(q_network, self.args, name_of(self.run_dir))
        for tag, value in means.items():
            self.writer.add_scalar(f"eval/{tag}", value, global_step)
        if means["episodic_return"] > self.best["value"]:
            self.best = {"value": means["episodic_return"], "step": global_step}
            path = os.path.join(self.run_dir, f"{self.args.exp_name}_best.pt")
            best = {**model_of(q_network, self.args, global_step), "best": self.best}
            write(path, best, f"the best model (step {global_step:,})")

    def close(self):
        self.writer.close()
        if self.args.track:
            self.wandb.finish()


def diverged(logger, global_step: int, what: str, value: str):
    """Stops a run whose learning diverged, its logs written out, with the flag to lower (a resume keeps it)."""
    logger.close()
    step = checkpoint_step(logger.run_dir)
    kept = "no checkpoint of it was written"
    if step is not None:
        kept = f"its checkpoint of step {step:,}, the last with finite weights, is kept"
    lower = f"start a new run with a lower --learning-rate (this one's: {logger.args.learning_rate:g})"
    require(False, f"{what} at step {global_step:,} are {value}: the run diverged; {lower}; {kept}.")


def model_of(q_network, args: Args, global_step: int) -> dict:
    return dict(args=asdict(args), part1=PART1, global_step=global_step, q_network=q_network.state_dict())


def save_model(q_network, run, global_step: int):
    """CleanRL's final evaluation, logged at steps 0, 1, ... (unless --eval-frequency made one), then the network. A
    run is complete once the model of its last step is written: stopped before, its resume does both."""
    args = run.args
    if not args.eval_frequency:
        returns, _ = evaluate(q_network, args, name_of(run.run_dir))
        for idx, episodic_return in enumerate(returns):
            run.logger.writer.add_scalar("eval/episodic_return", episodic_return, idx)
    path = os.path.join(run.run_dir, f"{args.exp_name}.pt")
    write(path, model_of(q_network, args, global_step), "the model")
    show(f"model saved to {path}")


class VideoRecorder(gym.Wrapper):
    """Episodes 0, 1, 8, 27, ..., 1000, 2000, ... to H.264 MP4 files, which browsers and W&B play: PyAV streams each
    frame to the file (gymnasium's RecordVideo holds an episode's frames in memory). With --track, W&B gets each."""

    def __init__(self, env, folder: str):
        super().__init__(env)
        self.folder = folder
        self.video_episode = -1  # the episode being played
        self.video = None  # the file being written, while an episode is recorded

    def reset(self, **kwargs):
        result = self.env.reset(**kwargs)
        self.close_video()
        self.video_episode += 1
        k = self.video_episode
        if k < 1000 and round(k ** (1 / 3)) ** 3 == k or k % 1000 == 0:
            os.makedirs(self.folder, exist_ok=True)
            self.path = os.path.join(self.folder, f"episode-{k}.mp4")
            self.video = av.open(self.path, "w")
            self.stream = self.video.add_stream("libx264", rate=self.env.metadata.get("render_fps") or 30)
            height, width = self.env.render().shape[:2]
            self.stream.width = width + width % 2  # H.264 takes even sizes: an odd one gets a black column
            self.stream.height = height + height % 2
            self.stream.pix_fmt = "yuv420p"  # the one that every player decodes
        return self.record(result)

    def step(self, action):
        return self.record(self.env.step(action))

    def record(self, result):
        if self.video is not None:
            frame = self.env.render()
            frame = np.pad(
                frame, ((0, self.stream.height - len(frame)), (0, self.stream.width - len(frame[0])), (0, 0))
            )
            self.video.mux(self.stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        return result

    def close_video(self):
        if self.video is not None:
            self.video.mux(self.stream.encode())  # the frames the encoder still holds
            self.video.close()
            self.video = None
            wandb = sys.modules.get("wandb")
            if wandb is not None and wandb.run is not None:  # --track: the run's videos are in W&B too
                wandb.log({"videos": wandb.Video(self.path, format="mp4")}, commit=False)

    def close(self):
        self.close_video()
        super().close()


def ignore_full_disk(hook):
    """A thread meeting a full disk (TensorBoard's writer) is quiet: the main thread's next write says it."""
    if not (issubclass(hook.exc_type, OSError) and hook.exc_value.errno in (errno.ENOSPC, errno.EDQUOT)):
        threading.__excepthook__(hook)


if __name__ == "__main__":
    threading.excepthook = ignore_full_disk
    if sys.stdout is None:  # started with its output closed (`>&-`): what it prints goes nowhere
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (open while the script runs)
    args = parse_args()
    try:
        main(args)
    except MemoryError as error:  # a memory larger than the machine's, which NumPy cannot even reserve
        require(False, f"--buffer-size {args.buffer_size:,} needs more memory than there is ({error}): lower it.")
