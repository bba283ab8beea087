"""docs/modify.md's recipes, each applied to a copy of dqn.py and run as a user would: a run with a checkpoint and a
saved model, its resume, --eval-only of its model, and a resume of a checkpoint that the unmodified dqn.py wrote."""

import importlib.util
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from helpers import ROOT, run_dirs, run_script

pytestmark = pytest.mark.slow  # the fast tier (pytest -m 'not slow') leaves these out

SHORT = ["--learning-starts", "300", "--batch-size", "32", "--checkpoint-frequency", "500"]
# what a resume of the unmodified script's checkpoint does with each recipe: (exit code, lines it prints)
ON_THE_OLD_CHECKPOINT = {
    "dueling": (1, ["the checkpoint's q_network is not this QNetwork: its value.weight is absent there, (1, 84) here"]),
    "huber": (0, ["not the code that wrote", "resumed at step 1,000"]),
    "n_step": (
        1,
        [
            "--n-step is not in the checkpoint: the run goes on with 3",
            "the checkpoint's replay_buffer does not fit this script's ReplayBuffer "
            "(it has no field `ends`, which this ReplayBuffer has)",
        ],
    ),
    "grad_clip": (0, ["--max-grad-norm is not in the checkpoint: the run goes on with 10.0", "resumed at step 1,000"]),
}


def recipe(name: str) -> str:
    """The ```diff NAME block of docs/modify.md."""
    text = open(os.path.join(ROOT, "docs", "modify.md"), encoding="utf-8").read()
    return re.search(rf"^```diff {name}\n(.*?)^```$", text, re.DOTALL | re.MULTILINE)[1]


def apply(name: str, folder) -> str:
    """my_dqn.py in `folder`: a copy of dqn.py with the recipe applied, as `git apply` (like patch) does it."""
    folder.mkdir()
    shutil.copy(os.path.join(ROOT, "dqn.py"), folder / "dqn.py")
    (folder / "recipe.diff").write_text(recipe(name), encoding="utf-8")
    proc = subprocess.run(["git", "apply", "recipe.diff"], cwd=folder, capture_output=True, text=True)
    assert proc.returncode == 0, f"the {name} recipe no longer applies to dqn.py: update docs/modify.md\n{proc.stderr}"
    os.rename(folder / "dqn.py", folder / "my_dqn.py")
    return str(folder / "my_dqn.py")


