# DQN for vector observations (CartPole-v1, Acrobot-v1, MountainCar-v0, ...), one file.
# Mnih et al. 2015: experience replay, a TD target from a separate target network, ε-greedy.
# The target network is a hard copy of the online network every `target_network_frequency` steps.
# Run `python dqn.py --help` for the flags; README.md explains the algorithm and the logs.
import os
import random
import signal
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass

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
NETWORK = "mlp"  # saved with each model, so a model of another script's network is refused


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run directory's name)"""
    seed: int = 1
    """seed of the experiment (python, numpy, torch and the environments)"""
    torch_deterministic: bool = True
    """if toggled, sets `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda is used when available"""
    torch_threads: int = 1
    """CPU threads for torch; at this network size one thread is fastest (0 keeps torch's default)"""
    capture_video: bool = False
    """if toggled, records videos of the first environment's episodes to `videos/{run}/`"""
    save_model: bool = False
    """if toggled, saves the model to `runs/{run}/{exp_name}.pt` and then evaluates it"""
    eval_episodes: int = 10
    """the number of episodes the saved model is evaluated for (at ε = end_e)"""
    eval_only: bool = False
    """if toggled, trains nothing: evaluates the model at `--model-path`"""
    model_path: str = ""
    """a model saved by `--save-model` (or a checkpoint), for `--eval-only`"""
    checkpoint_frequency: int = 50000
    """the environment steps between checkpoints to `runs/{run}/checkpoint.pt`, also written at the end (0: none)"""
    checkpoint_buffer: bool = True
    """if toggled, checkpoints hold the replay memory too, so a resumed run does not restart with an empty one"""
    resume: str = ""
    """a checkpoint, or its run directory, to continue: same run directory, counters, schedule and logs"""

    # Algorithm specific arguments
    env_id: str = "CartPole-v1"
    """the id of the environment"""
    total_timesteps: int = 500000
    """total environment steps of the experiment (summed over all environments)"""
    learning_rate: float = 2.5e-4
    """the learning rate of the optimizer (Adam)"""
    num_envs: int = 1
    """the number of parallel environments"""
    buffer_size: int = 10000
    """the replay memory size, in transitions"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 1.0
    """the target network update rate: θ⁻ ← τθ + (1−τ)θ⁻ (1 is a hard copy)"""
    target_network_frequency: int = 500
    """the environment steps between target network updates"""
    batch_size: int = 128
    """the minibatch size of each gradient step, sampled uniformly from the replay memory"""
    start_e: float = 1.0
    """the starting epsilon for exploration"""
    end_e: float = 0.05
    """the final epsilon for exploration"""
    exploration_fraction: float = 0.5
    """the fraction of `total_timesteps` over which epsilon goes from start_e to end_e"""
    learning_starts: int = 10000
    """the environment step at which learning starts"""
    train_frequency: int = 10
    """the environment steps between gradient steps"""
    hidden_sizes: tuple[int, ...] = (120, 84)
    """the sizes of the Q-network's hidden layers"""


# ---------------------------------------------------------------- input checks (before any allocation)
def fail(message: str):
    raise SystemExit(f"{SCRIPT}: error: {message}")


def check_args(args: Args):
    if args.checkpoint_frequency < 0:
        fail(f"--checkpoint-frequency must be 0 (no checkpoints) or more, got {args.checkpoint_frequency}.")
    positive = ["total_timesteps", "num_envs", "buffer_size", "batch_size", "target_network_frequency",
                "train_frequency", "eval_episodes"]
    for name in positive:
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}.")
    if not 0 < args.learning_rate < float("inf"):  # written so that nan fails too
        fail(f"--learning-rate must be a positive number, got {args.learning_rate}.")
    if not 0 <= args.seed < 2**32:  # numpy's legacy seeding takes no more
        fail(f"--seed must be in [0, 2**32 - 1], got {args.seed}.")
    if not args.hidden_sizes or min(args.hidden_sizes) <= 0:
        fail(f"--hidden-sizes must be one or more positive integers, got {args.hidden_sizes}.")
    if args.torch_threads < 0:
        fail(f"--torch-threads must be 0 (torch's default) or more, got {args.torch_threads}.")
    if args.batch_size > args.buffer_size:
        fail(f"--batch-size ({args.batch_size}) must not exceed --buffer-size ({args.buffer_size}).")
    if args.learning_starts < args.batch_size:
        fail(f"--learning-starts ({args.learning_starts}) must be at least --batch-size ({args.batch_size}), "
             "so that the first minibatch can be sampled.")
    if not 0 < args.exploration_fraction <= 1:
        fail(f"--exploration-fraction must be in (0, 1], got {args.exploration_fraction}.")
    if not 0 <= args.gamma <= 1:
        fail(f"--gamma must be in [0, 1], got {args.gamma}.")
    if not 0 < args.tau <= 1:
        fail(f"--tau must be in (0, 1], got {args.tau}.")
    for name in ("start_e", "end_e"):
        if not 0 <= getattr(args, name) <= 1:
            fail(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}.")
    if args.eval_only and not args.model_path:
        fail("--eval-only needs --model-path PATH, a model saved by --save-model.")


