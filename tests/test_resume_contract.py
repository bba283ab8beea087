"""Copy, change, resume: part 1 declares what a run is (a flag's check and resume rule, the memory's fields, the
network's parameters), part 2 obeys, and a resume continues exactly or refuses in one sentence."""

import importlib
import importlib.util
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from helpers import ROOT, run_dirs, run_script, scalars

SCRIPTS = ["dqn.py", "dqn_polyak.py", "dqn_atari.py"]
TINY = {
    "dqn.py": ["--total-timesteps", "300", "--learning-starts", "200", "--batch-size", "32"],
    "dqn_polyak.py": ["--total-timesteps", "300", "--learning-starts", "200", "--batch-size", "32"],
    "dqn_atari.py": ["--total-timesteps", "300", "--learning-starts", "200", "--buffer-size", "1000"],
}


def copy_with(script: str, folder, name: str, *edits) -> object:
    """A copy of the script, named NAME.py in `folder`, with part 1 edited as a learner would (old, new), loaded."""
    text = open(os.path.join(ROOT, script), encoding="utf-8").read()
    for old, new in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = folder / f"{name}.py"
    path.write_text(text, encoding="utf-8")
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def refusal(mod, argv) -> str:
    with pytest.raises(SystemExit) as exit_info:
        mod.main(mod.parse_args(argv))
    text = str(exit_info.value.code)
    assert text.startswith(f"{mod.SCRIPT}: error: ") and "\n" not in text, text
    return text


NEW_FLAG = (
    "    seed: int = 1  # the seed of python, numpy, torch and the environments\n",
    "    seed: int = 1  # the seed of python, numpy, torch and the environments\n"
    "    clip_limit: float = 5.0  # a learner's new flag\n",
)
NEW_FLAG_LINE = (
    '    "cuda": ("kept",),\n',
    '    "cuda": ("kept",),\n    "clip_limit": ("run", lambda v, a: 0 < v <= 100, "in (0, 100]"),\n',
)


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_a_new_flag_is_declared_in_part_1_alone(script, tmp_path, monkeypatch):
    """Args and FLAGS edited, part 2 untouched: the bad value is refused, the value is saved, the resume rule holds."""
    monkeypatch.chdir(tmp_path)
    mod = copy_with(script, tmp_path, f"flag_{script[:-3]}", NEW_FLAG, NEW_FLAG_LINE)
    assert refusal(mod, ["--clip-limit", "-1"]).endswith("--clip-limit must be in (0, 100], got -1.0.")
    assert not os.path.exists(tmp_path / "runs")
    mod.main(mod.parse_args([*TINY[script], "--clip-limit", "7", "--no-cuda"]))
    (run_dir,) = run_dirs(tmp_path)
    assert torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)["args"]["clip_limit"] == 7.0
    assert mod.parse_args(["--resume", run_dir]).clip_limit == 7.0  # "run": the run's own
    text = refusal(mod, ["--resume", run_dir, "--total-timesteps", "400", "--clip-limit", "3"])
    assert "--clip-limit 3.0 differs from the checkpoint's 7.0" in text
    # a field of Args without its FLAGS line stops the copy at start-up, before anything is parsed or made
    forgot = copy_with(script, tmp_path, f"forgot_{script[:-3]}", NEW_FLAG)
    with pytest.raises(SystemExit) as exit_info:
        forgot.parse_args([])
    assert "--clip-limit is in Args or FLAGS, not both" in str(exit_info.value.code)


def test_part_2_holds_no_flag_name():
    """What a flag is and what a resume does with it is part 1's FLAGS: part 2 names no flag in a string."""
    text = open(os.path.join(ROOT, "dqn.py"), encoding="utf-8").read()
    part2 = text[text.index("# " + "=" * 64 + " part 2") :]
    import dqn_atari

    names = {name for mod in (importlib.import_module("dqn"), dqn_atari) for name in mod.FLAGS}
    assert not [name for name in names if f'"{name}"' in part2 or f"'{name}'" in part2]
    assert "NETWORK" not in text and "bytes_per_entry" not in text


