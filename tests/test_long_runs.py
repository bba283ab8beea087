"""Long runs survive: periodic atomic checkpoints, resume, Ctrl-C/SIGTERM, bad checkpoints; all three scripts."""

import importlib
import os
import random
import signal
import subprocess
import sys
import time

import pytest
import torch
from helpers import ROOT, run_dirs, run_script, scalars

pytestmark = pytest.mark.slow  # the fast tier (pytest -m 'not slow') leaves these out

CLASSIC = [
    "--total-timesteps",
    "3000",
    "--learning-starts",
    "500",
    "--batch-size",
    "32",
    "--train-frequency",
    "4",
    "--buffer-size",
    "5000",
]
ATARI = [
    "--total-timesteps",
    "600",
    "--learning-starts",
    "200",
    "--buffer-size",
    "1000",
    "--train-frequency",
    "4",
    "--target-network-frequency",
    "100",
    "--checkpoint-buffer",
]
FLAGS = {"dqn.py": CLASSIC, "dqn_polyak.py": CLASSIC, "dqn_atari.py": ATARI}
SCRIPTS = list(FLAGS)


def flags(script, total=None, every=None):
    out = list(FLAGS[script])
    total = total or int(out[1])
    out[1] = str(total)
    return out + ["--checkpoint-frequency", str(every or total // 3)]


def module(script):
    return importlib.import_module(script[:-3])


def same_state(a, b):
    """Two state dicts (nested: an optimizer's too) equal bit for bit."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    return a == b


def start_and_wait_for_a_checkpoint(script, tmp_path, every, **popen):
    """A run too long to end during a test, returned once its first checkpoint is on disk."""
    cmd = [sys.executable, os.path.join(ROOT, script), "--no-cuda", *flags(script, total=10**7, every=every)]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1"), **popen)
    deadline = time.time() + 300
    while not list(tmp_path.glob("runs/*/checkpoint.pt")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert list(tmp_path.glob("runs/*/checkpoint.pt")) and proc.poll() is None, "no checkpoint while the run went on"
    return proc


@pytest.mark.parametrize("script", SCRIPTS)
def test_killed_run_resumes_with_one_continuous_step_axis(script, tmp_path):
    every = 2000 if script != "dqn_atari.py" else 150
    proc = start_and_wait_for_a_checkpoint(script, tmp_path, every, stdout=subprocess.DEVNULL)
    time.sleep(random.uniform(0, 1.5))  # anywhere after the first checkpoint, a write in progress included
    proc.kill()
    proc.wait()
    (run_dir,) = run_dirs(tmp_path)
    step = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True, mmap=True)["global_step"]
    assert step > 0 and step % every == 0
    total = step + 3 * every  # the run was to go on to 10M steps: resumed and ended sooner
    proc = run_script(script, "--resume", run_dir, "--total-timesteps", str(total), cwd=tmp_path)
    assert f"resumed at step {step:,}" in proc.stdout
    assert run_dirs(tmp_path) == [run_dir]  # the same run directory, no new one
    logged = scalars(run_dir)
    assert [s for s, _ in logged["charts/SPS"]] == list(range(100, total + 1, 100))  # each step once, none missing
    learning_starts = int(FLAGS[script][3])
    assert [s for s, _ in logged["losses/td_loss"]] == list(range(learning_starts + 100, total + 1, 100))
    assert not list(tmp_path.glob("runs/*/*.tmp"))


@pytest.mark.parametrize("script", SCRIPTS)
def test_resume_restores_weights_optimizer_and_memory_bit_for_bit(script, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    mod.main(mod.parse_args([*flags(script), "--no-cuda"]))
    (run_dir,) = run_dirs(tmp_path)
    saved = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)
    # resume the finished run for one more step, which crosses no training or target period: nothing is
    # trained, everything is restored, and the memory takes the step's transition
    total = str(saved["global_step"] + 1)
    out = mod.main(mod.parse_args(["--resume", run_dir, "--total-timesteps", total, "--no-cuda"]))
    assert same_state(out["q_network"].state_dict(), saved["q_network"])
    assert same_state(out["target_network"].state_dict(), saved["target_network"])
    assert same_state(out["optimizer"].state_dict(), saved["optimizer"])
    memory, saved_memory = out["replay_buffer"], saved["replay_buffer"]
    n = saved_memory["count"]  # dqn_atari.py's memory also takes the new episodes' first frames: one entry more
    assert 0 < n < out["replay_buffer"].capacity
    assert memory.count == n + 1 + (script == "dqn_atari.py")
    arrays = [k for k, v in saved_memory.items() if isinstance(v, torch.Tensor)]
    assert len(arrays) == 5  # obs or frames, ...; the rest are numbers, restored too
    assert all(memory.state_dict()[k] == v for k, v in saved_memory.items() if k not in (*arrays, "pos", "count"))
    assert all(torch.equal(torch.from_numpy(getattr(memory, k)[:n]), saved_memory[k][:n]) for k in arrays)


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the failed run's log writer
@pytest.mark.parametrize("fails", [False, True])
def test_main_gives_the_signal_handlers_back(script, fails, tmp_path, monkeypatch):
    """In-process callers (notebooks, tests) get their own Ctrl-C and SIGTERM handling back after a run, also
    after one that raised in the loop."""
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    if fails:
        monkeypatch.setattr(mod, "td_update", lambda *a: 1 / 0)
    mine = lambda signum, frame: None
    before = {sig: signal.signal(sig, mine) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if fails:
            with pytest.raises(ZeroDivisionError):
                mod.main(mod.parse_args([*flags(script, total=600), "--no-cuda"]))
        else:
            mod.main(mod.parse_args([*flags(script, total=600), "--no-cuda"]))
        assert signal.getsignal(signal.SIGINT) is mine and signal.getsignal(signal.SIGTERM) is mine
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


@pytest.mark.parametrize("script", [s for s in SCRIPTS if s != "dqn_atari.py"])
def test_resumed_run_makes_the_same_updates_as_an_uninterrupted_one(script, tmp_path, monkeypatch):
    """With the memory checkpointed, 2N steps in one go and N steps then resumed to 2N are identical
    here because the checkpoint (at N = 1000, a multiple of 10) falls right after a reset step of
    FixedEpisodeEnv, whose episodes are all the same: the resumed run's fresh episode is the one the
    uninterrupted run was about to play. What a resume cannot give back in general is the episodes in
    progress at the checkpoint (env state is not saved): on CartPole the two runs would part there.
    Wall-clock SPS differs too; it is not compared."""
    mod = module(script)
    common = [
        "--env-id",
        "FixedEpisodeEnv-v0",
        "--learning-starts",
        "200",
        "--batch-size",
        "16",
        "--train-frequency",
        "2",
        "--buffer-size",
        "3000",
        "--checkpoint-frequency",
        "1000",
        "--no-cuda",
    ]
    # ε falls over the first 300 steps in both (a resume keeps the schedule of the run's first length)
    results = {}
    for name, runs in (
        ("straight", [["--total-timesteps", "2000", "--exploration-fraction", "0.15"]]),
        (
            "resumed",
            [
                ["--total-timesteps", "1000", "--exploration-fraction", "0.3"],
                ["--total-timesteps", "2000", "--resume", "RUN"],
            ],
        ),
    ):
        os.makedirs(tmp_path / name)
        monkeypatch.chdir(tmp_path / name)
        for extra in runs:
            if "RUN" in extra:
                extra[extra.index("RUN")] = run_dirs(tmp_path / name)[0]
            out = mod.main(mod.parse_args(common + extra))
        (run_dir,) = run_dirs(tmp_path / name)
        results[name] = (out, scalars(run_dir))
    (a, logs_a), (b, logs_b) = results["straight"], results["resumed"]
    for tag in ("losses/td_loss", "losses/q_values", "charts/episodic_return", "charts/epsilon"):
        assert logs_a[tag] == logs_b[tag], tag
    assert len(logs_a["losses/td_loss"]) == 18
    assert same_state(a["q_network"].state_dict(), b["q_network"].state_dict())
    assert same_state(a["optimizer"].state_dict(), b["optimizer"].state_dict())


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_checkpoints_and_prints_the_resume_command(script, signum, tmp_path):
    every = 500 if script != "dqn_atari.py" else 100
    proc = start_and_wait_for_a_checkpoint(
        script, tmp_path, every, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )  # in the loop: the handlers are in place
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err
    (run_dir,) = run_dirs(tmp_path)
    run = os.path.join("runs", os.path.basename(run_dir))
    assert f"resume with: python {os.path.join(ROOT, script)} --resume {run}" in out
    step = torch.load(tmp_path / run / "checkpoint.pt", weights_only=True)["global_step"]
    assert step > every and f"checkpoint written at step {step:,}" in out
    assert "Traceback" not in err


@pytest.mark.parametrize("script", SCRIPTS)
def test_bad_checkpoints_are_refused_with_a_sentence(script, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    mod.main(mod.parse_args([*flags(script), "--no-cuda"]))
    (run_dir,) = run_dirs(tmp_path)
    good = open(os.path.join(run_dir, "checkpoint.pt"), "rb").read()
    (tmp_path / "truncated.pt").write_bytes(good[: len(good) // 2])
    (tmp_path / "corrupted.pt").write_bytes(b"\x00" * 4096 + good[4096:])
    saved = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)
    *_, last = saved["q_network"]  # another network: one without the last layer's bias
    torch.save(
        {**saved, "q_network": {k: v for k, v in saved["q_network"].items() if k != last}}, tmp_path / "other.pt"
    )
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    cases = [
        ("truncated.pt", "is not a readable checkpoint"),
        ("corrupted.pt", "is not a readable checkpoint"),
        ("other.pt", f"the checkpoint's q_network is not this QNetwork: its {last} is absent there"),
        ("foreign.pt", "is not a checkpoint of these DQN scripts: it holds no flags and network."),
        ("missing.pt", "does not exist"),
    ]
    for name, message in cases:
        with pytest.raises(SystemExit) as exit_info:
            mod.main(mod.parse_args(["--resume", name]))
        text = str(exit_info.value.code)
        assert text.startswith(f"{script}: error: ") and message in text and "\n" not in text, name
    with pytest.raises(SystemExit) as exit_info:
        mod.main(mod.parse_args(["--resume", run_dir, "--learning-rate", "0.5"]))
    assert "--learning-rate 0.5 differs from the checkpoint's" in str(exit_info.value.code)


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_finished_run_is_extended_and_its_checkpoint_evaluates(script, tmp_path):
    total = int(FLAGS[script][1])
    run_script(script, *flags(script), cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    run_script(script, "--resume", run_dir, "--total-timesteps", str(total + 300), cwd=tmp_path)
    logged = scalars(run_dir)
    assert [s for s, _ in logged["charts/SPS"]] == list(range(100, total + 301, 100))
    assert logged["charts/epsilon"][-1][1] == pytest.approx(
        float(module(script).Args().end_e)
    )  # schedule kept its length
    proc = run_script(
        script,
        "--eval-only",
        "--model-path",
        os.path.join(run_dir, "checkpoint.pt"),
        "--eval-episodes",
        "1",
        cwd=tmp_path,
    )
    assert "mean return" in proc.stdout


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_resume_without_the_memory_refills_it_before_learning(script, tmp_path):
    total, learning_starts = int(FLAGS[script][1]), int(FLAGS[script][3])
    run_script(script, *flags(script), "--no-checkpoint-buffer", cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    run_script(script, "--resume", run_dir, "--total-timesteps", str(total + learning_starts + 300), cwd=tmp_path)
    steps = [s for s, _ in scalars(run_dir)["losses/td_loss"]]
    # learning pauses for learning_starts steps after the resume, then goes on
    assert steps == list(range(learning_starts + 100, total + 1, 100)) + list(
        range(total + learning_starts + 100, total + learning_starts + 301, 100)
    )


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_resume_takes_the_flags_as_typed(script, tmp_path, monkeypatch):
    """A flag typed at its default value is typed all the same: --total-timesteps equal to the default extends the
    run to it, and an algorithm flag at its default, unlike the checkpoint's, is refused."""
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    default = mod.Args()
    changed = str(default.learning_rate * 2)
    mod.main(mod.parse_args([*flags(script, total=600), "--learning-rate", changed, "--no-cuda"]))
    (run_dir,) = run_dirs(tmp_path)
    args = mod.parse_args(["--resume", run_dir, "--total-timesteps", str(default.total_timesteps)])
    assert args.total_timesteps == default.total_timesteps and args.learning_rate == float(changed)
    assert mod.parse_args(["--resume", run_dir]).total_timesteps == 600  # not typed: the checkpoint's
    with pytest.raises(SystemExit) as exit_info:
        mod.main(mod.parse_args(["--resume", run_dir, "--learning-rate", str(default.learning_rate)]))
    assert f"--learning-rate {default.learning_rate} differs from the checkpoint's {float(changed)}" in str(
        exit_info.value.code
    )


@pytest.mark.parametrize("script", ["dqn.py", "dqn_atari.py"])
def test_the_target_is_updated_once_per_period_crossed(script, tmp_path, monkeypatch):
    """4 envs and a period of 2 steps cross two periods a loop iteration: two updates, each with τ."""
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    taus = []
    monkeypatch.setattr(mod, "update_target", lambda target, online, tau: taus.append(tau))
    mod.main(
        mod.parse_args(
            [
                *flags(script, total=400),
                "--num-envs",
                "4",
                "--target-network-frequency",
                "2",
                "--tau",
                "0.5",
                "--checkpoint-frequency",
                "0",
                "--no-cuda",
            ]
        )
    )
    learning_starts = int(FLAGS[script][3])
    assert taus == [0.5] * ((400 - learning_starts) // 2)