def load(script: str, name: str):
    """The copy as a module, for the calls after the first run: main() in this process is faster than a new one."""
    spec = importlib.util.spec_from_file_location(name, script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def call(mod, *argv):
    """mod.main(mod.parse_args(argv)): its exit code (0 when it returns) and its refusal, if any."""
    try:
        mod.main(mod.parse_args([*argv, "--no-cuda"]))
    except SystemExit as exit:
        return (exit.code if isinstance(exit.code, int) else 1), str(exit.code)
    return 0, ""


@pytest.fixture(scope="module")
def old_run(tmp_path_factory):
    """A run of the unmodified dqn.py, checkpointed at step 1,000 with its memory, and its model."""
    cwd = tmp_path_factory.mktemp("unmodified")
    run_script("dqn.py", "--total-timesteps", "1000", *SHORT, "--save-model", "--eval-episodes", "1", cwd=cwd)
    (run_dir,) = run_dirs(cwd)
    return run_dir


@pytest.mark.parametrize("name", list(ON_THE_OLD_CHECKPOINT))
def test_a_recipe_trains_resumes_evaluates_and_meets_an_old_checkpoint(name, old_run, tmp_path, monkeypatch, capsys):
    script = apply(name, tmp_path / "copy")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [
        sys.executable,
        script,
        "--no-cuda",
        "--total-timesteps",
        "1000",
        *SHORT,
        "--save-model",
        "--eval-episodes",
        "2",
    ]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (run_dir,) = run_dirs(tmp_path)
    assert torch.load(os.path.join(run_dir, "my_dqn.pt"), weights_only=True)["global_step"] == 1000
    monkeypatch.chdir(tmp_path)
    mod = load(script, f"my_dqn_{name}")
    # its own run resumes with no word about part 1 (the same code) and keeps --save-model
    capsys.readouterr()
    assert call(mod, "--resume", run_dir, "--total-timesteps", "1200") == (0, "")
    out = capsys.readouterr().out
    assert "resumed at step 1,000" in out and "part 1" not in out and "model saved to" in out
    assert torch.load(os.path.join(run_dir, "my_dqn.pt"), weights_only=True)["global_step"] == 1200
    assert call(mod, "--eval-only", "--model-path", os.path.join(run_dir, "my_dqn.pt"), "--eval-episodes", "2")[0] == 0
    assert "mean return" in capsys.readouterr().out
    # the unmodified script's checkpoint and model: they go on, or one sentence
    shutil.copytree(old_run, tmp_path / "old")
    code, lines = ON_THE_OLD_CHECKPOINT[name]
    exit_code, refusal = call(mod, "--resume", str(tmp_path / "old"), "--total-timesteps", "1200")
    out = capsys.readouterr().out
    assert exit_code == code and all(line in out + refusal for line in lines), out + refusal
    assert not refusal or (refusal.startswith("my_dqn.py: error: ") and "\n" not in refusal)
    exit_code, refusal = call(
        mod, "--eval-only", "--model-path", os.path.join(old_run, "dqn.pt"), "--eval-episodes", "1"
    )
    if name == "dueling":
        assert exit_code == 1 and "the network of" in refusal and "is not this QNetwork: its value.weight" in refusal
    else:
        assert exit_code == 0 and "not the code that wrote" in capsys.readouterr().out
    # and the unmodified script resumes the recipe's checkpoint: a flag it lacks is ignored, said in a line
    if name == "grad_clip":
        proc = run_script("dqn.py", "--resume", run_dir, "--total-timesteps", "1300", cwd=tmp_path)
        assert "--max-grad-norm of the checkpoint is not a flag of dqn.py: it is ignored" in proc.stdout
        assert "not the code that wrote" in proc.stdout and "resumed at step 1,200" in proc.stdout


def test_the_n_step_recipe_sums_the_rewards_of_one_episode(tmp_path):
    """n = 3 on one env: rewards t + 10 * episode from CountingEnv-like steps, episodes of 2 and 4 steps, the second
    truncated; a transition's return stops at its episode's end, and the last one's discount is γ^k."""
    script = apply("n_step", tmp_path / "copy")
    mod = load(script, "my_dqn_n_step_unit")
    memory = mod.ReplayBuffer(16, (1,), torch.device("cpu"))
    steps = [(1.0, 0, 0), (2.0, 1, 1), (11.0, 0, 0), (12.0, 0, 0), (13.0, 0, 0), (14.0, 0, 1)]  # reward, done, end
    for t, (reward, done, end) in enumerate(steps):
        one = np.array([t], np.float32)[None]
        memory.add(
            one,
            np.array([0]),
            np.array([reward], np.float32),
            one + 1,
            np.array([done], np.float32),
            np.array([end], bool),
            np.zeros(1, bool),
        )
    gamma = 0.5
    obs, _, rewards, next_obs, dones, discounts = memory.sample(64, np.random.default_rng(0), 3, gamma)
    expected = {  # first step: (return, the step whose next_obs and done bootstrap, discount)
        0: (1 + gamma * 2, 1, gamma**2),
        1: (2, 1, gamma),
        2: (11 + gamma * 12 + gamma**2 * 13, 4, gamma**3),
        3: (12 + gamma * 13 + gamma**2 * 14, 5, gamma**3),
        4: (13 + gamma * 14, 5, gamma**2),
        5: (14, 5, gamma),
    }
    seen = set()
    for i in range(64):
        first = int(obs[i, 0])
        ret, last, discount = expected[first]
        assert rewards[i].item() == pytest.approx(ret) and discounts[i].item() == pytest.approx(discount)
        assert int(next_obs[i, 0]) == last + 1 and dones[i].item() == steps[last][1]
        seen.add(first)
    assert seen == set(expected)
