"""Evaluation during training (--eval-frequency, --eval-epsilon, the best model) and Double DQN (--double-dqn),
in all three scripts: the values each evaluation logs, computed by hand; training untouched by it; the TD target
of both settings on networks whose online and target choices differ."""

import importlib
import os

import numpy as np
import pytest
import torch
from helpers import CountingEnv, run_dirs, run_script, scalars

CLASSIC = ["dqn.py", "dqn_polyak.py"]  # listed, not globbed: a script that goes missing fails its tests
SCRIPTS = [*CLASSIC, "dqn_atari.py"]
CARTPOLE = ["--learning-starts", "500", "--batch-size", "32", "--train-frequency", "4"]
ATARI = [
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


def module(script):
    return importlib.import_module(script[: -len(".py")])


def constant_network(mod, script, values):
    """A Q-network whose output is `values` whatever the observation: zero last layer, `values` as its bias."""
    net = mod.QNetwork(2) if script == "dqn_atari.py" else mod.QNetwork(3, 2, (4,))
    with torch.no_grad():
        net.layers[-1].weight.zero_()
        net.layers[-1].bias.copy_(torch.tensor(values))
    return net


def discounted(rewards, gamma):
    """G_t = Σ_k γ^k r_{t+k} for every t of one episode, written as the sum."""
    return [sum(gamma**k * r for k, r in enumerate(rewards[t:])) for t in range(len(rewards))]


# ---------------------------------------------------------------- what an evaluation measures
@pytest.mark.parametrize("script", CLASSIC)
def test_evaluation_values_by_hand(script, tmp_path, monkeypatch):
    """CountingEnv's episodes (some terminated, some truncated at 5 steps) against a network that says 3.5 for
    every state: q_estimate is 3.5 and discounted_return the mean G over the states kept, a truncated episode's last
    1/(1-γ) = 2 states left out."""
    monkeypatch.chdir(tmp_path)
    mod, gamma, seed, n = module(script), 0.5, 4, 6
    args = mod.parse_args(
        [
            "--env-id",
            "CountingEnv-v0",
            "--gamma",
            str(gamma),
            "--seed",
            str(seed),
            "--eval-episodes",
            str(n),
            "--eval-epsilon",
            "0",
        ]
    )
    returns, means = mod.evaluate(constant_network(mod, script, [3.5, -1.0]), args, "test")
    uid = seed + 100  # the evaluation's environment is seeded apart from training's
    lengths, kept = [], []
    for episode in range(n):
        length = CountingEnv.LENGTHS[(episode + uid) % 5]
        truncated = length > CountingEnv.MAX_STEPS
        rewards = [t + 10 * episode for t in range(1, min(length, CountingEnv.MAX_STEPS) + 1)]
        lengths.append(len(rewards))
        assert returns[episode] == sum(rewards)
        kept += discounted(rewards, gamma)[: len(rewards) - 2 * truncated]
    assert any(length == CountingEnv.MAX_STEPS for length in lengths) and min(lengths) < CountingEnv.MAX_STEPS
    assert len(returns) == n and means["episodic_length"] == pytest.approx(np.mean(lengths))
    assert means["episodic_return"] == pytest.approx(np.mean(returns))
    assert means["q_estimate"] == pytest.approx(3.5)
    assert means["discounted_return"] == pytest.approx(np.mean(kept))


@pytest.mark.parametrize("script", CLASSIC)
@pytest.mark.parametrize("num_envs", [1, 3])
def test_periodic_evaluation_steps_tags_and_best_model(script, num_envs, tmp_path):
    """Every --eval-frequency steps and at the end; CartPole's G is known from the episode's length; the best
    evaluation's network is saved, and --eval-only on it plays the same episode again."""
    run_script(
        script,
        *CARTPOLE,
        "--total-timesteps",
        "3000",
        "--num-envs",
        str(num_envs),
        "--eval-frequency",
        "1000",
        "--eval-episodes",
        "1",
        "--double-dqn",
        cwd=tmp_path,
    )
    (run_dir,) = run_dirs(tmp_path)
    logged, gamma = scalars(run_dir), 0.99
    steps = {1: [1000, 2000, 3000], 3: [1002, 2001, 3000]}[num_envs]  # the first step past each multiple
    evals = {
        tag: [v for s, v in logged[f"eval/{tag}"] if s in steps]
        for tag in ("episodic_return", "episodic_length", "q_estimate", "discounted_return")
    }
    assert [s for s, _ in logged["eval/episodic_return"]] == steps
    assert evals["episodic_return"] == evals["episodic_length"]  # CartPole pays 1 a step
    for length, g in zip(evals["episodic_length"], evals["discounted_return"]):
        length = int(length)
        assert length < 500 and g == pytest.approx(np.mean(discounted([1.0] * length, gamma)), rel=1e-5)
    assert all(np.isfinite(evals["q_estimate"]))

    best_value = max(evals["episodic_return"])
    best_step = steps[evals["episodic_return"].index(best_value)]
    model = torch.load(os.path.join(run_dir, f"{script[:-3]}_best.pt"), weights_only=True)
    checkpoint = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)
    assert model["best"] == checkpoint["best"] == dict(value=best_value, step=best_step)
    proc = run_script(
        script,
        "--eval-only",
        "--model-path",
        os.path.join(run_dir, f"{script[:-3]}_best.pt"),
        "--eval-episodes",
        "1",
        cwd=tmp_path,
    )
    assert f"mean return {best_value:.2f} " in proc.stdout


