"""What a hostile (or unlucky) user does gets one sentence, loses nothing and leaves nothing half-made: a closed
output, W&B without a login, a read-only folder, a diverging run, names at their length limit, long runs into a file."""

import os
import re
import subprocess
import sys
import time

import pytest
import torch
from helpers import ROOT, run_dirs, run_script

SHORT = ["--total-timesteps", "300", "--learning-starts", "200", "--batch-size", "32"]


def last_line(proc) -> str:
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    return proc.stderr.strip().splitlines()[-1]  # after ale-py's banner, on Atari


@pytest.mark.slow
def test_a_closed_output_trains_and_checkpoints(tmp_path):
    """`python dqn.py >&-`, as some daemons and nohup set-ups start it: no output, the same run."""
    script = os.path.join(ROOT, "dqn.py")
    proc = subprocess.run(
        f"{sys.executable} {script} --no-cuda {' '.join(SHORT)} >&-",
        shell=True,
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    (run_dir,) = run_dirs(tmp_path)
    assert torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)["global_step"] == 300


@pytest.mark.slow
def test_track_without_a_wandb_login_is_one_sentence_before_anything_is_made(tmp_path):
    pytest.importorskip("wandb")
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env.update(HOME=str(tmp_path), WANDB_CONFIG_DIR=str(tmp_path / "config"), OMP_NUM_THREADS="1")
    cmd = [sys.executable, os.path.join(ROOT, "dqn.py"), "--no-cuda", "--track", *SHORT]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert last_line(proc) == (
        "dqn.py: error: --track has no W&B API key here: run `wandb login`, or set WANDB_API_KEY, "
        "or WANDB_MODE=offline to log here and sync later."
    )
    assert not os.path.exists(tmp_path / "runs") and not os.path.exists(tmp_path / "wandb")


@pytest.fixture
def read_only(tmp_path):
    """A folder on a tmpfs, written to by `fill`, then remounted read-only (root only, as CI runs)."""
    path = tmp_path / "disk"
    path.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=50m", "tmpfs", str(path)], capture_output=True).returncode:
        pytest.skip("a read-only tmpfs needs root to mount (CI runs as root)")

    def freeze():
        subprocess.run(["mount", "-o", "remount,ro", str(path)], check=True)

    yield path, freeze
    subprocess.run(["umount", "-l", str(path)])


@pytest.mark.slow
def test_a_read_only_folder_is_one_sentence_before_anything_is_made(read_only):
    path, freeze = read_only
    run_script("dqn.py", *SHORT, "--save-model", "--eval-episodes", "1", cwd=path)
    (run_dir,) = run_dirs(path)
    freeze()
    run = os.path.join("runs", os.path.basename(run_dir))
    for flags, message in (
        (SHORT, f"runs/ cannot be written in {path} (read-only, or not yours): run elsewhere."),
        (["--resume", run], f"{run} cannot be written here (read-only, or not yours): resume it elsewhere."),
        (
            ["--eval-only", "--model-path", os.path.join(run, "dqn.pt"), "--capture-video"],
            f"videos/ cannot be written in {path}: run elsewhere, or without it.",
        ),
    ):
        proc = run_script("dqn.py", *flags, cwd=path, check=False)
        assert last_line(proc) == f"dqn.py: error: {message}"
    # an evaluation that writes nothing runs from a read-only folder
    proc = run_script(
        "dqn.py", "--eval-only", "--model-path", os.path.join(run, "dqn.pt"), "--eval-episodes", "1", cwd=path
    )
    assert "mean return" in proc.stdout


@pytest.mark.slow
def test_a_diverging_run_stops_with_one_sentence_and_keeps_the_last_finite_checkpoint(tmp_path):
    flags = [
        "--total-timesteps",
        "3000",
        "--learning-starts",
        "500",
        "--batch-size",
        "32",
        "--checkpoint-frequency",
        "300",
    ]
    proc = run_script("dqn.py", *flags, "--learning-rate", "1e30", cwd=tmp_path, check=False)
    (run_dir,) = run_dirs(tmp_path)
    run = os.path.join("runs", os.path.basename(run_dir))
    line = last_line(proc)
    assert re.fullmatch(
        r"dqn.py: error: the TD loss and mean Q-value at step 600 are \S+, \S+: the run diverged; start a new run "
        r"with a lower --learning-rate \(this one's: 1e\+30\); its checkpoint of step 300, the last with finite "
        r"weights, is kept\.",
        line,
    ), line
    assert run.startswith("runs")
    saved = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)
    assert saved["global_step"] == 300 and all(torch.isfinite(v).all() for v in saved["q_network"].values())


@pytest.mark.slow
def test_an_exp_name_at_the_length_limit_saves_its_videos_and_one_past_it_is_refused(tmp_path):
    """The run directory's name, its -999 suffix and its evaluation's -eval video folder fit in 255 bytes."""
    limit = 255 - len(f"CartPole-v1____1__{int(time.time())}") - len("-999") - len("-eval")
    proc = run_script("dqn.py", "--exp-name", "x" * (limit + 1), cwd=tmp_path, check=False)
    assert last_line(proc) == "dqn.py: error: --exp-name is too long: the run directory's name would pass 255 bytes."
    flags = [*SHORT, "--capture-video", "--save-model", "--eval-episodes", "1", "--exp-name", "x" * limit]
    run_script("dqn.py", *flags, cwd=tmp_path)
    (run_dir,) = run_dirs(tmp_path)
    assert os.listdir(tmp_path / "videos" / f"{os.path.basename(run_dir)}-eval")


