"""Faults a user hits: names that break saving, two runs in one second, stale temporary files, an evaluation on
the wrong environment, unpinned packages, a full disk; all three scripts."""

import importlib
import importlib.metadata
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from helpers import ROOT, run_dirs, run_script

SCRIPTS = ["dqn.py", "dqn_polyak.py", "dqn_atari.py"]
# the tests that run whole scripts take dqn.py for dqn_polyak.py too: their plumbing is the same text
# (`diff dqn.py dqn_polyak.py` shows only the target update)
RUNNING = ["dqn.py", "dqn_atari.py"]
TINY = {
    "dqn.py": ["--total-timesteps", "300", "--learning-starts", "200", "--batch-size", "32"],
    "dqn_polyak.py": ["--total-timesteps", "300", "--learning-starts", "200", "--batch-size", "32"],
    "dqn_atari.py": ["--total-timesteps", "300", "--learning-starts", "200", "--buffer-size", "1000"],
}


def module(script):
    return importlib.import_module(script[: -len(".py")])


def refusal(mod, argv) -> str:
    with pytest.raises(SystemExit) as exit_info:
        mod.main(mod.parse_args(argv))
    text = str(exit_info.value.code)
    assert text.startswith(f"{mod.SCRIPT}: error: ") and "\n" not in text
    return text


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("name", ["a/b", "", "..", "."])
def test_an_exp_name_that_cannot_be_a_file_name_is_refused_before_training(script, name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    text = refusal(module(script), ["--exp-name", name, "--save-model"])
    assert "--exp-name must be a file name" in text and not os.path.exists(tmp_path / "runs")


@pytest.mark.slow
@pytest.mark.parametrize("script", RUNNING)
def test_runs_started_in_the_same_second_get_their_own_directories(script, tmp_path):
    """Two processes started together, and every name they could take in the next 20 s already taken: each run
    gets a directory of its own, suffixed, with its own TensorBoard file and checkpoint."""
    env_id = "BreakoutNoFrameskip-v4" if script == "dqn_atari.py" else "CartPole-v1"
    now = int(time.time())
    for t in range(now, now + 20):
        os.makedirs(tmp_path / "runs" / f"{env_id}__same__1__{t}")
    cmd = [sys.executable, os.path.join(ROOT, script), "--no-cuda", *TINY[script], "--exp-name", "same"]
    procs = [
        subprocess.Popen(
            cmd,
            cwd=tmp_path,
            env=dict(os.environ, OMP_NUM_THREADS="1"),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    assert [p.wait(timeout=300) for p in procs] == [0, 0], [p.stderr.read() for p in procs]
    written = [d for d in run_dirs(tmp_path) if os.listdir(d)]
    assert len(written) == 2 and all(re.search(r"__\d+-\d+$", d) for d in written)
    for d in written:
        assert len([f for f in os.listdir(d) if f.startswith("events.out")]) == 1 and "checkpoint.pt" in os.listdir(d)


@pytest.mark.slow
@pytest.mark.parametrize("script", RUNNING)
def test_a_resume_removes_a_checkpoint_write_left_half_done(script, tmp_path):
    run_script(script, *TINY[script], cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    stale = os.path.join(run_dir, "checkpoint.pt.tmp")
    with open(stale, "wb") as f:  # what a second Ctrl-C during a slow write leaves
        f.write(b"\0" * 100000)
    run_script(script, "--resume", run_dir, "--total-timesteps", "400", cwd=tmp_path)
    assert not os.path.exists(stale) and os.path.exists(os.path.join(run_dir, "checkpoint.pt"))


@pytest.mark.parametrize("script", SCRIPTS)
def test_eval_only_refuses_another_environment_than_the_models(script, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    trained, other = (
        ("BreakoutNoFrameskip-v4", "PongNoFrameskip-v4") if script == "dqn_atari.py" else ("CartPole-v1", "Acrobot-v1")
    )
    network = mod.QNetwork(4) if script == "dqn_atari.py" else mod.QNetwork(4, 2, (120, 84))
    torch.save(
        dict(args=vars(mod.Args(env_id=trained)), q_network=network.state_dict()),
        "model.pt",
    )
    text = refusal(mod, ["--eval-only", "--model-path", "model.pt", "--env-id", other])
    assert f"--env-id {other} differs from the model's {trained}" in text
    assert mod.parse_args(["--eval-only", "--model-path", "model.pt"]).env_id == trained  # not typed: the model's


@pytest.mark.parametrize("script", ["dqn.py", "dqn_atari.py"])
def test_the_suggested_buffer_size_can_be_pasted(script, tmp_path, monkeypatch):
    """A memory a little larger than what is available (NumPy reserves it, untouched): refused, with a size that
    fits. The check counts the memory's own arrays, so it holds for whatever fields a learner gives it."""
    monkeypatch.chdir(tmp_path)
    mod = module(script)
    small = mod.ReplayBuffer(1000, (4,), "cpu") if script == "dqn.py" else mod.ReplayBuffer(1000, 1, "cpu")
    per_entry = sum(a.nbytes for a in vars(small).values() if isinstance(a, np.ndarray)) / 1000
    with open("/proc/meminfo") as f:
        available = [int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:")][0]
    size = int((available - 0.5e9) / per_entry)
    text = refusal(mod, ["--buffer-size", str(size)])
    assert f"--buffer-size {size:,} needs" in text and not os.path.exists(tmp_path / "runs")
    suggested = re.search(r"\(e\.g\. --buffer-size (\S+)\)", text)[1]
    assert mod.parse_args(["--buffer-size", suggested]).buffer_size == int(suggested) > 0
    assert int(suggested) * per_entry + 1e9 <= available


@pytest.mark.slow
@pytest.mark.parametrize("script", RUNNING)
def test_a_memory_larger_than_the_machine_is_one_sentence(script, tmp_path):
    """More than NumPy can even reserve (a MemoryError where the kernel refuses it), or more than is available."""
    proc = run_script(script, "--buffer-size", "100000000000", cwd=tmp_path, check=False)
    last = proc.stderr.splitlines()[-1]  # after ale-py's banner on Atari
    assert proc.returncode == 1 and last.startswith(f"{script}: error: --buffer-size 100,000,000,000 needs ")
    assert "lower" in last and "Traceback" not in proc.stderr and not os.path.exists(tmp_path / "runs")


@pytest.mark.parametrize("files", [["requirements.txt"], ["requirements.txt", "requirements-dev.txt"]])
def test_requirements_pin_everything_they_pull_in(files):
    """Every package the pinned ones require (with the markers of this Python) is pinned too, at the version
    installed here: a fresh `pip install -r requirements.txt` (or -dev.txt, which includes it) gets exactly the
    tested versions. The user's requirements.txt holds what the scripts need, not wandb nor the tests' tools."""
    pins = {}
    for file in files:
        for line in open(os.path.join(ROOT, file)):
            if line.strip() and not line.startswith(("#", "-r ")):
                name, version = line.split("==")
                pins[re.sub(r"[-_.]+", "-", name.strip().lower())] = version.strip()
    if files == ["requirements.txt"]:
        assert not pins.keys() & {"wandb", "pytest", "ruff", "matplotlib"}
    else:
        assert "-r requirements.txt\n" in open(os.path.join(ROOT, "requirements-dev.txt")).readlines()
    missing, todo, seen = set(), list(pins), set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        for requirement in importlib.metadata.requires(name) or []:
            spec, _, marker = requirement.partition(";")
            if marker and not eval_marker(marker):
                continue
            dependency = re.sub(r"[-_.]+", "-", re.split(r"[ <>=!~\[(]", spec.strip())[0].lower())
            if dependency not in pins:
                missing.add(dependency)
            todo.append(dependency)
    assert not missing, f"pulled in but not pinned: {sorted(missing)}"
    for name, version in pins.items():
        assert importlib.metadata.version(name).split("+")[0] == version, name  # +cpu: a local build of it


def eval_marker(marker: str) -> bool:
    from packaging.markers import Marker  # packaging comes with the pinned requirements

    return Marker(marker).evaluate({"extra": ""})


@pytest.fixture
def small_disk(tmp_path):
    """mount(size) gives a directory on a tmpfs of that size (root only, as CI runs), unmounted after the test."""
    mounted = []

    def mount(size: str):
        path = tmp_path / f"disk{len(mounted)}"
        path.mkdir()
        if subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
        ).returncode:
            pytest.skip("a small tmpfs needs root to mount (CI runs as root)")
        mounted.append(path)
        return path

    yield mount
    for path in mounted:
        subprocess.run(["umount", "-l", str(path)])


FULL = {
    "dqn.py": [
        "--total-timesteps",
        "5000",
        "--learning-starts",
        "500",
        "--batch-size",
        "32",
        "--checkpoint-frequency",
        "1000",
    ],
    "dqn_atari.py": [
        "--total-timesteps",
        "600",
        "--learning-starts",
        "200",
        "--buffer-size",
        "1000",
        "--checkpoint-frequency",
        "200",
    ],
}
ALE_BANNER = ("A.L.E: Arcade Learning Environment (version 0.12.1+8a8fafb)", "[Powered by Stella]")  # on stderr
# a disk too small for the first checkpoint, and one that holds the first but not the second
SIZES = {"dqn.py": ("200k", "1200k"), "dqn_atari.py": ("2m", "40m")}


@pytest.mark.slow
@pytest.mark.parametrize("script", ["dqn.py", "dqn_atari.py"])
@pytest.mark.parametrize("which", [0, 1])
def test_a_full_disk_gets_one_sentence_and_leaves_no_partial_file(script, which, small_disk):
    disk = small_disk(SIZES[script][which])
    proc = run_script(script, *FULL[script], cwd=disk, check=False)
    (run_dir,) = run_dirs(disk)
    lines = [line for line in proc.stderr.strip().splitlines() if line not in ALE_BANNER]
    assert "Traceback" not in proc.stderr and not list(disk.glob("runs/*/*.tmp"))
    assert proc.returncode == 1 and len(lines) == 1
    assert lines[0].startswith(f"{script}: error: could not write the checkpoint of step")
    assert "No space left on device" in lines[0]
    if which == 0:
        assert "no checkpoint of this run exists" in lines[0] and not os.path.exists(f"{run_dir}/checkpoint.pt")
    else:  # the first checkpoint stayed whole, and the sentence says which step it holds
        step = torch.load(f"{run_dir}/checkpoint.pt", weights_only=True)["global_step"]
        resume = f"python {os.path.join(ROOT, script)} --resume runs/{os.path.basename(run_dir)}"
        assert f"make room; the checkpoint of step {step:,} is intact; resume with: {resume}" in lines[0]


@pytest.mark.slow
def test_a_full_disk_under_tensorboard_or_the_saved_model_gets_one_sentence(small_disk):
    for size, flags, what in (
        ("40k", ["--total-timesteps", "30000"], "the TensorBoard log"),
        ("30k", ["--total-timesteps", "600", "--save-model"], "the model"),
    ):
        disk = small_disk(size)
        proc = run_script(
            "dqn.py",
            *flags,
            "--learning-starts",
            "200",
            "--batch-size",
            "32",
            "--checkpoint-frequency",
            "0",
            cwd=disk,
            check=False,
        )
        assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
        (line,) = proc.stderr.strip().splitlines()
        assert line.startswith(f"dqn.py: error: could not write {what}") and "No space left on device" in line
        assert line.endswith("no checkpoint of this run exists.")  # --checkpoint-frequency 0: nothing to resume
        assert not list(disk.glob("runs/*/*.tmp")) and not list(disk.glob("runs/*/*.pt"))
