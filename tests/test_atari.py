"""dqn_atari.py: the preprocessing pipeline, the frame-once replay memory, the memory check, whole runs."""

import os

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import run_dirs, run_script, scalars

import dqn
import dqn_atari


# ---------------------------------------------------------------- the preprocessing pipeline
def test_pipeline_shapes_and_episodic_life():
    env = dqn_atari.make_env("BreakoutNoFrameskip-v4", 0, False, "test")()
    obs, _ = env.reset(seed=3)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert all(np.array_equal(obs[0], frame) for frame in obs)  # the stack starts as the first frame repeated
    ale = env.unwrapped.ale
    rng = np.random.default_rng(0)
    lives_lost, clipped_return, steps = 0, 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(4)))
        steps += 1
        assert reward in (0.0, 1.0) and not truncated  # Breakout's bricks are worth 1, 4 or 7: clipped to 1
        clipped_return += reward
        if "episode" in info:  # the game is over: logged once, over all lives, unclipped, in raw frames
            assert terminated and ale.lives() == 0 and lives_lost == 4
            assert info["episode"]["r"] >= clipped_return and info["episode"]["l"] >= 4 * steps
            break
        if terminated:  # a lost life ends the training episode but not the game
            lives_left = ale.lives()
            assert lives_left == 4 - lives_lost
            lives_lost += 1
            obs, _ = env.reset()
            assert ale.lives() == lives_left  # no new game: the reset only stepped on (and pressed FIRE)
            assert all(np.array_equal(obs[0], frame) for frame in obs)
    assert clipped_return > 0  # seed 3 breaks bricks, so the clipping was exercised
    env.close()


def test_v5_ids_are_not_frame_skipped_twice():
    env = dqn_atari.make_env("ALE/Breakout-v5", 0, False, "test")()
    assert env.unwrapped._frameskip == 1 and env.spec.kwargs["repeat_action_probability"] == 0.25
    env.reset(seed=0)
    frames_before = env.unwrapped.ale.getEpisodeFrameNumber()
    env.step(0)
    assert env.unwrapped.ale.getEpisodeFrameNumber() - frames_before == 4
    env.close()


# ---------------------------------------------------------------- the replay memory, against the stacks seen
class PixelEnv(gym.Env):
    """Atari-shaped: each 84x84 frame spells (env uid, game, step) in its first pixels. Two lives, one lost
    half way through a game; games last 5..15 steps, and a TimeLimit of 12 truncates the longest."""

    observation_space = gym.spaces.Box(0, 255, (84, 84), np.uint8)
    action_space = gym.spaces.Discrete(4)

    def __init__(self):
        self.ale = self  # EpisodicLife reads env.unwrapped.ale.lives()

    def lives(self):
        return self._lives

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.uid, self.game = seed, -1
        self.game += 1
        self.count, self._lives = 0, 2
        self.length = 5 + (7 * self.game + 3 * self.uid) % 11
        return self._frame(), {}

    def step(self, action):
        self.count += 1
        if self.count == self.length // 2:
            self._lives -= 1
        return self._frame(), float(self.count % 3), self.count >= self.length, False, {}

    def _frame(self):
        frame = np.zeros((84, 84), np.uint8)
        frame[0, :3] = self.uid, self.game, self.count
        return frame


