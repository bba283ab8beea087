"""dqn.py and dqn_polyak.py: the parts (replay at episode ends, schedules, target update, input checks)
and whole runs as a user makes them (smoke, save/eval, determinism)."""

import importlib
import importlib.util
import os
import re

import numpy as np
import pytest
import torch
from helpers import CountingEnv, run_dirs, run_script, scalars

SCRIPTS = ["dqn.py", "dqn_polyak.py"]  # listed, not globbed: a script that goes missing fails its tests


@pytest.fixture(params=SCRIPTS)
def script(request):
    return request.param


def module(script):
    return importlib.import_module(script[: -len(".py")])


def parse(script, *flags):
    mod = module(script)
    return mod, mod.parse_args(list(flags))


# ---------------------------------------------------------------- replay buffer at episode boundaries
@pytest.mark.parametrize("num_envs", [1, 3])
@pytest.mark.parametrize("buffer_size", [1000, 37])  # everything kept; a small ring that wraps several times
def test_replay_holds_exactly_the_real_transitions(script, num_envs, buffer_size, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    iterations = 60
    mod, args = parse(
        script,
        "--env-id",
        "CountingEnv-v0",
        "--num-envs",
        str(num_envs),
        "--seed",
        "7",
        "--total-timesteps",
        str(iterations * num_envs),
        "--buffer-size",
        str(buffer_size),
        "--batch-size",
        "8",
        "--learning-starts",
        "100000",
        "--no-cuda",
    )
    buffer = mod.main(args)["replay_buffer"]
    expected = CountingEnv.expected_transitions(7, num_envs, iterations)
    # the test env must exercise both ends of an episode, on every sub-env
    assert any(done == 1.0 for *_, done in expected) and any(nxt[2] == 5 and not done for _, _, nxt, done in expected)
    kept = expected[-buffer_size:]
    order = (np.arange(buffer.count) + (buffer.pos if buffer.count == buffer.capacity else 0)) % buffer.capacity
    stored = [
        (tuple(buffer.obs[i].astype(int)), buffer.rewards[i], tuple(buffer.next_obs[i].astype(int)), buffer.dones[i])
        for i in order
    ]
    assert buffer.count == len(kept)
    assert stored == kept  # same transitions, same order: none lost, none duplicated, none across an episode end
    # and the two rules spelled out: a truncation keeps its real last observation and bootstraps
    for obs, _, next_obs, done in stored:
        assert next_obs[:2] == obs[:2] and next_obs[2] == obs[2] + 1
        length = CountingEnv.LENGTHS[(next_obs[1] + next_obs[0]) % 5]
        assert done == float(next_obs[2] == length)


def test_replay_memory_state_dict_covers_every_field_and_shares_the_arrays(script):
    mod = module(script)
    buffer = mod.ReplayBuffer(1000, (6,), torch.device("cpu"))
    state = buffer.state_dict()
    assert set(state) == {"capacity", "pos", "count", "obs", "next_obs", "actions", "rewards", "dones"}
    assert state["obs"].data_ptr() == buffer.obs.ctypes.data  # the checkpoint writes the array itself, no copy


def test_replay_sample_shapes_and_range(script):
    mod = module(script)
    buffer = mod.ReplayBuffer(10, (2,), torch.device("cpu"))
    for i in range(14):  # wraps: holds i = 4..13
        buffer.add(
            np.full((1, 2), i, np.float32),
            np.array([i % 2]),
            np.array([i], np.float32),
            np.full((1, 2), i + 1, np.float32),
            np.array([0.0], np.float32),
            np.array([False]),
        )
    obs, actions, rewards, next_obs, dones = buffer.sample(500, np.random.default_rng(0))
    assert obs.shape == (500, 2) and actions.dtype == torch.int64 and rewards.shape == (500,)
    assert set(rewards.tolist()) == set(range(4, 14))
    assert torch.equal(next_obs[:, 0], obs[:, 0] + 1) and torch.equal(rewards, obs[:, 0])


# ---------------------------------------------------------------- schedules and updates
def test_linear_schedule(script):
    schedule = module(script).linear_schedule
    assert [schedule(1.0, 0.05, 100, t) for t in (0, 50, 100, 200)] == pytest.approx([1.0, 0.525, 0.05, 0.05])


@pytest.mark.parametrize("script_name", [*SCRIPTS, "dqn_atari.py"])
def test_progress_line_eta_counts_hours_past_a_day(script_name, capsys):
    mod = module(script_name)
    logger = mod.Logger(mod.Args(total_timesteps=10_000_000), "run")
    logger.start_time = mod.time.time() - 100.0  # 1,000 steps in 100 s: 10 SPS, 9,999,000 steps left = 277 h 45 min
    logger.start_step = 0
    logger.progress(1000, final=True)
    eta = capsys.readouterr().out.split("ETA ")[1].strip()
    hours, minutes, seconds = map(int, eta.split(":"))
    assert hours == 277 and minutes == 45 and 0 <= 60 * minutes + seconds - 45 * 60 <= 5  # a few ms of clock


@pytest.mark.parametrize("num_envs", [1, 3, 4, 16])
def test_frequencies_count_environment_steps(script, num_envs):
    crossings = module(script).crossings
    iterations = 1000
    steps = range(num_envs, iterations * num_envs + 1, num_envs)
    assert sum(crossings(s, num_envs, 10) for s in steps) == iterations * num_envs // 10
    assert sum(crossings(s, num_envs, 500) for s in steps) == iterations * num_envs // 500


@pytest.mark.parametrize("tau", [1.0, 0.0, 0.3])
def test_update_target_is_the_polyak_formula(script, tau):
    mod = module(script)
    torch.manual_seed(0)
    online, target = mod.QNetwork(3, 2, (4, 5)), mod.QNetwork(3, 2, (4, 5))
    before = {k: v.clone() for k, v in target.state_dict().items()}
    assert not any(torch.equal(v, online.state_dict()[k]) for k, v in before.items())
    mod.update_target(target, online, tau)
    for name, value in target.state_dict().items():
        if tau == 1.0:
            assert torch.equal(value, online.state_dict()[name])  # bit-exact copy
        else:
            assert torch.allclose(value, tau * online.state_dict()[name] + (1 - tau) * before[name])


@pytest.mark.parametrize("script_name", [*SCRIPTS, "dqn_atari.py"])
def test_acting_follows_a_change_to_the_networks_forward(script_name):
    """A learner who changes QNetwork.forward changes how the agent acts: select_actions goes through the forward,
    not through a copy of the network. Here the change turns every Q-value around, so the greedy action becomes
    the argmin of the unchanged network's values."""
    spec = importlib.util.spec_from_file_location("changed", os.path.join(os.path.dirname(__file__), "..", script_name))
    changed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(changed)  # a copy of the script, changed below without touching the imported one
    torch.manual_seed(0)
    if script_name == "dqn_atari.py":
        net = changed.QNetwork(6)
        obs = np.random.default_rng(0).integers(0, 256, (16, 4, 84, 84), dtype=np.uint8)
        tensor = torch.from_numpy(obs)
    else:
        net = changed.QNetwork(4, 3, (16, 8))
        obs = np.random.default_rng(0).standard_normal((64, 4)).astype(np.float32)
        tensor = torch.from_numpy(obs)
    with torch.no_grad():
        q_values = net(tensor)
    rng = np.random.default_rng(0)
    cpu = torch.device("cpu")
    acted = changed.select_actions(net, obs, 0.0, q_values.shape[1], rng, cpu)
    assert np.array_equal(acted, q_values.argmax(1).numpy())
    original = changed.QNetwork.forward
    changed.QNetwork.forward = lambda self, x: -original(self, x)  # e.g. a learner's new head
    acted = changed.select_actions(net, obs, 0.0, q_values.shape[1], rng, cpu)
    assert np.array_equal(acted, q_values.argmin(1).numpy()) and not np.array_equal(acted, q_values.argmax(1).numpy())


# ---------------------------------------------------------------- bad input: one sentence, no traceback
BAD_INPUTS = [
    (["--env-id", "CartPol-v1"], "unknown environment id 'CartPol-v1'"),
    (["--env-id", "Pendulum-v1"], "DQN needs discrete actions"),
    (["--env-id", "ALE/Breakout-v5"], "use dqn_atari.py"),
    (
        ["--batch-size", "256", "--buffer-size", "100", "--learning-starts", "300"],
        "must be in [1, --buffer-size (100)], got 256.",
    ),
    (["--learning-starts", "10"], "--learning-starts must be at least --batch-size (128), got 10."),
    (["--exploration-fraction", "0"], "--exploration-fraction must be in (0, 1]"),
    (["--exploration-fraction", "1.5"], "--exploration-fraction must be in (0, 1]"),
    (["--gamma", "1.01"], "--gamma must be in [0, 1]"),
    (["--total-timesteps", "0"], "--total-timesteps must be a positive integer"),
    (["--num-envs", "-2"], "--num-envs must be a positive integer"),
    (["--buffer-size", "0"], "--buffer-size must be a positive integer"),
    (["--train-frequency", "0"], "--train-frequency must be a positive integer"),
    (["--learning-rate", "-1"], "--learning-rate must be a positive number"),
    (["--learning-rate", "nan"], "--learning-rate must be a positive number"),
    (["--seed", "-1"], "--seed must be in [0, 2**32 - 1]"),
    (["--hidden-sizes", "64", "0"], "--hidden-sizes must be one or more positive integers"),
    (["--tau", "0"], "--tau must be in (0, 1]"),
    (["--eval-only"], "--eval-only must be given with --model-path"),
    (["--env-id", "foo:Bar-v0"], "foo:Bar-v0 names the module foo, which cannot be imported: install it."),
    (
        ["--env-id", "FrozenLake-v1"],
        "FrozenLake-v1 has the observation space Discrete(16); this MLP takes vectors, a Box of one dimension.",
    ),
    (["--env-id", "Blackjack-v1"], "Tuple(Discrete(32), Discrete(11), Discrete(2)); this MLP takes vectors"),
    (["--model-path", "m.pt"], "--model-path must be given with --eval-only, which evaluates it, got 'm.pt'."),
    (["--eval-only", "--model-path", "nope.pt"], "--model-path nope.pt does not exist"),
]


@pytest.mark.parametrize("flags,message", BAD_INPUTS, ids=[" ".join(f) for f, _ in BAD_INPUTS])
def test_bad_input_is_one_clear_sentence(script, flags, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    with pytest.raises(SystemExit) as exit_info:
        mod.main(mod.parse_args(list(flags)))  # parsing reads the model of --eval-only: it may refuse too
    text = str(exit_info.value.code)
    assert text.startswith(f"{script}: error: ") and message in text and "\n" not in text
    assert not os.path.exists(tmp_path / "runs")  # refused before anything was made


def test_bad_model_files_are_refused(script, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "garbage.pt").write_bytes(b"not a torch file at all")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    cnn = module("dqn_atari.py").QNetwork(2).state_dict()
    torch.save({"args": vars(module(script).Args()), "q_network": cnn}, tmp_path / "atari.pt")
    mod = module(script)
    for name, message in [
        ("garbage.pt", "not a readable model file"),
        ("other.pt", "is not a model of these DQN scripts: it holds no flags and network."),
        (
            "atari.pt",
            "the network of atari.pt is not this QNetwork: its layers.0.weight is (32, 4, 8, 8) there, (120, 4)",
        ),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            mod.main(mod.parse_args(["--eval-only", "--model-path", name]))
        assert message in str(exit_info.value.code)


def test_bad_input_from_the_shell_exits_non_zero_without_traceback(script, tmp_path):
    proc = run_script(script, "--env-id", "Pendulum-v1", cwd=tmp_path, check=False)
    assert proc.returncode == 1
    assert proc.stderr.strip() == (
        f"{script}: error: Pendulum-v1 has the action space Box(-2.0, 2.0, (1,), float32); "
        "DQN needs discrete actions (Discrete, starting at 0)."
    )


# ---------------------------------------------------------------- whole runs
def short(script):
    """A few hundred steps, learning included (dqn_polyak.py has no target-network frequency)."""
    flags = ["--total-timesteps", "600", "--learning-starts", "200", "--batch-size", "32", "--train-frequency", "2"]
    return flags + (["--target-network-frequency", "100"] if script == "dqn.py" else [])


@pytest.mark.parametrize("num_envs", [1, 4])
def test_smoke_run_logs_cleanrl_tags(script, num_envs, tmp_path):
    proc = run_script(script, *short(script), "--num-envs", str(num_envs), "--exp-name", "smoke", cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    assert os.path.basename(run_dir).startswith("CartPole-v1__smoke__1__")
    logged = scalars(run_dir)
    for tag in (
        "charts/episodic_return",
        "charts/episodic_length",
        "charts/SPS",
        "charts/epsilon",
        "losses/td_loss",
        "losses/q_values",
    ):
        assert logged[tag] and all(np.isfinite(v) for _, v in logged[tag]), tag
    assert [s for s, _ in logged["charts/SPS"]] == list(range(100, 601, 100))
    assert logged["losses/td_loss"][0][0] == 300  # the first log after learning starts at 200
    # CartPole gives reward 1 per step, so an episode's return is its length
    assert [v for _, v in logged["charts/episodic_return"]] == [v for _, v in logged["charts/episodic_length"]]
    assert "step 600/600 100.0%" in proc.stdout


def printed_returns(stdout):
    return [float(r) for r in re.search(r"over \d+ episodes: \[(.*)\]", stdout)[1].split(", ")]


def test_save_model_then_eval_only(script, tmp_path):
    proc = run_script(
        script, *short(script), "--save-model", "--eval-episodes", "3", "--exp-name", "saved", cwd=tmp_path
    )
    (run_dir,) = run_dirs(tmp_path)
    model_path = os.path.join(run_dir, "saved.pt")
    saved = torch.load(model_path, weights_only=True)
    assert saved["global_step"] == 600 and saved["args"]["env_id"] == "CartPole-v1"
    evals = scalars(run_dir)["eval/episodic_return"]
    assert [s for s, _ in evals] == [0, 1, 2] and [v for _, v in evals] == printed_returns(proc.stdout)
    # the saved model, evaluated on its own, plays the same episodes as the run's final evaluation did
    proc = run_script(
        script, "--eval-only", "--model-path", model_path, "--eval-episodes", "2", "--capture-video", cwd=tmp_path
    )
    assert printed_returns(proc.stdout) == [v for _, v in evals][:2]
    videos = [os.path.join(d, f) for d, _, fs in os.walk(tmp_path / "videos") for f in fs]
    assert videos and all(f.endswith(".mp4") and os.path.getsize(f) > 1000 for f in videos)


def test_eval_only_plays_the_saved_weights(script, tmp_path, monkeypatch):
    """FixedEpisodeEnv pays 1 for action 1: a model preferring action 1 scores ~9 an episode, one preferring 0 ~0."""
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    means = {}
    for preferred in (0, 1):
        q_network = mod.QNetwork(2, 2, (16,))
        with torch.no_grad():
            q_network.layers[-1].bias[preferred] = 100.0
        torch.save(
            dict(
                args=vars(mod.Args(env_id="FixedEpisodeEnv-v0", hidden_sizes=(16,))), q_network=q_network.state_dict()
            ),
            f"{preferred}.pt",
        )
        out = mod.main(mod.parse_args(["--eval-only", "--model-path", f"{preferred}.pt", "--eval-episodes", "5"]))
        means[preferred] = np.mean(out["eval_returns"])
    assert means[1] > 8 and means[0] < 1, means


@pytest.mark.slow
def test_same_seed_same_run(script, tmp_path):
    flags = [*short(script), "--total-timesteps", "1500", "--seed", "5"]
    for name in ("a", "b"):
        os.makedirs(tmp_path / name)
        run_script(script, *flags, cwd=tmp_path / name)
    (a,), (b,) = run_dirs(tmp_path / "a"), run_dirs(tmp_path / "b")
    a, b = scalars(a), scalars(b)
    for tag in ("charts/episodic_return", "losses/td_loss", "losses/q_values"):
        assert a[tag] == b[tag], tag
    assert len(a["losses/td_loss"]) == 13
