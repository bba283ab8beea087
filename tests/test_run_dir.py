"""A run directory is the run: resumed where it lies, trained by one process at a time, safe when the terminal
goes. Real processes, signals and pipes; dqn.py stands for the three scripts (part 2 is one text), with
dqn_atari.py where its memory matters."""

import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from helpers import ROOT, run_dirs, run_script, scalars

pytestmark = pytest.mark.slow  # the fast tier (pytest -m 'not slow') leaves these out

SHORT = [
    "--total-timesteps",
    "3000",
    "--learning-starts",
    "500",
    "--batch-size",
    "32",
    "--checkpoint-frequency",
    "1000",
]
DQN = os.path.join(ROOT, "dqn.py")


def step_of(run_dir) -> int:
    return torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True, mmap=True)["global_step"]


def long_run(cwd, every=500, **popen):
    """dqn.py on a run too long to end during a test, returned once its first checkpoint is written."""
    cmd = [sys.executable, DQN, "--no-cuda", "--total-timesteps", "10000000", "--learning-starts", "500"]
    cmd += ["--batch-size", "32", "--checkpoint-frequency", str(every)]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, **popen)
    deadline = time.time() + 300
    while not list(cwd.glob("runs/*/checkpoint.pt")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert list(cwd.glob("runs/*/checkpoint.pt")) and proc.poll() is None, "no checkpoint while the run went on"
    return proc


def test_a_resume_continues_in_the_directory_it_is_given(tmp_path):
    """From another folder, after the run directory was renamed: the run goes on where its checkpoint lies."""
    (tmp_path / "first").mkdir()
    run_script("dqn.py", *SHORT, cwd=tmp_path / "first")
    (run_dir,) = run_dirs(tmp_path / "first")
    renamed = tmp_path / "first" / "runs" / "renamed"
    os.rename(run_dir, renamed)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = run_script("dqn.py", "--resume", "../first/runs/renamed", "--total-timesteps", "4000", cwd=elsewhere)
    assert "resumed at step 3,000: tensorboard --logdir ../first/runs" in proc.stdout  # the folder that holds it
    assert os.listdir(elsewhere) == [] and os.listdir(tmp_path / "first" / "runs") == ["renamed"]
    assert step_of(renamed) == 4000
    assert [s for s, _ in scalars(str(renamed))["charts/SPS"]] == list(range(100, 4001, 100))  # one step axis
    assert "run_name" not in torch.load(renamed / "checkpoint.pt", weights_only=True)  # nothing ties it to a path
    proc = run_script("dqn.py", "--resume", "renamed", "--total-timesteps", "4100", cwd=tmp_path / "first" / "runs")
    assert "resumed at step 4,000: tensorboard --logdir .\n" in proc.stdout  # from inside its parent


def test_a_run_is_trained_by_one_process_at_a_time(tmp_path):
    first = long_run(tmp_path, stdout=subprocess.DEVNULL)
    try:
        (run_dir,) = run_dirs(tmp_path)
        second = run_script("dqn.py", "--resume", run_dir, "--total-timesteps", "20000000", cwd=tmp_path, check=False)
        assert second.returncode == 1 and first.poll() is None  # refused, and the first goes on
        assert second.stderr.strip().splitlines() == [
            f"dqn.py: error: {run_dir} is being trained by process {first.pid}: a run has one process at a time."
        ]
        assert len([f for f in os.listdir(run_dir) if f.startswith("events.out")]) == 1  # the second wrote nothing
        evaluation = run_script("dqn.py", "--eval-only", "--model-path", run_dir, "--eval-episodes", "1", cwd=tmp_path)
        assert "eval: mean return" in evaluation.stdout  # evaluating a checkpoint takes no lock
    finally:
        first.kill()
        first.wait()
    # a process killed with SIGKILL leaves no stale lock: the run resumes
    step = step_of(run_dir)
    proc = run_script("dqn.py", "--resume", run_dir, "--total-timesteps", str(step + 500), cwd=tmp_path)
    assert f"resumed at step {step:,}" in proc.stdout and step_of(run_dir) == step + 500


def test_sighup_checkpoints_and_prints_the_command_that_resumes(tmp_path):
    proc = long_run(tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.send_signal(signal.SIGHUP)  # what a dropped SSH connection sends
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGHUP and "Traceback" not in err
    (run_dir,) = run_dirs(tmp_path)
    run = os.path.join("runs", os.path.basename(run_dir))
    assert f"checkpoint written at step {step_of(run_dir):,}; resume with: python {DQN} --resume {run}" in out


def test_a_closed_output_never_stops_the_run(tmp_path):
    """`python dqn.py | head -2`: the pipe closes after two lines; the run finishes and checkpoints."""
    cmd = f"{sys.executable} {DQN} --no-cuda {' '.join(SHORT)} | head -2"
    proc = subprocess.run(
        cmd,
        shell=True,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1"),
    )
    (run_dir,) = run_dirs(tmp_path)
    assert len(proc.stdout.splitlines()) == 2 and "Traceback" not in proc.stderr and "Error" not in proc.stderr
    assert step_of(run_dir) == 3000  # trained to the end and checkpointed


def test_the_printed_resume_command_works_in_the_same_shell(tmp_path):
    """Started by path from another folder, interrupted: the command it prints, pasted as it is, resumes."""
    proc = long_run(tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=120)
    command = out.strip().splitlines()[-1].split("resume with: ")[1]
    (run_dir,) = run_dirs(tmp_path)
    step = step_of(run_dir)
    resumed = subprocess.run(
        f"{command} --no-cuda --total-timesteps {step + 300}",
        shell=True,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, OMP_NUM_THREADS="1", PATH=f"{os.path.dirname(sys.executable)}:{os.environ['PATH']}"),
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"resumed at step {step:,}" in resumed.stdout and step_of(run_dir) == step + 300


def test_a_complete_run_resumes_to_one_line_and_is_left_as_it_is(tmp_path):
    """--num-envs 3 does not divide 5000: the run ends at step 5001, which a plain resume accepts as complete; both
    lines suggest the same extension, to twice the step reached."""
    flags = ["--num-envs", "3", "--total-timesteps", "5000", "--learning-starts", "500", "--batch-size", "32"]
    proc = run_script("dqn.py", *flags, cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    run = os.path.join("runs", os.path.basename(run_dir))
    assert step_of(run_dir) == 5001
    assert proc.stdout.strip().splitlines()[-1] == (
        f"checkpoint of step 5,001 in {run}; extend the run with: python {DQN} --resume {run} --total-timesteps 10002"
    )

    def files():  # but the lock file, which the resume takes to see that no process trains the run
        return {f: os.path.getmtime(os.path.join(run_dir, f)) for f in os.listdir(run_dir) if f != ".lock"}

    before = files()
    proc = run_script("dqn.py", "--resume", run, cwd=tmp_path)
    assert proc.stdout.strip().splitlines() == [
        f"{run} is complete at step 5,001; extend it with: python {DQN} --resume {run} --total-timesteps 10002"
    ]
    assert files() == before  # no checkpoint rewritten, no event file added


def test_a_resume_without_the_memory_says_when_learning_resumes(tmp_path):
    flags = ["--total-timesteps", "600", "--learning-starts", "200", "--buffer-size", "1000"]
    run_script("dqn_atari.py", *flags, cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    proc = run_script("dqn_atari.py", "--resume", run_dir, "--total-timesteps", "900", cwd=tmp_path)
    assert "the checkpoint holds no replay memory: it is refilled, and learning resumes at step 800" in proc.stdout


@pytest.mark.parametrize(
    "name,message",
    [
        ("x" * 300, "--exp-name is too long: the run directory's name would pass 255 bytes."),
        ("", "--exp-name must be a file name (no '/'), got ''."),
        ("..", "--exp-name must be a file name (no '/'), got '..'."),
    ],
)
def test_exp_names_that_cannot_name_a_directory_are_one_quoted_sentence(name, message, tmp_path):
    proc = run_script("dqn.py", "--exp-name", name, cwd=tmp_path, check=False)
    assert proc.returncode == 1 and proc.stderr.strip() == f"dqn.py: error: {message}"
    assert not os.path.exists(tmp_path / "runs")