@pytest.mark.parametrize("script", ["dqn.py", "dqn_atari.py"])
def test_the_memory_saves_every_field_and_refuses_another(script):
    """A learner's new scalar (a running maximum priority) and new array are saved and restored; a checkpoint of a
    memory without them is refused, naming the field, instead of leaving zeros or the initial value."""
    mod = importlib.import_module(script[:-3])
    make = (lambda: mod.ReplayBuffer(8, (2,), "cpu")) if script == "dqn.py" else lambda: mod.ReplayBuffer(8, 1, "cpu")
    memory = make()
    memory.max_priority = np.float64(1.1967)
    memory.priorities = np.arange(8, dtype=np.float32)
    memory.pos = 3
    path = "/dev/shm/memory.pt" if os.path.isdir("/dev/shm") else "memory.pt"
    torch.save(memory.state_dict(), path)
    saved = torch.load(path, weights_only=True)
    os.remove(path)
    fresh = make()
    fresh.max_priority = 1.0
    fresh.priorities = np.zeros(8, dtype=np.float32)
    fresh.load_state_dict(saved)
    assert fresh.max_priority == 1.1967 and fresh.pos == 3 and fresh.priorities.tolist() == list(range(8))
    with pytest.raises(ValueError, match="it has a field `max_priority`, which this ReplayBuffer lacks"):
        make().load_state_dict(saved)
    older = make()
    with pytest.raises(ValueError, match="it has no field `max_priority`, which this ReplayBuffer has"):
        fresh.load_state_dict(older.state_dict())
    bigger = mod.ReplayBuffer(16, (2,), "cpu") if script == "dqn.py" else mod.ReplayBuffer(16, 1, "cpu")
    with pytest.raises(ValueError, match=r"its field `\w+` is torch\.\w+ \(8, .*where this ReplayBuffer has .*\(16, "):
        bigger.load_state_dict(make().state_dict())


def test_a_second_signal_before_any_checkpoint_says_so(tmp_path, monkeypatch, capsys):
    """The first Ctrl-C promises a checkpoint after the step; a second quits at once and says what is on disk."""
    import dqn

    monkeypatch.setattr(dqn.os, "_exit", lambda status: (_ for _ in ()).throw(SystemExit(status)))
    logger = dqn.Logger(dqn.Args(), str(tmp_path))
    with dqn.Run(str(tmp_path), {}, np.random.default_rng(0), logger, 1.0) as run:
        run.handle(signal.SIGINT, None)
        with pytest.raises(SystemExit) as exit_info:
            run.handle(signal.SIGINT, None)
    out = capsys.readouterr().out
    assert exit_info.value.code == 130 and "SIGINT: the run stops after this step, with a checkpoint" in out
    assert "SIGINT again: quitting at once, without a checkpoint of this step; no checkpoint of this run exists" in out


@pytest.mark.slow
def test_a_resume_keeps_the_runs_flags_and_a_copy_of_the_script_resumes_it(tmp_path):
    """A run with --save-model, --capture-video, --checkpoint-frequency, --no-checkpoint-buffer and --torch-threads,
    resumed by a renamed copy of dqn.py with only --total-timesteps typed: all kept, its videos numbered on from the
    episode it stopped at (none overwritten); then the model given to --resume, to --eval-only of dqn_polyak.py."""
    flags = ["--learning-starts", "300", "--batch-size", "32", "--eval-episodes", "2", "--torch-threads", "1"]
    flags += ["--save-model", "--capture-video", "--checkpoint-frequency", "400", "--no-checkpoint-buffer"]
    run_script("dqn.py", "--total-timesteps", "1200", *flags, cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    saved = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)
    videos = tmp_path / "videos" / os.path.basename(run_dir)
    before = {f: os.stat(videos / f).st_mtime_ns for f in os.listdir(videos)}
    playing = f"episode-{saved['first_env_episodes']}.mp4"  # cut short by the end: the resume plays it again
    shutil.copy(os.path.join(ROOT, "dqn.py"), tmp_path / "my_dqn.py")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "my_dqn.py", "--resume", run_dir, "--total-timesteps", "2400"]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "resumed at step 1,200" in proc.stdout, proc.stderr
    assert "part 1" not in proc.stdout  # the same code, under another name
    args = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)["args"]
    assert args["save_model"] and args["capture_video"] and args["checkpoint_frequency"] == 400
    assert not args["checkpoint_buffer"] and args["torch_threads"] == 1 and args["cuda"] is False
    assert torch.load(os.path.join(run_dir, "dqn.pt"), weights_only=True)["global_step"] == 2400
    assert "the checkpoint holds no replay memory" in proc.stdout  # --no-checkpoint-buffer, kept
    after = {f: os.stat(videos / f).st_mtime_ns for f in os.listdir(videos)}
    assert all(after[f] == t for f, t in before.items() if f != playing), "a resumed run overwrote an older video"
    resumed = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)["first_env_episodes"]
    assert resumed > saved["first_env_episodes"]  # counted on, so that a video's number is its episode's
    assert all(int(f[len("episode-") : -len(".mp4")]) >= saved["first_env_episodes"] for f in set(after) - set(before))
    model = os.path.join(run_dir, "dqn.pt")
    proc = run_script("dqn.py", "--resume", model, cwd=tmp_path, check=False)
    assert proc.returncode == 1 and proc.stderr.strip() == (
        f"dqn.py: error: --resume {model} is a saved model, not a checkpoint: evaluate it with --eval-only "
        f"--model-path {model}, or resume its run directory."
    )
    proc = run_script("dqn_polyak.py", "--eval-only", "--model-path", model, "--eval-episodes", "2", cwd=tmp_path)
    assert "mean return" in proc.stdout and "not the code that wrote" in proc.stdout  # the same MLP