@pytest.mark.slow
@pytest.mark.parametrize("script", CLASSIC)
def test_evaluation_leaves_training_unchanged(script, tmp_path):
    flags = [*CARTPOLE, "--total-timesteps", "2500", "--seed", "3"]
    for name, extra in (("plain", []), ("evaluated", ["--eval-frequency", "500", "--eval-epsilon", "0.3"])):
        os.makedirs(tmp_path / name)
        run_script(script, *flags, *extra, cwd=tmp_path / name)
    (plain,), (evaluated,) = run_dirs(tmp_path / "plain"), run_dirs(tmp_path / "evaluated")
    plain, evaluated = scalars(plain), scalars(evaluated)
    assert len(evaluated["eval/episodic_return"]) == 5 and "eval/episodic_return" not in plain
    for tag in ("charts/episodic_return", "charts/epsilon", "losses/td_loss", "losses/q_values"):
        assert plain[tag] == evaluated[tag], tag


@pytest.mark.slow
@pytest.mark.parametrize("script", CLASSIC)
def test_the_best_evaluation_survives_a_resume(script, tmp_path):
    """A checkpoint's best value (here raised above anything the run can reach) is kept on a resume: no later
    evaluation replaces the best model."""
    flags = [*CARTPOLE, "--eval-frequency", "500", "--eval-episodes", "1", "--checkpoint-frequency", "1000"]
    run_script(script, *flags, "--total-timesteps", "2000", cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    best_path, checkpoint_path = os.path.join(run_dir, f"{script[:-3]}_best.pt"), os.path.join(run_dir, "checkpoint.pt")
    first_best = torch.load(best_path, weights_only=True)["best"]
    checkpoint = torch.load(checkpoint_path, weights_only=True)
    assert checkpoint["best"] == first_best and first_best["step"] <= 2000
    checkpoint["best"] = dict(value=1000.0, step=7)
    torch.save(checkpoint, checkpoint_path)
    run_script(script, "--resume", run_dir, "--total-timesteps", "3000", cwd=tmp_path)
    assert torch.load(checkpoint_path, weights_only=True)["best"] == dict(value=1000.0, step=7)
    assert torch.load(best_path, weights_only=True)["best"] == first_best  # not replaced by the resumed evaluations
    assert [s for s, _ in scalars(run_dir)["eval/episodic_return"]] == [500, 1000, 1500, 2000, 2500, 3000]


def test_atari_smoke_with_both_flags(tmp_path):
    """An Atari evaluation is a whole game, scored unclipped: its return is the game's, its G the clipped one's."""
    run_script(
        "dqn_atari.py",
        *ATARI,
        "--eval-frequency",
        "200",
        "--eval-episodes",
        "1",
        "--double-dqn",
        "--save-model",
        cwd=tmp_path,
    )
    (run_dir,) = run_dirs(tmp_path)
    logged = scalars(run_dir)
    for tag in ("episodic_return", "episodic_length", "q_estimate", "discounted_return"):
        assert [s for s, _ in logged[f"eval/{tag}"]] == [200, 400], tag  # the saved model's is the one at 400
        assert all(np.isfinite(v) for _, v in logged[f"eval/{tag}"])
    lengths = [v for _, v in logged["eval/episodic_length"]]
    assert min(lengths) > 5 * 8  # five lives of at least a few steps each: the whole game, not one life
    assert os.path.isfile(os.path.join(run_dir, "dqn_atari_best.pt"))
    assert torch.load(os.path.join(run_dir, "dqn_atari.pt"), weights_only=True)["args"]["double_dqn"]


# ---------------------------------------------------------------- the Double DQN target
@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("double_dqn", [False, True])
def test_td_target_by_hand(script, double_dqn, monkeypatch):
    """The online network prefers action 0 (1.0 vs 0.0), the target network action 1 (0.3 vs 0.7). DQN's target
    values s' at max_a Q(s', a; θ⁻) = 0.7; Double DQN at Q(s', argmax_a Q(s', a; θ); θ⁻) = 0.3. Done: no bootstrap."""
    mod = module(script)
    online, target = constant_network(mod, script, [1.0, 0.0]), constant_network(mod, script, [0.3, 0.7])
    obs = torch.zeros(2, 4, 84, 84, dtype=torch.uint8) if script == "dqn_atari.py" else torch.zeros(2, 3)
    batch = [obs, torch.tensor([0, 1]), torch.tensor([1.0, 2.0]), obs.clone(), torch.tensor([0.0, 1.0])]
    seen = []
    real_mse_loss = mod.F.mse_loss
    monkeypatch.setattr(mod.F, "mse_loss", lambda q, y: seen.append(y) or real_mse_loss(q, y))
    optimizer = torch.optim.SGD(online.parameters(), lr=0.0)
    extra = (False,) if script == "dqn_atari.py" else ()  # bf16
    mod.td_update(online, target, optimizer, batch, 0.9, double_dqn, *extra)
    (y,) = seen
    next_value = 0.3 if double_dqn else 0.7
    assert torch.allclose(y, torch.tensor([1.0 + 0.9 * next_value, 2.0]))
    assert not y.requires_grad  # no gradient flows through either network's part of the target
    assert all(p.grad is None for p in target.parameters())
    assert online.layers[-1].bias.grad is not None


# ---------------------------------------------------------------- the flags
@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize(
    "flags,message",
    [
        (["--eval-frequency", "-5"], "--eval-frequency must be 0 or more, got -5."),
        (["--eval-epsilon", "1.5"], "--eval-epsilon must be in [0, 1], got 1.5."),
    ],
)
def test_bad_evaluation_flags(script, flags, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    with pytest.raises(SystemExit) as exit_info:
        mod.main(mod.parse_args(flags))
    assert str(exit_info.value.code) == f"{script}: error: {message}"
    assert not os.path.exists(tmp_path / "runs")


@pytest.mark.parametrize("script", SCRIPTS)
def test_defaults_keep_cleanrls_algorithm(script):
    args = module(script).Args()
    assert args.eval_frequency == 0 and args.eval_epsilon is None and not args.double_dqn


@pytest.mark.slow
def test_the_evaluation_may_change_on_a_resume_but_double_dqn_may_not(tmp_path):
    run_script("dqn.py", *CARTPOLE, "--total-timesteps", "600", "--eval-frequency", "300", cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    proc = run_script("dqn.py", "--resume", run_dir, "--double-dqn", cwd=tmp_path, check=False)
    assert proc.returncode == 1 and "--double-dqn True differs from the checkpoint's False" in proc.stderr
    run_script("dqn.py", "--resume", run_dir, "--total-timesteps", "900", "--eval-frequency", "100", cwd=tmp_path)
    assert [s for s, _ in scalars(run_dir)["eval/episodic_return"]] == [300, 600, 700, 800, 900]