def check_env(env_id: str, capture_video: bool):
    """Make the environment once to see that DQN on an MLP can run it; returns its spaces."""
    try:
        env = gym.make(env_id, **({"render_mode": "rgb_array"} if capture_video else {}))
        if capture_video:
            env.reset(seed=0)
            env.render()
    except gym.error.DependencyNotInstalled as e:
        fail(f"{env_id} needs a package that is not installed: {e}")
    except gym.error.Error as e:
        if env_id.startswith("ALE/") or "NoFrameskip" in env_id:
            fail(f"{env_id} is an Atari game: use dqn_atari.py for it.")
        fail(f"unknown environment id '{env_id}' ({e}); "
             "`python -c 'import gymnasium; gymnasium.pprint_registry()'` lists the ids.")
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    if not isinstance(act_space, gym.spaces.Discrete):
        fail(f"{env_id} has a {type(act_space).__name__} action space; DQN needs discrete actions "
             "(pick an environment with a Discrete action space).")
    if act_space.start != 0:
        fail(f"{env_id}'s actions start at {act_space.start}; this script needs Discrete actions starting at 0.")
    if isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 3:
        fail(f"{env_id} has image observations {obs_space.shape}: use dqn_atari.py for it.")
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
        fail(f"{env_id}'s observation space {obs_space} is not a vector (a 1-D Box), which this MLP needs.")
    return obs_space, act_space


def check_memory(args: Args, obs_dim: int):
    """Refuse a replay memory the machine cannot hold now, instead of failing (or swapping) later in the run."""
    need = args.buffer_size * ReplayBuffer.bytes_per_entry(obs_dim)
    try:
        with open("/proc/meminfo") as f:
            available = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        return  # not Linux: nothing to compare with
    if need + 1.0e9 > available:  # ~1 GB for torch, the envs and the batches
        fail(f"--buffer-size {args.buffer_size:,} needs {need / 1e9:.1f} GB of replay memory (+1 GB for the rest), "
             f"but this machine has {available / 1e9:.1f} GB available: lower --buffer-size "
             f"(e.g. --buffer-size {max(int((available - 1.5e9) / ReplayBuffer.bytes_per_entry(obs_dim)), 0):,}).")


def load_model(path: str) -> dict:
    if not os.path.isfile(path):
        fail(f"--model-path {path} {'is a directory' if os.path.isdir(path) else 'does not exist'} "
             "(a model is saved by --save-model as runs/RUN/EXP_NAME.pt).")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        fail(f"--model-path {path} is not a readable model file (truncated, corrupted or not a torch file).")
    if not isinstance(saved, dict) or not {"network", "args", "q_network"} <= saved.keys():
        fail(f"--model-path {path} is not a model saved by {SCRIPT} --save-model.")
    if saved["network"] != NETWORK:
        fail(f"--model-path {path} holds a '{saved['network']}' network, saved by {saved.get('script')}; "
             f"evaluate it with that script.")
    return saved


# Flags a resumed run may change; every other flag is the algorithm or a shape, fixed by the checkpoint.
FREE_FLAGS = {"total_timesteps", "cuda", "torch_threads", "capture_video", "save_model", "eval_episodes", "eval_only",
              "model_path", "checkpoint_frequency", "checkpoint_buffer", "resume", "torch_deterministic"}


