# DQN for vector observations (CartPole-v1, Acrobot-v1, ...) in one file.
# Mnih et al. 2015: experience replay, a TD target from a target network, ε-greedy acting.
# The Polyak variant: after every gradient step the target network moves a fraction τ of
# the way to the online one, θ⁻ ← τθ + (1−τ)θ⁻ (Lillicrap et al. 2016), instead of a copy
# every N steps: a low-pass filter on the weights.
#
# Part 1, to the end of `main`, is DQN: flags, network, replay memory, the
# algorithm's steps, and `main` with the loop. Part 2 is run support (checks,
# checkpoints, interrupts, logging, video), the same in the three scripts.
# README.md explains the algorithm and the logs.
import itertools
import os
import random
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

SCRIPT = os.path.basename(__file__)
NETWORK = "mlp"  # saved with each model: a model of another network is refused


@dataclass
class Args:
    exp_name: str = SCRIPT[: -len(".py")]  # the experiment's name, in the run's
    seed: int = 1  # the seed of python, numpy, torch and the environments
    torch_deterministic: bool = True  # if toggled, cudnn picks deterministic algorithms
    cuda: bool = True  # if toggled, runs on the GPU when there is one
    torch_threads: int = 1  # torch's CPU threads (0: torch's choice)
    track: bool = False  # if toggled, logs to Weights & Biases too
    wandb_project_name: str = "cleanRL"  # the W&B project
    wandb_entity: str | None = None  # the W&B team (None: yours)
    capture_video: bool = False  # if toggled, records episodes to `videos/{run}/`
    save_model: bool = False  # if toggled, saves the network at the end
    eval_episodes: int = 10  # the episodes of an evaluation
    eval_frequency: int = 0  # the steps between evaluations (0: none)
    eval_epsilon: float | None = None  # the epsilon of evaluations (None: end_e)
    eval_only: bool = False  # if toggled, evaluates `--model-path` only
    model_path: str = ""  # a model that `--save-model` saved, or a checkpoint
    checkpoint_frequency: int = 50000  # the steps between checkpoints (0: none)
    checkpoint_buffer: bool = True  # if toggled, checkpoints hold the replay memory
    resume: str = ""  # a checkpoint, or its run directory, to go on with

    # Algorithm specific arguments
    env_id: str = "CartPole-v1"  # the environment's id
    total_timesteps: int = 500000  # the env steps of the run, all envs together
    learning_rate: float = 2.5e-4  # Adam's learning rate
    num_envs: int = 1  # the environments stepped together
    buffer_size: int = 10000  # the transitions the replay memory holds
    gamma: float = 0.99  # the discount factor
    tau: float = 0.05  # the target's update rate, after each gradient step
    batch_size: int = 128  # the transitions in a minibatch
    start_e: float = 1.0  # epsilon at the start
    end_e: float = 0.05  # epsilon at the end of its schedule
    exploration_fraction: float = 0.5  # the fraction of the run epsilon falls over
    double_dqn: bool = False  # if toggled, Double DQN (van Hasselt et al. 2016)
    learning_starts: int = 10000  # the step at which learning starts
    train_frequency: int = 10  # the steps between gradient steps
    hidden_sizes: tuple[int, ...] = (120, 84)  # the widths of the hidden layers


# ---------------- the network
class QNetwork(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, hidden_sizes: tuple[int, ...]):
        super().__init__()
        layers = []
        in_size = obs_dim
        for size in hidden_sizes:
            layers.append(nn.Linear(in_size, size))
            layers.append(nn.ReLU())
            in_size = size
        layers.append(nn.Linear(in_size, n_actions))
        self.layers = nn.Sequential(*layers)

    def forward(self, x):
        return self.layers(x)