def test_without_a_terminal_the_progress_line_comes_every_10_percent_or_5_minutes(tmp_path, monkeypatch, capsys):
    import dqn

    clock = [1000.0]
    monkeypatch.setattr(dqn.time, "time", lambda: clock[0])
    logger = dqn.Logger(dqn.Args(total_timesteps=10_000_000), str(tmp_path))
    logger.open(0, "cpu")
    printed = []
    for step in range(100, 3001, 100):
        clock[0] += 61  # a slow run: 100 steps a minute, a 10% line every 10,000 minutes
        logger.step(step, 1.0, None, None)
        printed += [line for line in capsys.readouterr().out.splitlines() if line.startswith("step")]
    logger.close()
    assert [line.split("/")[0] for line in printed] == [f"step {s:>10,}" for s in range(500, 3001, 500)]


@pytest.mark.parametrize("script", ["dqn.py", "dqn_polyak.py", "dqn_atari.py"])
def test_every_help_line_is_a_whole_sentence_that_says_what_the_flag_does(script, capsys):
    """No "if toggled" (backwards on a flag that is on by default); the flags on by default say what --no- does;
    --resume says what it keeps."""
    import importlib

    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module(script[:-3]).parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    assert exit_info.value.code == 0 and "if toggled" not in text and "in the run's (default" not in text
    for flag in ("torch-deterministic", "cuda", "checkpoint-buffer"):
        if f"--{flag}, --no-{flag}" in text and "(default: True)" in text.split(f"--no-{flag}")[1][:250]:
            assert f"--no-{flag}:" in text.split(f"--no-{flag}")[1][:250], flag
    assert "every flag is the run's unless typed" in text


def frames_of(path: str) -> tuple[str, int]:
    """The codec of an MP4 file (its FourCC) and the frames OpenCV decodes from it."""
    import cv2

    capture = cv2.VideoCapture(path)
    fourcc = int(capture.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    count = 0
    while capture.read()[0]:
        count += 1
    return fourcc, count


@pytest.mark.slow
def test_videos_are_h264_quietly_mirror_the_run_and_reach_wandb(tmp_path):
    """H.264 (what browsers and W&B play), no SDL noise, videos/ laid out as runs/ (ALE ids nest), and with --track
    each finished video in the W&B run."""
    pytest.importorskip("wandb")
    env = dict(os.environ, WANDB_MODE="offline", OMP_NUM_THREADS="1")
    cmd = [sys.executable, os.path.join(ROOT, "dqn.py"), "--no-cuda", "--capture-video", "--track", *SHORT]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "XDG_RUNTIME_DIR" not in proc.stderr and "error" not in proc.stderr, proc.stderr
    (run_dir,) = run_dirs(tmp_path)
    videos = sorted((tmp_path / "videos" / os.path.basename(run_dir)).glob("*.mp4"))
    assert videos and all(frames_of(str(v))[0] in ("h264", "avc1") and frames_of(str(v))[1] > 5 for v in videos)
    logged = list(tmp_path.glob("wandb/offline-run-*/files/media/videos/*.mp4"))
    assert len(logged) == len(videos)  # each one, the episode that the run's end cut short too
    proc = run_script(
        "dqn_atari.py", "--env-id", "ALE/Pong-v5", "--capture-video", *SHORT[:4], "--buffer-size", "1000", cwd=tmp_path
    )
    (atari,) = (tmp_path / "runs" / "ALE").iterdir()  # an ALE id nests the run, and its videos alike
    name = os.path.relpath(atari, tmp_path / "runs")
    assert name.startswith("ALE/Pong-v5__") and frames_of(str(tmp_path / "videos" / name / "episode-0.mp4"))[1] > 100


@pytest.mark.slow
def test_a_full_disk_under_the_videos_is_one_sentence(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16k", "tmpfs", str(videos)], capture_output=True).returncode:
        pytest.skip("a small tmpfs needs root to mount (CI runs as root)")
    try:
        flags = ["--total-timesteps", "3000", "--learning-starts", "500", "--batch-size", "32", "--capture-video"]
        proc = run_script("dqn.py", *flags, "--checkpoint-frequency", "1000", cwd=tmp_path, check=False)
    finally:
        subprocess.run(["umount", "-l", str(videos)])
    (run_dir,) = run_dirs(tmp_path)
    line = last_line(proc)
    assert re.fullmatch(
        r"dqn.py: error: could not write videos/\S+/episode-\d+\.mp4 \(No space left on device\): .*", line
    )
    step = (
        torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)["global_step"] if "intact" in line else 0
    )
    assert line.endswith("no checkpoint of this run exists.") or f"the checkpoint of step {step:,} is intact" in line