def load_checkpoint(path: str) -> dict:
    path = os.path.join(path, "checkpoint.pt") if os.path.isdir(path) else path
    if not os.path.isfile(path):
        fail(f"--resume {path} does not exist (checkpoints are written to runs/RUN/checkpoint.pt).")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:
        fail(f"--resume {path} is not a readable checkpoint (truncated or corrupted); "
             "an interrupted write never replaces the previous checkpoint, so look for another run's.")
    if not isinstance(checkpoint, dict) or "global_step" not in checkpoint or "script" not in checkpoint:
        fail(f"--resume {path} is not a checkpoint ({SCRIPT} writes them with --checkpoint-frequency).")
    if checkpoint["script"] != SCRIPT:
        fail(f"--resume {path} is a checkpoint of {checkpoint['script']}: resume it with that script.")
    return checkpoint


def resume_args(args: Args, saved: dict, global_step: int) -> Args:
    """The checkpoint's flags, with the ones a resume may change taken from the command line."""
    default = Args()
    for name, value in saved.items():
        value = tuple(value) if isinstance(value, list) else value
        if name not in FREE_FLAGS and getattr(args, name) not in (getattr(default, name), value):
            fail(f"--{name.replace('_', '-')} {getattr(args, name)} differs from the checkpoint's {value}: "
                 f"a resumed run keeps its algorithm and shapes (leave the flag out).")
        if name not in FREE_FLAGS or name == "total_timesteps" and args.total_timesteps == default.total_timesteps:
            setattr(args, name, value)
    if args.total_timesteps < global_step:
        fail(f"--total-timesteps {args.total_timesteps} is below the checkpoint's step {global_step}: "
             "it may only be raised, to extend the run.")
    return args