# ---------------- the replay memory
class ReplayBuffer:
    """A ring of the last `capacity` transitions; the oldest is overwritten first."""

    def __init__(self, capacity: int, obs_shape: tuple, device: torch.device):
        self.capacity = capacity
        self.device = device
        self.pos = 0  # where the next transition goes
        self.count = 0  # how many are stored
        # float32 whatever the env gives, as the network takes it
        self.obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.dones = np.zeros(capacity, dtype=np.float32)

    @staticmethod
    def bytes_per_entry(obs_shape: tuple) -> int:  # obs, next_obs, action, reward, done
        return 2 * 4 * int(np.prod(obs_shape)) + 8 + 4 + 4

    def add(self, obs, actions, rewards, next_obs, dones, autoreset):
        """One vector step: each env's transition, but where autoreset[i] (see main)."""
        for i in np.flatnonzero(~autoreset):
            self.obs[self.pos] = obs[i]
            self.actions[self.pos] = actions[i]
            self.rewards[self.pos] = rewards[i]
            self.next_obs[self.pos] = next_obs[i]
            self.dones[self.pos] = dones[i]
            self.pos = (self.pos + 1) % self.capacity
            self.count = min(self.count + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator):
        indices = rng.integers(0, self.count, size=batch_size)
        obs = torch.from_numpy(self.obs[indices]).to(self.device)
        actions = torch.from_numpy(self.actions[indices]).to(self.device)
        rewards = torch.from_numpy(self.rewards[indices]).to(self.device)
        next_obs = torch.from_numpy(self.next_obs[indices]).to(self.device)
        dones = torch.from_numpy(self.dones[indices]).to(self.device)
        return obs, actions, rewards, next_obs, dones


# ---------------- the algorithm's steps
def linear_schedule(start_e: float, end_e: float, duration: float, t: int):
    return max(start_e + (end_e - start_e) * t / duration, end_e)


def select_actions(q_network, obs, epsilon: float, n_actions: int, rng, device):
    """ε-greedy: a random action with probability ε, else argmax_a Q(obs, a)."""
    explore = rng.random(len(obs)) < epsilon
    if explore.all():  # while ε is high, most steps need no forward
        return rng.integers(n_actions, size=len(obs))
    obs = torch.as_tensor(obs, dtype=torch.float32, device=device)
    with torch.no_grad():
        actions = q_network(obs).argmax(dim=1).cpu().numpy()
    if explore.any():
        actions[explore] = rng.integers(n_actions, size=explore.sum())
    return actions


