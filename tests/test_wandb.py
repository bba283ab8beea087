"""--track: W&B gets the run's flags and every TensorBoard scalar, offline here (WANDB_MODE=offline: no network,
no account); a resume continues the same W&B run; without wandb installed, --track is one sentence."""

import glob
import json
import os

import pytest
import torch
from helpers import run_dirs, run_script, scalars, wandb_records

pytestmark = pytest.mark.slow  # the fast tier (pytest -m 'not slow') leaves these out

SHORT = ["--learning-starts", "500", "--batch-size", "32", "--checkpoint-frequency", "1000", "--train-frequency", "4"]


@pytest.fixture
def offline(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    for name in ("WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(name, str(tmp_path / "wandb-home"))
    monkeypatch.delenv("WANDB_DIR", raising=False)
    return tmp_path


def wandb_run(path: str) -> dict:
    """What an offline run file holds: the run's id, name and config, and its history as {tag: {step: value}}."""
    run = {"history": {}}
    for record in wandb_records(path):
        kind = record.WhichOneof("record_type")
        if kind == "run":
            run.update(id=record.run.run_id, name=record.run.display_name, project=record.run.project)
            run["config"] = {item.key: json.loads(item.value_json) for item in record.run.config.update}
        elif kind == "history":
            items = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in record.history.item}
            for tag, value in items.items():
                run["history"].setdefault(tag, {})[int(items["global_step"])] = value
    return run


def offline_runs(cwd) -> list[dict]:
    paths = sorted(glob.glob(os.path.join(str(cwd), "wandb", "offline-run-*", "run-*.wandb")))
    return [wandb_run(path) for path in paths]


def test_track_logs_the_flags_and_every_scalar_and_a_resume_continues_the_run(offline):
    run_script("dqn.py", "--track", "--total-timesteps", "2000", "--wandb-project-name", "tests", *SHORT, cwd=offline)
    (run_dir,) = run_dirs(offline)
    (first,) = offline_runs(offline)
    assert first["name"] == os.path.basename(run_dir) and first["project"] == "tests"
    assert first["config"]["env_id"] == "CartPole-v1" and first["config"]["total_timesteps"] == 2000
    assert first["config"]["track"] is True and first["config"]["hidden_sizes"] == [120, 84]
    logged = scalars(run_dir)
    for tag in ("charts/episodic_return", "charts/epsilon", "losses/td_loss"):  # the same values at the same steps
        assert first["history"][tag] == pytest.approx(dict(logged[tag]), rel=1e-6), tag
    checkpoint = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True, mmap=True)
    assert checkpoint["wandb_id"] == first["id"]

    # leaving --track out of the resume keeps it: the checkpoint's flags are the defaults
    run_script("dqn.py", "--resume", run_dir, "--total-timesteps", "3000", cwd=offline)
    second = offline_runs(offline)[1]
    assert second["id"] == first["id"] and second["name"] == first["name"] and second["project"] == "tests"
    assert second["config"]["total_timesteps"] == 3000
    steps = sorted(second["history"]["losses/td_loss"])
    assert steps[0] > 2000 and steps[-1] == 3000  # from the checkpoint on, nothing logged twice
    assert second["history"]["losses/td_loss"] == pytest.approx(dict(scalars(run_dir)["losses/td_loss"][-10:]))

    run_script("dqn.py", "--resume", run_dir, "--total-timesteps", "4000", "--no-track", cwd=offline)
    assert len(offline_runs(offline)) == 2  # --no-track: W&B is left alone
    assert max(step for step, _ in scalars(run_dir)["losses/td_loss"]) == 4000


def test_atari_tracks_too(offline):
    flags = ["--total-timesteps", "600", "--buffer-size", "1000", "--learning-starts", "500"]
    run_script("dqn_atari.py", "--track", *flags, "--batch-size", "32", cwd=offline)
    (run,) = offline_runs(offline)
    assert run["config"]["env_id"] == "BreakoutNoFrameskip-v4" and run["config"]["buffer_size"] == 1000
    assert sorted(run["history"]["charts/epsilon"])[-1] == 600


@pytest.mark.parametrize("script", ["dqn.py", "dqn_polyak.py", "dqn_atari.py"])
def test_track_without_wandb_is_one_sentence(script, tmp_path, monkeypatch):
    """As if wandb were not installed: a sitecustomize makes `import wandb` fail. Nothing is created."""
    (tmp_path / "sitecustomize.py").write_text("import sys\nsys.modules['wandb'] = None\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    proc = run_script(script, "--track", cwd=tmp_path, check=False)
    assert proc.returncode == 1 and proc.stdout == ""
    sentence = "--track logs to Weights & Biases, which is not installed: pip install wandb"
    assert proc.stderr == f"{script}: error: {sentence}\n"
    assert not os.path.exists(tmp_path / "runs") and not os.path.exists(tmp_path / "wandb")