@pytest.mark.slow
def test_an_interrupt_during_the_final_evaluation(tmp_path, monkeypatch, capsys):
    """One Ctrl-C during --save-model's final evaluation lets it finish and saves the model; two quit at once,
    leaving the checkpoint of the last step, whose resume does the evaluation and saves the model."""
    import dqn

    flags = ["--total-timesteps", "500", "--learning-starts", "300", "--batch-size", "32", "--save-model"]
    flags += ["--eval-episodes", "500", "--eval-epsilon", "1", "--checkpoint-frequency", "500"]  # random: 2 s
    for signals in (1, 2):
        folder = tmp_path / str(signals)
        folder.mkdir()
        cmd = [sys.executable, os.path.join(ROOT, "dqn.py"), "--no-cuda", *flags]
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(cmd, cwd=folder, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for line in proc.stdout:
            if "100.0%" in line:  # the last progress line: the final evaluation starts
                break
        for _ in range(signals):
            proc.send_signal(signal.SIGINT)
            time.sleep(0.3)  # two signals at once could be handled as one
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 130 and "Traceback" not in err, err
        (run_dir,) = run_dirs(folder)
        model = os.path.join(run_dir, "dqn.pt")
        monkeypatch.chdir(folder)
        if signals == 1:
            assert "model saved to" in out and torch.load(model, weights_only=True)["global_step"] == 500
            assert len(scalars(run_dir)["eval/episodic_return"]) == 500
        else:
            assert (
                "SIGINT again: quitting at once, without a checkpoint of this step; the checkpoint of step 500" in out
            )
            resume = re.search(r"is intact; resume with: (.*)$", out, re.MULTILINE)[1]
            assert resume.endswith(f"--resume {os.path.join('runs', os.path.basename(run_dir))}")
            assert not os.path.exists(model)
            capsys.readouterr()
            dqn.main(dqn.parse_args(["--resume", run_dir]))
            out = capsys.readouterr().out
            assert "resumed at step 500" in out and "model saved to" in out
            assert torch.load(model, weights_only=True)["global_step"] == 500
        with pytest.raises(SystemExit) as exit_info:
            dqn.main(dqn.parse_args(["--resume", run_dir]))
        assert exit_info.value.code == 0 and "is complete at step 500" in capsys.readouterr().out


def test_a_changed_activation_loads_and_says_that_part_1_differs(tmp_path, monkeypatch, capsys):
    """Same parameter names and shapes, another forward: the model evaluates, and one line says the code differs."""
    monkeypatch.chdir(tmp_path)
    import dqn

    model = {"args": vars(dqn.Args()), "part1": dqn.PART1, "q_network": dqn.QNetwork(4, 2, (120, 84)).state_dict()}
    torch.save(model, "model.pt")  # as dqn.py saves one
    dqn.main(dqn.parse_args(["--eval-only", "--model-path", "model.pt", "--eval-episodes", "1", "--no-cuda"]))
    assert "part 1" not in capsys.readouterr().out
    mod = copy_with(
        "dqn.py",
        tmp_path,
        "tanh_dqn",
        ("            layers.append(nn.ReLU())\n", "            layers.append(nn.Tanh())\n"),
    )
    mod.main(mod.parse_args(["--eval-only", "--model-path", "model.pt", "--eval-episodes", "1", "--no-cuda"]))
    out = capsys.readouterr().out
    assert "note: part 1 of tanh_dqn.py is not the code that wrote model.pt" in out and "mean return" in out