def td_update(q_network, target_network, optimizer, batch, gamma, double_dqn):
    obs, actions, rewards, next_obs, dones = batch
    # The TD target is a fixed label: no gradient flows into it.
    with torch.no_grad():
        next_q_values = target_network(next_obs)
        if double_dqn:
            # Double DQN: θ picks the next action, θ⁻ values it.
            next_actions = q_network(next_obs).argmax(dim=1, keepdim=True)
            next_values = next_q_values.gather(1, next_actions).squeeze(1)
        else:
            next_values = next_q_values.max(dim=1).values
        td_target = rewards + gamma * next_values * (1 - dones)
    q_values = q_network(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
    loss = F.mse_loss(q_values, td_target)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    # tensors: reading them waits for the device, so only logging does
    return loss.detach(), q_values.detach()


@torch.no_grad()
def update_target(target_network, q_network, tau: float):
    """θ⁻ ← τθ + (1−τ)θ⁻; τ = 1 copies θ exactly."""
    for target_param, param in zip(target_network.parameters(), q_network.parameters()):
        target_param.lerp_(param, tau)


def crossings(global_step: int, num_envs: int, period: int) -> int:
    """The multiples of `period` passed: periods count env steps."""
    return global_step // period - (global_step - num_envs) // period


def make_env(env_id: str, idx: int, capture_video: bool, run_name: str):
    def thunk():
        if capture_video and idx == 0:
            env = gym.make(env_id, render_mode="rgb_array")
            env = VideoRecorder(env, f"videos/{run_name}")
        else:
            env = gym.make(env_id)
        return gym.wrappers.RecordEpisodeStatistics(env)

    return thunk


def make_envs(args: Args, run_name: str, num_envs: int):
    thunks = [make_env(args.env_id, i, args.capture_video, run_name) for i in range(num_envs)]
    # the loop relies on NEXT_STEP autoreset (see main)
    return gym.vector.SyncVectorEnv(thunks, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)


def check_env(args: Args):
    """Makes the env once, to see that this MLP can learn it; its spaces."""
    env_id = args.env_id
    try:
        env = gym.make(env_id)
    except gym.error.DependencyNotInstalled as e:
        require(False, f"{env_id} needs a package that is not installed: {e}")
    except gym.error.Error as e:
        atari = env_id.startswith("ALE/") or "NoFrameskip" in env_id
        require(not atari, f"{env_id} is an Atari game: use dqn_atari.py for it.")
        ids = "`python -c 'import gymnasium; gymnasium.pprint_registry()'` lists them"
        require(False, f"unknown environment id '{env_id}' ({e}); {ids}.")
    env.close()
    obs_space = env.observation_space
    act_space = env.action_space
    discrete = isinstance(act_space, gym.spaces.Discrete) and act_space.start == 0
    actions = "DQN needs discrete actions (Discrete, starting at 0)"
    require(discrete, f"{env_id} has the action space {act_space}; {actions}.")
    vectors = isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1
    observations = "this MLP needs vectors: use dqn_atari.py for Atari images"
    require(vectors, f"{env_id} has the observation space {obs_space}; {observations}.")
    return obs_space, act_space


@torch.no_grad()
def evaluate(q_network, args: Args, run_name: str):
    """Plays `eval_episodes` episodes on an env of its own: the returns, and the eval/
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
        obs = torch.as_tensor(obs, dtype=torch.float32, device=device)
        q_values = q_network(obs)[0].cpu().numpy()
        if rng.random() < epsilon:
            action = rng.integers(len(q_values), size=1)
        else:
            action = q_values.argmax(keepdims=True)
        obs, rewards, terminations, truncations, infos = envs.step(action)
        episode_estimates.append(float(q_values.max()))
        episode_rewards.append(float(rewards[0]))
        if "episode" in infos:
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
def main(args: Args):
    obs_space, act_space, checkpoint, model = check_and_load(args, check_env, ReplayBuffer)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    rng = np.random.default_rng(args.seed)  # for exploration and minibatches

    q_network = QNetwork(obs_space.shape[0], act_space.n, args.hidden_sizes).to(device)
    if args.eval_only:
        q_network.load_state_dict(model["q_network"])
        returns, _ = evaluate(q_network, args, run_name_of(args))
        return {"q_network": q_network, "eval_returns": returns}
    run_dir = run_dir_of(args.resume) if args.resume else new_run(args)
    envs = make_envs(args, os.path.basename(run_dir), args.num_envs)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True)
    target_network = QNetwork(obs_space.shape[0], act_space.n, args.hidden_sizes).to(device)
    target_network.load_state_dict(q_network.state_dict())
    replay_buffer = ReplayBuffer(args.buffer_size, obs_space.shape, device)

    parts = dict(q_network=q_network, target_network=target_network, optimizer=optimizer, replay_buffer=replay_buffer)
    global_step = 0
    exploration_steps = args.exploration_fraction * args.total_timesteps
    learning_starts = args.learning_starts
    logger = Logger(args, run_dir)  # TensorBoard, progress, evaluations
    if args.resume:
        global_step, exploration_steps, learning_starts = restore(checkpoint, parts, rng, logger, args)
    checkpoint = None  # lets the memory-mapped file go

    with Run(run_dir) as run:  # locked; Ctrl-C: a checkpoint, then exit
        logger.open(global_step, device)
        obs, _ = envs.reset(seed=args.seed + global_step)  # seeded apart on a resume
        autoreset = np.zeros(args.num_envs, dtype=bool)  # the envs this step resets
        loss = None
        q_values = None
        for global_step in range(global_step + args.num_envs, args.total_timesteps + args.num_envs, args.num_envs):
            epsilon = linear_schedule(args.start_e, args.end_e, exploration_steps, global_step)
            actions = select_actions(q_network, obs, epsilon, act_space.n, rng, device)
            next_obs, rewards, terminations, truncations, infos = envs.step(actions)
            # An env whose episode ended on the last step was reset by this
            # one (NEXT_STEP autoreset): its "transition" from the episode's
            # last observation to the new first one never happened and is
            # not stored. A terminated episode ends with done=1; a truncated
            # one's last transition has done=0, so that it bootstraps.
            replay_buffer.add(obs, actions, rewards, next_obs, terminations, autoreset)
            autoreset = terminations | truncations
            # An env that has just ended shows its last observation: the
            # next step resets it and ignores its action.
            obs = next_obs
            logger.episodes(infos, global_step)

            if global_step > learning_starts:
                for _ in range(crossings(global_step, args.num_envs, args.train_frequency)):
                    batch = replay_buffer.sample(args.batch_size, rng)
                    loss, q_values = td_update(q_network, target_network, optimizer, batch, args.gamma, args.double_dqn)
                    update_target(target_network, q_network, args.tau)

            logger.evaluate(q_network, global_step)  # if due
            logger.step(global_step, epsilon, loss, q_values)  # every 100 steps
            if run.signum or due(args, global_step, args.checkpoint_frequency):
                save_checkpoint(run_dir, parts, args, rng, logger, global_step, exploration_steps)
            if run.signum:
                break
    logger.progress(global_step, final=True)
    envs.close()
    if args.save_model and not run.signum:
        save_model(q_network, args, run_dir, logger.writer)
    logger.close()
    run.exit(args, global_step)
    return dict(run_dir=run_dir, **parts)  # for tests and notebooks


# ================================================================ part 2: run support
# The same text in dqn.py, dqn_polyak.py and dqn_atari.py (benchmark/sync_part2.py copies it from dqn.py):
# input checks, loading, checkpoints, interrupts, logging and video. What differs between the scripts
# (SCRIPT, NETWORK, Args, check_env, the replay memory) is defined in part 1; its imports are here.
import errno
import fcntl
import shlex
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import asdict

import cv2
from torch.utils.tensorboard import SummaryWriter


def require(condition, message: str):
    """Unless the condition holds, stops the script with one sentence."""
    if not condition:
        raise SystemExit(f"{SCRIPT}: error: {message}")


CHECKS = [  # (flags, which values are valid given all flags, what a value must be); a flag a script lacks is skipped
    ("total_timesteps num_envs buffer_size train_frequency", lambda v, a: v > 0, "a positive integer"),
    ("target_network_frequency eval_episodes", lambda v, a: v > 0, "a positive integer"),
    ("batch_size", lambda v, a: 0 < v <= a.buffer_size, "in [1, --buffer-size ({buffer_size})]"),
    ("learning_starts", lambda v, a: v >= a.batch_size, "at least --batch-size ({batch_size})"),
    ("checkpoint_frequency eval_frequency torch_threads", lambda v, a: v >= 0, "0 or more"),
    ("learning_rate", lambda v, a: 0 < v < float("inf"), "a positive number"),  # nan fails it too
    ("seed", lambda v, a: 0 <= v < 2**32, "in [0, 2**32 - 1]"),  # numpy's legacy seeding takes no more
    ("exp_name", lambda v, a: v not in ("", ".", "..") and "/" not in v and "\0" not in v, "a file name (no '/')"),
    ("hidden_sizes", lambda v, a: len(v) > 0 and min(v) > 0, "one or more positive integers"),
    ("exploration_fraction tau", lambda v, a: 0 < v <= 1, "in (0, 1]"),
    ("gamma start_e end_e eval_epsilon", lambda v, a: v is None or 0 <= v <= 1, "in [0, 1]"),
]
# A resume takes RUN_FLAGS from the command line (bf16: dqn_atari.py's), the others from the checkpoint: fixed
# but for CHANGEABLE (--total-timesteps may be raised, W&B turned on or off).
RUN_FLAGS = {"cuda", "torch_threads", "bf16", "capture_video", "save_model", "eval_only", "model_path", "resume"}
RUN_FLAGS |= {"checkpoint_frequency", "checkpoint_buffer", "torch_deterministic"}
CHANGEABLE = {"total_timesteps", "eval_frequency", "eval_episodes", "eval_epsilon"}
CHANGEABLE |= {"track", "wandb_project_name", "wandb_entity"}
MODEL_FLAGS = {"env_id", "hidden_sizes"}  # a model is evaluated on its env and network (hidden_sizes: the MLP's)


def check_and_load(args: Args, check_env, memory_class):
    """One sentence for a bad input, before anything is made; the env's spaces, the checkpoint and the model."""
    values = asdict(args)
    for names, valid, phrase in CHECKS:
        for name in [name for name in names.split() if name in values]:
            message = f"--{name.replace('_', '-')} must be {phrase.format(**values)}, got {values[name]!r}."
            require(valid(values[name], args), message)
    require(args.model_path or not args.eval_only, "--eval-only needs --model-path, a model saved by --save-model.")
    if args.track:
        try:
            import wandb  # noqa: F401 (only --track needs it)
        except ImportError:
            require(False, "--track logs to Weights & Biases, which is not installed: pip install wandb")
    checkpoint = None
    model = None
    if args.eval_only:
        model = load(args.model_path, "--model-path", "model", "network", NETWORK)
        check_same(args, model, MODEL_FLAGS, "the model's", "a model is evaluated where it was trained")
    elif args.resume:
        checkpoint = load(args.resume, "--resume", "checkpoint", "script", SCRIPT)
        fixed = checkpoint["args"].keys() - RUN_FLAGS - CHANGEABLE
        check_same(args, checkpoint, fixed, "the checkpoint's", "a resumed run keeps its algorithm and shapes")
        run_dir = run_dir_of(args.resume)
        take_lock(run_dir).close()  # refused now if another process trains the run
        step = checkpoint["global_step"]
        if step >= args.total_timesteps:  # nothing to train: the run is left as it is
            show(f"{run_dir} is complete at step {step:,}; extend it with: {command(run_dir, 2 * step)}")
            raise SystemExit(0)
    else:
        too_long = len(run_name_of(args).encode()) + 4 > 255  # a file name's limit, with room for a -999 suffix
        require(not too_long, "--exp-name is too long: the run directory's name would pass 255 bytes.")
    obs_space, act_space = check_env(args)
    if not args.eval_only:
        check_memory(args.buffer_size, memory_class.bytes_per_entry(obs_space.shape))
    return obs_space, act_space, checkpoint, model


def check_same(args: Args, saved: dict, names: set, whose: str, why: str):
    for name in sorted(names & saved["args"].keys()):
        value = getattr(args, name)
        same = value == saved["args"][name]
        option = "--" + name.replace("_", "-")
        require(same, f"{option} {value} differs from {whose} {saved['args'][name]}: {why} (leave the flag out).")


def check_memory(buffer_size: int, bytes_per_entry: int):
    """Refuses a replay memory that the machine cannot hold now (on Linux), rather than failing later."""
    if not os.path.exists("/proc/meminfo"):
        return
    with open("/proc/meminfo") as f:
        available = [int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:")][0]
    need = buffer_size * bytes_per_entry  # and about 1 GB for torch, the envs and the batches
    fits = max(int((available - 1.5e9) / bytes_per_entry), 0)
    memory = f"{need / 1e9:.1f} GB of replay memory (+1 GB), but {available / 1e9:.1f} GB are available"
    lower = f"lower --buffer-size (e.g. --buffer-size {fits})"
    require(need + 1e9 <= available, f"--buffer-size {buffer_size:,} needs {memory}: {lower}.")


def load(path: str, flag: str, what: str, key: str, expected: str) -> dict:
    """A checkpoint or a model (a run directory: its checkpoint) whose `key` is `expected`, or one sentence."""
    if os.path.isdir(path):
        path = os.path.join(path, "checkpoint.pt")
    require(os.path.exists(path), f"{flag} {path} does not exist.")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:
        saved = None
    require(saved is not None, f"{flag} {path} is not a readable {what} file (truncated, corrupted or not torch's).")
    keys = {"script", "network", "args", "q_network"}
    require(isinstance(saved, dict) and keys <= saved.keys(), f"{flag} {path} is not a {what} saved by {SCRIPT}.")
    require(saved[key] == expected, f"{flag} {path} is a {what} saved by {saved['script']}: use that script.")
    return saved


def parse_args(argv=None) -> Args:
    """The command line, with the checkpoint's flags as defaults (but RUN_FLAGS), or the model's MODEL_FLAGS."""
    args = tyro.cli(Args, args=argv)
    if args.eval_only and args.model_path:
        saved = load(args.model_path, "--model-path", "model", "network", NETWORK)["args"]
        typed = asdict(args).keys() - MODEL_FLAGS
    elif args.resume and not args.eval_only:
        saved = load(args.resume, "--resume", "checkpoint", "script", SCRIPT)["args"]
        typed = RUN_FLAGS & asdict(args).keys()
    else:
        return args
    defaults = {**saved, **{name: getattr(args, name) for name in typed}}
    return tyro.cli(Args, args=argv, default=Args(**defaults))


def save_checkpoint(run_dir: str, parts: dict, args: Args, rng, logger, global_step: int, exploration_steps: float):
    """Everything a resume needs to go on exactly where this step left off."""
    memory = parts["replay_buffer"]
    state = {name: part.state_dict() for name, part in parts.items() if part is not memory}
    if args.checkpoint_buffer:  # its arrays as tensors that share their memory: saved without a copy
        arrays = {name: torch.from_numpy(a) for name, a in vars(memory).items() if isinstance(a, np.ndarray)}
        state["replay_buffer"] = {"pos": memory.pos, "count": memory.count, **arrays}
    state.update(script=SCRIPT, network=NETWORK, args=asdict(args), global_step=global_step)
    state.update(exploration_steps=exploration_steps, recent_returns=list(logger.recent_returns), best=logger.best)
    state.update(rng=rng.bit_generator.state, python_rng=random.getstate(), torch_rng=torch.get_rng_state())
    state.update(wandb_id=logger.wandb_id)
    if torch.cuda.is_available():
        state["cuda_rng"] = torch.cuda.get_rng_state_all()
    write(os.path.join(run_dir, "checkpoint.pt"), state, f"the checkpoint of step {global_step:,}")


def due(args: Args, global_step: int, every: int) -> bool:
    """Every `every` steps (0: never) and at the last step: checkpoints and evaluations."""
    if not every:
        return False
    return global_step >= args.total_timesteps or crossings(global_step, args.num_envs, every) > 0


def restore(checkpoint: dict, parts: dict, rng, logger, args: Args):
    """Puts a checkpoint back; returns the step, the ε schedule's length and the step at which learning starts."""
    memory = parts["replay_buffer"]
    for name, part in parts.items():
        if part is not memory:
            part.load_state_dict(checkpoint[name])
    for name, value in checkpoint.get("replay_buffer", {}).items():  # a memory that was not saved is refilled
        if isinstance(value, torch.Tensor):
            np.copyto(getattr(memory, name), value.numpy())
        else:
            setattr(memory, name, value)
    rng.bit_generator.state = checkpoint["rng"]
    random.setstate(checkpoint["python_rng"])
    torch.set_rng_state(checkpoint["torch_rng"])
    if "cuda_rng" in checkpoint and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(checkpoint["cuda_rng"])
    logger.recent_returns.extend(checkpoint["recent_returns"])
    logger.best = checkpoint["best"]
    logger.wandb_id = checkpoint.get("wandb_id")
    learning_starts = args.learning_starts
    if "replay_buffer" not in checkpoint:
        learning_starts += checkpoint["global_step"]
        show(f"the checkpoint holds no replay memory: it is refilled, and learning resumes at step {learning_starts:,}")
    return checkpoint["global_step"], checkpoint["exploration_steps"], learning_starts


def write(path: str, state: dict, what: str):
    """Atomic: a crash leaves the old file or the new one, never half. A full disk stops the run with a sentence."""
    try:
        with open(f"{path}.tmp", "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(f"{path}.tmp", path)
    except (OSError, RuntimeError) as error:
        cause = error.__context__ if isinstance(error, RuntimeError) else error  # torch.save wraps the OSError
        if not isinstance(cause, OSError):
            raise
        if os.path.exists(f"{path}.tmp"):
            os.remove(f"{path}.tmp")
        run_dir = os.path.dirname(path)
        intact = "no checkpoint of this run exists"
        if os.path.exists(f"{run_dir}/checkpoint.pt"):
            step = torch.load(f"{run_dir}/checkpoint.pt", weights_only=True, mmap=True)["global_step"]
            intact = f"the checkpoint of step {step:,} is intact; make room, then resume with: {command(run_dir)}"
        require(False, f"could not write {what} to {path} ({cause.strerror}): {intact}.")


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
    """While a run trains: its directory locked; Ctrl-C, SIGTERM or SIGHUP (a closed terminal) checkpoints after
    the step and exits, a second one at once. Leaving the block unlocks and puts the handlers from before back."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    signum = 0

    def __init__(self, run_dir: str):
        self.run_dir = run_dir

    def __enter__(self):
        self.lock = take_lock(self.run_dir)
        if os.path.exists(os.path.join(self.run_dir, "checkpoint.pt.tmp")):  # a write that was killed
            os.remove(os.path.join(self.run_dir, "checkpoint.pt.tmp"))
        self.previous = {sig: signal.signal(sig, self.handle) for sig in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # None: not set from Python
        self.lock.close()

    def handle(self, signum, frame):
        if self.signum:
            os._exit(128 + signum)
        self.signum = signum
        show(f"\n{signal.Signals(signum).name}: checkpointing after this step (again to quit at once)")

    def exit(self, args: Args, global_step: int):
        """The run's last line: the command that resumes it (then the signal's exit status), or that extends it."""
        if self.signum:
            show(f"checkpoint written at step {global_step:,}; resume with: {command(self.run_dir)}")
            raise SystemExit(128 + self.signum)
        if args.checkpoint_frequency:
            extend = command(self.run_dir, 2 * args.total_timesteps)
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

    def open(self, global_step: int, device):
        """The log, from this step on: a resumed run drops what the old one logged after its checkpoint."""
        self.start_time = time.time()
        self.start_step = global_step
        if self.args.track:  # before the writer, whose scalars W&B then gets too
            import wandb

            self.wandb = wandb.init(
                project=self.args.wandb_project_name,
                entity=self.args.wandb_entity,
                sync_tensorboard=True,
                config=asdict(self.args),
                name=os.path.basename(self.run_dir),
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
        logdir = os.path.dirname(os.path.normpath(self.run_dir)) or ".."  # the folder that holds the run
        show(f"{SCRIPT}: run {self.run_dir} on {device}{resumed}: tensorboard --logdir {logdir}")

    def episodes(self, infos: dict, global_step: int):
        """Each training episode that ended on this step."""
        if "episode" not in infos:
            return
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
            self.writer.add_scalar("losses/td_loss", loss.item(), global_step)
            self.writer.add_scalar("losses/q_values", q_values.mean().item(), global_step)
        total = self.args.total_timesteps
        parts = 1000 if sys.stdout.isatty() else 10
        if global_step < total and parts * global_step // total > parts * (global_step - 100) // total:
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

    def evaluate(self, q_network, global_step: int):
        """Every `eval_frequency` steps and at the last step: the means under eval/, and the best model saved."""
        if not due(self.args, global_step, self.args.eval_frequency):
            return
        _, means = evaluate(q_network, self.args, os.path.basename(self.run_dir))
        for tag, value in means.items():
            self.writer.add_scalar(f"eval/{tag}", value, global_step)
        if means["episodic_return"] > self.best["value"]:
            self.best = {"value": means["episodic_return"], "step": global_step}
            path = os.path.join(self.run_dir, f"{self.args.exp_name}_best.pt")
            write(path, {**model_of(q_network, self.args), "best": self.best}, f"the best model (step {global_step:,})")

    def close(self):
        self.writer.close()
        if self.args.track:
            self.wandb.finish()


def model_of(q_network, args: Args) -> dict:
    return dict(script=SCRIPT, network=NETWORK, args=asdict(args), q_network=q_network.state_dict())


def save_model(q_network, args: Args, run_dir: str, writer: SummaryWriter):
    """The network, then CleanRL's final evaluation at steps 0, 1, ... (unless --eval-frequency made one)."""
    path = os.path.join(run_dir, f"{args.exp_name}.pt")
    write(path, model_of(q_network, args), "the model")
    show(f"model saved to {path}")
    if not args.eval_frequency:
        returns, _ = evaluate(q_network, args, os.path.basename(run_dir))
        for idx, episodic_return in enumerate(returns):
            writer.add_scalar("eval/episodic_return", episodic_return, idx)


class VideoRecorder(gym.Wrapper):
    """Episodes 0, 1, 8, 27, ..., 1000, 2000, ... to MP4 files with OpenCV, as RecordVideo does with moviepy."""

    def __init__(self, env, folder: str):
        super().__init__(env)
        self.folder = folder
        self.episode = -1
        self.video = None

    def reset(self, **kwargs):
        result = self.env.reset(**kwargs)
        self.close_video()
        self.episode += 1
        k = self.episode
        if k < 1000 and round(k ** (1 / 3)) ** 3 == k or k % 1000 == 0:
            os.makedirs(self.folder, exist_ok=True)
            path = os.path.join(self.folder, f"episode-{k}.mp4")
            fps = self.env.metadata.get("render_fps") or 30
            height, width = self.env.render().shape[:2]
            self.video = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        return self.record(result)

    def step(self, action):
        return self.record(self.env.step(action))

    def record(self, result):
        if self.video is not None:
            self.video.write(self.env.render()[..., ::-1])  # OpenCV takes BGR
        return result

    def close_video(self):
        if self.video is not None:
            self.video.release()
            self.video = None

    def close(self):
        self.close_video()
        super().close()


def ignore_full_disk(hook):
    """A thread meeting a full disk (TensorBoard's writer) is quiet: the main thread's next write says it."""
    if not (issubclass(hook.exc_type, OSError) and hook.exc_value.errno in (errno.ENOSPC, errno.EDQUOT)):
        threading.__excepthook__(hook)


if __name__ == "__main__":
    threading.excepthook = ignore_full_disk
    try:
        main(parse_args())
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        require(False, f"could not write the TensorBoard log ({e.strerror}): make room, then resume with --resume RUN.")