def save_checkpoint(path: str, state: dict):
    """Written to a temporary file, synced, then renamed over the old one: a crash at any instant leaves
    either the previous checkpoint or the new one, never half of one."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Interrupt:
    """Ctrl-C or SIGTERM: finish the current step, checkpoint and exit; a second Ctrl-C exits at once."""

    def __init__(self):
        self.signum = 0
        self.previous = {sig: signal.signal(sig, self.handle) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore(self):
        """The handlers from before, once the run is checkpointed (for callers of main() in one process)."""
        for sig, handler in self.previous.items():
            if handler is not None:  # None: a handler not set from Python, which cannot be put back
                signal.signal(sig, handler)

    def handle(self, signum, frame):
        if self.signum:
            os._exit(128 + signum)
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: checkpointing after this step (again to quit at once)", flush=True)


# ---------------------------------------------------------------- environment
class VideoRecorder(gym.Wrapper):
    """Writes episodes 0, 1, 8, 27, ..., 1000, 2000, ... as MP4 files with OpenCV (no moviepy needed)."""

    def __init__(self, env, folder: str):
        super().__init__(env)
        self.folder, self.fps, self.episode, self.writer = folder, env.metadata.get("render_fps") or 30, -1, None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._close()
        self.episode += 1
        k = self.episode
        if k < 1000 and round(k ** (1 / 3)) ** 3 == k or k % 1000 == 0:
            os.makedirs(self.folder, exist_ok=True)
            frame = self.env.render()
            path = os.path.join(self.folder, f"episode-{k}.mp4")
            self.writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), self.fps, frame.shape[1::-1])
            self.writer.write(frame[..., ::-1])
        return obs, info

    def step(self, action):
        result = self.env.step(action)
        if self.writer is not None:
            self.writer.write(self.env.render()[..., ::-1])  # OpenCV wants BGR
        return result

    def _close(self):
        if self.writer is not None:
            self.writer.release()
            self.writer = None

    def close(self):
        self._close()
        super().close()


def make_env(env_id: str, idx: int, capture_video: bool, run_name: str):
    def thunk():
        if capture_video and idx == 0:
            env = VideoRecorder(gym.make(env_id, render_mode="rgb_array"), f"videos/{run_name}")
        else:
            env = gym.make(env_id)
        return gym.wrappers.RecordEpisodeStatistics(env)

    return thunk


def make_envs(args: Args, run_name: str, num_envs: int, capture_video: bool):
    envs = gym.vector.SyncVectorEnv([make_env(args.env_id, i, capture_video, run_name) for i in range(num_envs)])
    # The loop below relies on NEXT_STEP autoreset: an ended sub-env is reset on the following step.
    if envs.metadata.get("autoreset_mode") != gym.vector.AutoresetMode.NEXT_STEP:
        fail(f"the vector env's autoreset mode is {envs.metadata.get('autoreset_mode')}, expected NEXT_STEP.")
    return envs


# ---------------------------------------------------------------- network
class QNetwork(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, hidden_sizes: tuple[int, ...]):
        super().__init__()
        widths = (obs_dim, *hidden_sizes, n_actions)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self._numpy_views, self._numpy_views_of = [], None  # see greedy_actions

    def forward(self, x):
        # F.linear on the layers' weights, not layer(x): at these sizes nn.Module's call machinery costs
        # more than the arithmetic (28 µs against 12 µs for one observation on this project's CPU).
        *hidden, output = self.layers
        for layer in hidden:
            x = F.relu(F.linear(x, layer.weight, layer.bias))
        return F.linear(x, output.weight, output.bias)

    def greedy_actions(self, obs: np.ndarray) -> np.ndarray:
        """argmax_a Q(obs, a) for the acting step, as numpy actions for the environments."""
        first = self.layers[0].weight
        if first.is_cpu:
            # numpy over views of the weights: for a few observations torch's per-op dispatch costs more than
            # the arithmetic. The views share the parameters' memory, so every optimizer step is seen; they
            # are made again only when the parameters are replaced (.to(), load_state_dict(assign=True)).
            if self._numpy_views_of != first.data_ptr():
                self._numpy_views = [(layer.weight.detach().numpy(), layer.bias.detach().numpy()) for layer in self.layers]
                self._numpy_views_of = first.data_ptr()
            *hidden, (weight, bias) = self._numpy_views
            x = obs
            for hidden_weight, hidden_bias in hidden:
                x = np.maximum(x @ hidden_weight.T + hidden_bias, 0)
            return (x @ weight.T + bias).argmax(axis=1)
        with torch.no_grad():
            obs = torch.as_tensor(obs, dtype=torch.float32, device=first.device)
            return self(obs).argmax(dim=1).cpu().numpy()


def linear_schedule(start_e: float, end_e: float, duration: float, t: int) -> float:
    return max(start_e + (end_e - start_e) * t / duration, end_e)


def crossings(global_step: int, num_envs: int, period: int) -> int:
    """How many multiples of `period` the last step of all envs passed: keeps every frequency in env steps."""
    return global_step // period - (global_step - num_envs) // period


# ---------------------------------------------------------------- replay buffer
class ReplayBuffer:
    """A ring of the last `size` transitions in preallocated arrays; the oldest is overwritten first."""

    def __init__(self, size: int, obs_shape: tuple, device: torch.device):
        self.size, self.pos, self.count, self.device = size, 0, 0, device
        self.obs = np.zeros((size, *obs_shape), dtype=np.float32)  # float32 whatever the env gives: the network's
        self.next_obs = np.zeros((size, *obs_shape), dtype=np.float32)
        self.actions = np.zeros(size, dtype=np.int64)
        self.rewards = np.zeros(size, dtype=np.float32)
        self.dones = np.zeros(size, dtype=np.float32)

    @staticmethod
    def bytes_per_entry(obs_dim: int) -> int:
        return 2 * 4 * obs_dim + 8 + 4 + 4  # obs and next_obs, action, reward, done

    def add(self, obs, actions, rewards, next_obs, dones):
        n = len(obs)
        idx = slice(self.pos, self.pos + n) if self.pos + n <= self.size else (self.pos + np.arange(n)) % self.size
        self.obs[idx], self.actions[idx], self.rewards[idx] = obs, actions, rewards
        self.next_obs[idx], self.dones[idx] = next_obs, dones
        self.pos = (self.pos + n) % self.size
        self.count = min(self.count + n, self.size)

    def state_dict(self) -> dict:
        """The arrays as tensors sharing their memory (torch.save writes them without a copy)."""
        arrays = dict(obs=self.obs, next_obs=self.next_obs, actions=self.actions, rewards=self.rewards, dones=self.dones)
        return dict(pos=self.pos, count=self.count, **{k: torch.from_numpy(v) for k, v in arrays.items()})

    def load_state_dict(self, state: dict):
        self.pos, self.count = state["pos"], state["count"]
        for name in ("obs", "next_obs", "actions", "rewards", "dones"):
            np.copyto(getattr(self, name), state[name].numpy())

    def sample(self, batch_size: int, rng: np.random.Generator):
        idx = rng.integers(0, self.count, size=batch_size)
        arrays = (self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.dones[idx])
        return [torch.from_numpy(a).to(self.device, non_blocking=True) for a in arrays]


# ---------------------------------------------------------------- the algorithm's steps
def select_actions(q_network, obs, epsilon: float, n_actions: int, rng: np.random.Generator):
    explore = rng.random(len(obs)) < epsilon
    if explore.all():  # while ε is high most steps need no forward pass
        return rng.integers(n_actions, size=len(obs))
    actions = q_network.greedy_actions(obs)
    if explore.any():
        actions[explore] = rng.integers(n_actions, size=explore.sum())
    return actions


def td_update(q_network, target_network, optimizer, batch, gamma: float):
    obs, actions, rewards, next_obs, dones = batch
    with torch.no_grad():  # semi-gradient: the target is a fixed regression label, no gradient flows into θ⁻
        td_target = rewards + gamma * target_network(next_obs).max(dim=1).values * (1 - dones)
    q_values = q_network(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
    loss = F.mse_loss(q_values, td_target)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach(), q_values.detach()  # tensors: read (a host sync) only when logged


@torch.no_grad()
def update_target(target_network, q_network, tau: float):
    """θ⁻ ← τθ + (1−τ)θ⁻ over all parameters in one fused op; lerp with τ = 1 is an exact copy."""
    targets, sources = [*target_network.parameters()], [*q_network.parameters()]
    for target_buffer, buffer in zip(target_network.buffers(), q_network.buffers()):
        if target_buffer.is_floating_point():  # statistics (e.g. batch norm's) follow the same average
            targets.append(target_buffer)
            sources.append(buffer)
        else:  # counters cannot be averaged: take the online network's
            target_buffer.copy_(buffer)
    torch._foreach_lerp_(targets, sources, tau)


def evaluate(q_network, args: Args, run_name: str, epsilon: float) -> list[float]:
    envs = make_envs(args, f"{run_name}-eval", 1, args.capture_video)
    rng = np.random.default_rng(args.seed + 100)  # evaluation draws apart from training's
    obs, _ = envs.reset(seed=args.seed + 100)
    returns = []
    while len(returns) < args.eval_episodes:
        actions = select_actions(q_network, obs, epsilon, envs.single_action_space.n, rng)
        obs, _, _, _, infos = envs.step(actions)
        if "episode" in infos:
            returns += infos["episode"]["r"][infos["_episode"]].tolist()
    envs.close()
    return returns[: args.eval_episodes]


# ---------------------------------------------------------------- logging and progress
class Logger:
    """TensorBoard scalars with CleanRL's tags, plus one progress line on the console."""

    def __init__(self, args: Args, run_name: str, start_step: int = 0, recent_returns=()):
        # a resumed run drops what the old run logged after its checkpoint: one continuous step axis
        self.writer = SummaryWriter(f"runs/{run_name}", purge_step=start_step + 1 if start_step else None)
        if not start_step:  # a resumed run has them already
            table = "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items())
            self.writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
            hp = {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in asdict(args).items()}
            for summary in hparams(hp, {"charts/episodic_return": float("nan"), "eval/episodic_return": float("nan")}):
                self.writer.file_writer.add_summary(summary)
        self.total, self.tty, self.start_step = args.total_timesteps, sys.stdout.isatty(), start_step
        self.start_time = self.last_print = time.time()
        self.next_report, self.last_step = start_step / self.total + 0.1, start_step
        self.recent_returns = deque(recent_returns, maxlen=20)

    def episodes(self, infos, global_step: int):
        for r, length in zip(infos["episode"]["r"][infos["_episode"]], infos["episode"]["l"][infos["_episode"]]):
            self.writer.add_scalar("charts/episodic_return", r, global_step)
            self.writer.add_scalar("charts/episodic_length", length, global_step)
            self.recent_returns.append(float(r))

    def sps(self, global_step: int) -> float:
        return (global_step - self.start_step) / (time.time() - self.start_time)

    def step(self, global_step: int, epsilon: float, loss, q_values):
        sps = self.sps(global_step)
        self.writer.add_scalar("charts/SPS", sps, global_step)
        self.writer.add_scalar("charts/epsilon", epsilon, global_step)
        if loss is not None:
            self.writer.add_scalar("losses/td_loss", loss.item(), global_step)
            self.writer.add_scalar("losses/q_values", q_values.mean().item(), global_step)
        self.progress(global_step, sps)

    def progress(self, global_step: int, sps: float, final: bool = False):
        now = time.time()
        if self.tty:  # redraw one line in place, twice a second
            if now - self.last_print < 0.5 and not final:
                return
        elif global_step < self.next_report * self.total and not final:  # a plain line every 10% otherwise
            return
        if final and global_step == self.last_step and not self.tty:
            return
        self.next_report, self.last_print, self.last_step = global_step / self.total + 0.1, now, global_step
        mean = f"{np.mean(self.recent_returns):9.2f}" if self.recent_returns else "        -"
        eta = (self.total - global_step) / max(sps, 1e-9)
        line = (f"step {global_step:>{len(f'{self.total:,}')},}/{self.total:,} {100 * global_step / self.total:5.1f}%"
                f" | {sps:6,.0f} SPS | mean return (last 20) {mean} | ETA {time.strftime('%H:%M:%S', time.gmtime(eta))}")
        print(("\r" + line + ("\n" if final else "")) if self.tty else line, end="" if self.tty else "\n", flush=True)

    def close(self):
        self.writer.close()