@pytest.mark.parametrize("num_envs", [1, 3])
def test_replay_rebuilds_exactly_the_stacks_the_agent_saw(num_envs):
    make = lambda: gym.wrappers.FrameStackObservation(
        dqn_atari.EpisodicLife(gym.wrappers.TimeLimit(PixelEnv(), 12)), dqn_atari.STACK
    )
    envs = gym.vector.SyncVectorEnv([make for _ in range(num_envs)])
    buffer = dqn_atari.ReplayBuffer(40 * num_envs, num_envs, torch.device("cpu"))  # wraps ~10 times in 400 steps
    rng = np.random.default_rng(0)
    obs, _ = envs.reset(seed=10)
    autoreset = np.zeros(num_envs, dtype=bool)
    buffer.add(np.zeros(num_envs), np.zeros(num_envs), obs, autoreset, ~autoreset)  # as dqn_atari.py's main does
    truth, history = {}, [[(None, 0)] for _ in range(num_envs)]  # per env: (transition key or None, step in episode)
    kinds = {"termination": 0, "life loss": 0, "truncation": 0, "padded start": 0}
    for step in range(400):
        actions = rng.integers(4, size=num_envs)
        next_obs, rewards, terminations, truncations, _ = envs.step(actions)
        real = ~autoreset
        buffer.add(actions, rewards, next_obs, terminations, autoreset)  # as dqn_atari.py's loop does
        for i in range(num_envs):
            key = next_obs[i].tobytes() if real[i] else None
            history[i].append((key, history[i][-1][1] + 1 if real[i] else 0))
            if real[i]:
                truth[key] = (obs[i].copy(), actions[i], rewards[i], next_obs[i].copy(), float(terminations[i]))
        autoreset = terminations | truncations
        obs = next_obs
        if step % 50 == 49:
            window = [h[-buffer.capacity :] for h in history]  # what the ring still holds, per env
            expected = {key for w in window for j, (key, t) in enumerate(w) if key and j >= min(t, dqn_atari.STACK)}
            s, a, r, s2, d = (x.numpy() for x in buffer.sample(40 * len(expected), rng))
            seen = set()
            for k in range(len(s)):
                key = s2[k].tobytes()
                assert key in expected, "sampled a transition that is gone, or never was"
                t_obs, t_action, t_reward, t_next, t_done = truth[key]
                assert np.array_equal(s[k], t_obs) and a[k] == t_action and r[k] == t_reward and d[k] == t_done
                seen.add(key)
                count, length = int(t_next[-1, 0, 2]), _game_length(t_next[-1])
                if t_done:
                    kinds["termination" if count == length else "life loss"] += 1
                    assert count in (length, length // 2)
                elif count == 12 and length > 12:
                    kinds["truncation"] += 1
                if np.array_equal(s[k][0], s[k][1]):
                    kinds["padded start"] += 1
            assert seen == expected  # every transition the ring holds is drawn: none lost
    assert all(kinds.values()), kinds  # each kind of episode end, and padded stacks, was checked


def _game_length(frame):
    uid, game = int(frame[0, 0]), int(frame[0, 1])
    return 5 + (7 * game + 3 * uid) % 11


# ---------------------------------------------------------------- checks before anything is allocated
@pytest.mark.parametrize(
    "flags,message",
    [
        (["--env-id", "CartPole-v1"], "CartPole-v1 is not an Atari game: use dqn.py"),
        (["--env-id", "ALE/Breakou-v5"], "unknown Atari environment id 'ALE/Breakou-v5'"),
        (["--learning-starts", "8"], "--learning-starts must be at least --batch-size (32), got 8."),
        (["--eval-only", "--model-path", "missing.pt"], "--model-path missing.pt does not exist"),
        (["--learning-rate", "nan"], "--learning-rate must be a positive number"),
        (["--seed", "-3"], "--seed must be in [0, 2**32 - 1]"),
        (["--exploration-fraction", "0"], "--exploration-fraction must be in (0, 1]"),
        (["--batch-size", "64", "--buffer-size", "32"], "--batch-size must be in [1, --buffer-size (32)], got 64."),
        (["--eval-only"], "--eval-only must be given with --model-path"),
        (["--env-id", "foo:Bar-v0"], "foo:Bar-v0 names the module foo, which cannot be imported: install it."),
        (["--model-path", "m.pt"], "--model-path must be given with --eval-only"),
    ],
)
def test_bad_input_is_one_clear_sentence(flags, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        dqn_atari.main(dqn_atari.parse_args(flags))
    text = str(exit_info.value.code)
    assert text.startswith("dqn_atari.py: error: ") and message in text and "\n" not in text
    assert not os.path.exists(tmp_path / "runs")


def test_a_classic_control_model_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = vars(dqn.Args(env_id="BreakoutNoFrameskip-v4"))  # an MLP for Breakout, as dqn.py could not even make
    torch.save({"args": args, "q_network": dqn.QNetwork(4, 4, (120, 84)).state_dict()}, tmp_path / "mlp.pt")
    with pytest.raises(SystemExit) as exit_info:
        dqn_atari.main(dqn_atari.parse_args(["--eval-only", "--model-path", "mlp.pt"]))
    text = str(exit_info.value.code)
    assert (
        "the network of mlp.pt is not this QNetwork: its layers.0.weight is (120, 4) there, (32, 4, 8, 8) here" in text
    )
    assert "\n" not in text


# ---------------------------------------------------------------- whole runs
TINY = [
    "--total-timesteps",
    "400",
    "--learning-starts",
    "200",
    "--buffer-size",
    "1000",
    "--train-frequency",
    "4",
    "--target-network-frequency",
    "100",
]


@pytest.mark.parametrize("num_envs", [1, 2])
def test_smoke_run_save_and_eval(num_envs, tmp_path):
    proc = run_script(
        "dqn_atari.py", *TINY, "--num-envs", str(num_envs), "--save-model", "--eval-episodes", "1", cwd=tmp_path
    )
    (run_dir,) = run_dirs(tmp_path)
    logged = scalars(run_dir)
    assert [s for s, _ in logged["charts/SPS"]] == [100, 200, 300, 400]
    assert [s for s, _ in logged["losses/td_loss"]] == [300, 400] and all(
        np.isfinite(v) for _, v in logged["losses/td_loss"]
    )
    assert len(logged["eval/episodic_return"]) == 1
    saved = torch.load(os.path.join(run_dir, "dqn_atari.pt"), weights_only=True)
    assert saved["global_step"] == 400 and saved["args"]["num_envs"] == num_envs
    assert "step 400/400 100.0%" in proc.stdout


@pytest.mark.slow
def test_bf16_and_video(tmp_path):
    """--bf16 trains (finite losses, not the fp32 ones), a resume may switch it, and --capture-video writes the
    first environment's episodes."""
    runs = {}
    for name, extra in (("fp32", []), ("bf16", ["--bf16", "--capture-video"])):
        os.makedirs(tmp_path / name)
        run_script("dqn_atari.py", *TINY, *extra, cwd=tmp_path / name)
        (run_dir,) = run_dirs(tmp_path / name)
        runs[name] = run_dir, [v for _, v in scalars(run_dir)["losses/td_loss"]]
    (run_dir, bf16), (_, fp32) = runs["bf16"], runs["fp32"]
    assert len(bf16) == 2 and all(np.isfinite(bf16)) and bf16 != fp32
    videos = [os.path.join(d, f) for d, _, fs in os.walk(tmp_path / "bf16" / "videos") for f in fs]
    assert videos and all(f.endswith(".mp4") and os.path.getsize(f) > 1000 for f in videos)
    proc = run_script(
        "dqn_atari.py", "--resume", run_dir, "--total-timesteps", "500", "--no-bf16", cwd=tmp_path / "bf16"
    )
    assert "resumed at step 400" in proc.stdout
    assert torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)["args"]["bf16"] is False