def restore(checkpoint: dict, q_network, target_network, optimizer, replay_buffer, rng) -> list[float]:
    """Puts a checkpoint's weights, optimizer, memory and random states back; returns its recent returns."""
    q_network.load_state_dict(checkpoint["q_network"])
    target_network.load_state_dict(checkpoint["target_network"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    if checkpoint["replay_buffer"] is not None:
        replay_buffer.load_state_dict(checkpoint["replay_buffer"])
    rng.bit_generator.state = checkpoint["rng"]
    random.setstate(checkpoint["python_rng"])
    torch.set_rng_state(checkpoint["torch_rng"])
    if checkpoint["cuda_rng"]:
        torch.cuda.set_rng_state_all(checkpoint["cuda_rng"])
    return checkpoint["recent_returns"]


# ---------------------------------------------------------------- main
def main(args: Args):
    check_args(args)
    checkpoint = load_checkpoint(args.resume) if args.resume and not args.eval_only else None
    if checkpoint is not None:
        args = resume_args(args, checkpoint["args"], checkpoint["global_step"])
    saved = load_model(args.model_path) if args.eval_only else None
    if saved is not None:  # evaluate on the environment and network the model was trained with
        args.env_id, args.hidden_sizes = saved["args"]["env_id"], tuple(saved["args"]["hidden_sizes"])
    obs_space, act_space = check_env(args.env_id, args.capture_video)
    if not args.eval_only:
        check_memory(args, obs_space.shape[0])
    run_name = checkpoint["run_name"] if checkpoint else f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    rng = np.random.default_rng(args.seed)  # exploration and minibatch sampling

    q_network = QNetwork(obs_space.shape[0], act_space.n, args.hidden_sizes).to(device)
    if saved is not None:
        q_network.load_state_dict(saved["q_network"])
        returns = evaluate(q_network, args, run_name, args.end_e)
        print(f"eval of {args.model_path} on {args.env_id}: mean return {np.mean(returns):.2f} ± {np.std(returns):.2f} "
              f"over {len(returns)} episodes: {[round(r, 2) for r in returns]}")
        return dict(q_network=q_network, eval_returns=returns)

    envs = make_envs(args, run_name, args.num_envs, args.capture_video)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=device.type in ("cpu", "cuda"))
    target_network = QNetwork(obs_space.shape[0], act_space.n, args.hidden_sizes).to(device)
    target_network.load_state_dict(q_network.state_dict())
    replay_buffer = ReplayBuffer(args.buffer_size, obs_space.shape, device)
    # the ε schedule keeps the run's first length when a resume extends it
    exploration_steps = args.exploration_fraction * args.total_timesteps
    global_step, recent_returns, learning_starts = 0, (), args.learning_starts
    if checkpoint is not None:
        global_step, exploration_steps = checkpoint["global_step"], checkpoint["exploration_steps"]
        recent_returns = restore(checkpoint, q_network, target_network, optimizer, replay_buffer, rng)
        if checkpoint["replay_buffer"] is None:  # resumed with an empty memory: fill it again first
            learning_starts = global_step + args.learning_starts
    checkpoint = None  # let the memory-mapped file go

    logger = Logger(args, run_name, global_step, recent_returns)
    print(f"{SCRIPT}: run {run_name} on {device}{f', resumed at step {global_step:,}' if global_step else ''}; "
          f"logs in runs/{run_name} (tensorboard --logdir runs)")
    interrupt = Interrupt()

    def write_checkpoint():
        state = dict(script=SCRIPT, network=NETWORK, args=asdict(args), run_name=run_name, global_step=global_step,
                     exploration_steps=exploration_steps, q_network=q_network.state_dict(),
                     target_network=target_network.state_dict(), optimizer=optimizer.state_dict(),
                     recent_returns=list(logger.recent_returns), rng=rng.bit_generator.state,
                     python_rng=random.getstate(), torch_rng=torch.get_rng_state(),
                     cuda_rng=torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
                     replay_buffer=replay_buffer.state_dict() if args.checkpoint_buffer else None)
        save_checkpoint(f"runs/{run_name}/checkpoint.pt", state)

    # New episodes on a resume (an env's state is not checkpointed), seeded apart from the first ones.
    obs, _ = envs.reset(seed=args.seed + global_step)
    autoreset = np.zeros(args.num_envs, dtype=bool)  # which sub-envs reset on this step instead of acting
    loss = q_values = None
    num_iterations = -(-args.total_timesteps // args.num_envs)
    for iteration in range(global_step // args.num_envs + 1, num_iterations + 1):
        global_step = iteration * args.num_envs
        epsilon = linear_schedule(args.start_e, args.end_e, exploration_steps, global_step)
        actions = select_actions(q_network, obs, epsilon, act_space.n, rng)
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        # A sub-env that ended last step was reset by this one (final obs -> reset obs): not a transition.
        # Truncated episodes keep done=False so their last transition bootstraps; terminated ones do not.
        transition = obs, actions, rewards, next_obs, terminations
        if autoreset.any():  # boolean indexing copies: only on the steps that need it
            transition = [x[~autoreset] for x in transition]
        replay_buffer.add(*transition)
        autoreset = terminations | truncations
        obs = next_obs
        if "episode" in infos:
            logger.episodes(infos, global_step)

        if global_step > learning_starts:
            for _ in range(crossings(global_step, args.num_envs, args.train_frequency)):
                loss, q_values = td_update(q_network, target_network, optimizer,
                                           replay_buffer.sample(args.batch_size, rng), args.gamma)
            if crossings(global_step, args.num_envs, args.target_network_frequency):
                update_target(target_network, q_network, args.tau)
        if crossings(global_step, args.num_envs, 100):
            logger.step(global_step, epsilon, loss, q_values)
        if args.checkpoint_frequency and crossings(global_step, args.num_envs, args.checkpoint_frequency):
            write_checkpoint()
        if interrupt.signum:
            break
    if args.checkpoint_frequency or interrupt.signum:
        write_checkpoint()
    interrupt.restore()
    logger.progress(global_step, logger.sps(global_step), final=True)
    envs.close()
    if interrupt.signum:
        logger.close()
        print(f"checkpoint written at step {global_step:,}; resume with: "
              f"python {SCRIPT} --resume runs/{run_name}/checkpoint.pt", flush=True)
        raise SystemExit(128 + interrupt.signum)

    if args.save_model:
        model_path = f"runs/{run_name}/{args.exp_name}.pt"
        torch.save({"script": SCRIPT, "network": NETWORK, "args": asdict(args),
                    "q_network": q_network.state_dict()}, model_path)
        print(f"model saved to {model_path}")
        returns = evaluate(q_network, args, run_name, args.end_e)
        for idx, episodic_return in enumerate(returns):
            logger.writer.add_scalar("eval/episodic_return", episodic_return, idx)
        print(f"eval: mean return {np.mean(returns):.2f} ± {np.std(returns):.2f} over {len(returns)} episodes")
    logger.close()
    # what was trained, for tests and notebooks that call main() directly
    return dict(q_network=q_network, target_network=target_network, optimizer=optimizer, replay_buffer=replay_buffer,
                run_name=run_name)


if __name__ == "__main__":
    main(tyro.cli(Args))
