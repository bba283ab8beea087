"""benchmark/run_grid.py --backend slurm against a real Slurm: a one-node cluster (Debian's slurm-wlm and munge,
slurmctld and slurmd on this machine, a generated slurm.conf in a temporary directory) started for these tests."""

import getpass
import os
import shutil
import socket
import subprocess
import sys
import time

import pytest
from helpers import ROOT, scalars

pytestmark = pytest.mark.slow  # the fast tier (pytest -m 'not slow') leaves these out

GRID = [
    sys.executable,
    os.path.join(ROOT, "benchmark", "run_grid.py"),
    "--scripts",
    "dqn.py",
    "dqn_polyak.py",
    "--envs",
    "CartPole-v1",
    "--seeds",
    "1",
    "2",
    "--flags=--total-timesteps 300 --learning-starts 200 --batch-size 32 --no-cuda",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """The environment (SLURM_CONF) of a running one-node cluster; its daemons stop after the module's tests."""
    missing = [name for name in ("munged", "slurmctld", "slurmd", "sbatch") if shutil.which(name) is None]
    why = (
        f"Slurm is not installed ({', '.join(missing)} not found): `apt-get install slurm-wlm munge`, as .ci/run "
        "does, runs these tests"
        if missing
        else "a Slurm node needs root here"
        if os.geteuid()
        else ""
    )
    if why:
        if os.environ.get("REQUIRE_SLURM"):  # set by .ci/run: CI never skips them
            pytest.fail(why)
        pytest.skip(why)
    d = tmp_path_factory.mktemp("slurm")
    for folder in ("state", "spool"):
        os.makedirs(d / folder)
    with open(d / "munge.key", "wb") as f:
        f.write(os.urandom(1024))
    os.chmod(d / "munge.key", 0o400)
    subprocess.run(
        [
            "munged",
            "--force",
            f"--key-file={d}/munge.key",
            f"--socket={d}/munge.sock",
            f"--pid-file={d}/munged.pid",
            f"--log-file={d}/munged.log",
            f"--seed-file={d}/munged.seed",
        ],
        check=True,
    )
    node = socket.gethostname().split(".")[0]
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2**20 // 2
    (d / "slurm.conf").write_text(f"""ClusterName=dqntest
SlurmctldHost={node}(127.0.0.1)
SlurmctldPort={free_port()}
SlurmdPort={free_port()}
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={d}/munge.sock
SlurmUser={getpass.getuser()}
SlurmdUser=root
StateSaveLocation={d}/state
SlurmdSpoolDir={d}/spool
SlurmctldPidFile={d}/slurmctld.pid
SlurmdPidFile={d}/slurmd.pid
SlurmctldLogFile={d}/slurmctld.log
SlurmdLogFile={d}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
DefMemPerCPU=1024
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
NodeName={node} NodeAddr=127.0.0.1 CPUs={os.cpu_count()} RealMemory={memory} State=UNKNOWN
PartitionName=cpu Nodes=ALL Default=YES MaxTime=INFINITE State=UP
""")
    env = dict(os.environ, SLURM_CONF=str(d / "slurm.conf"))
    try:
        subprocess.run(["slurmctld"], env=env, check=True)
        subprocess.run(["slurmd"], env=env, check=True)
        for _ in range(60):
            state = subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True).stdout.strip()
            if state == "idle":
                break
            time.sleep(0.5)
        else:
            pytest.fail(f"the test cluster's node is '{state}', not idle: see {d}/slurmctld.log and slurmd.log")
        yield env
    finally:
        subprocess.run(["scontrol", "shutdown"], env=env, capture_output=True)
        time.sleep(1)
        for name in ("slurmd", "slurmctld", "munged"):
            try:
                os.kill(int((d / f"{name}.pid").read_text()), 15)
            except (OSError, ValueError):
                pass


def grid(*flags, env, cwd, timeout=600):
    return subprocess.run([*GRID, *flags], env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)


def run_dirs(root):
    runs = os.path.join(root, "runs")
    return sorted(d for d in os.listdir(runs) if os.path.isdir(os.path.join(runs, d)) and "__" in d)


def test_a_slurm_grid_writes_what_the_local_backend_writes(cluster, tmp_path):
    local = grid("--root", str(tmp_path / "local"), "--workers", "2", env=cluster, cwd=tmp_path)
    assert local.returncode == 0, local.stdout + local.stderr
    submitted = grid(
        "--root",
        str(tmp_path / "slurm"),
        "--backend",
        "slurm",
        "--partition",
        "cpu",
        "--time",
        "00:10:00",
        "--mem",
        "1G",
        "--sbatch-args=--comment=dqn-test",
        "--wait",
        env=cluster,
        cwd=tmp_path,
    )
    assert submitted.returncode == 0, submitted.stdout + submitted.stderr
    assert "submitted job array " in submitted.stdout
    assert "ended: 4 of 4 submitted runs complete (4 of 4 in the grid)" in submitted.stdout
    local_runs, slurm_runs = run_dirs(tmp_path / "local"), run_dirs(tmp_path / "slurm")
    assert (
        [d.split("__")[:3] for d in slurm_runs]
        == [d.split("__")[:3] for d in local_runs]
        == [["CartPole-v1", exp, seed] for exp in ("dqn", "dqn_polyak") for seed in ("1", "2")]
    )
    for a, b in zip(local_runs, slurm_runs):  # the same command lines: the same returns and losses
        a, b = scalars(str(tmp_path / "local" / "runs" / a)), scalars(str(tmp_path / "slurm" / "runs" / b))
        for tag in ("charts/episodic_return", "charts/episodic_length", "losses/td_loss", "losses/q_values"):
            assert a[tag] == b[tag], tag
    # the batch script: readable, with the options passed through, one task a run
    (batch,) = [f for f in os.listdir(tmp_path / "slurm" / "runs" / "slurm") if f.endswith(".sbatch")]
    text = (tmp_path / "slurm" / "runs" / "slurm" / batch).read_text()
    for line in (
        "#SBATCH --array=0,1,2,3",
        "#SBATCH --cpus-per-task=1",
        "#SBATCH --partition=cpu",
        "#SBATCH --time=00:10:00",
        "#SBATCH --mem=1G",
        "#SBATCH --comment=dqn-test",
        "export OMP_NUM_THREADS=1",
        "#   task 3: dqn_polyak.py CartPole-v1 seed 2",
    ):
        assert line in text.splitlines(), line
    again = grid("--root", str(tmp_path / "slurm"), "--backend", "slurm", "--wait", env=cluster, cwd=tmp_path)
    assert again.returncode == 0 and "all 4 runs are complete" in again.stdout and "submitted" not in again.stdout


def test_resubmitting_resumes_what_was_interrupted_and_reports_what_failed(cluster, tmp_path):
    """Seed 2**32 is refused by the script (its task fails); seed 1 was stopped at step 200 with a checkpoint."""
    root = tmp_path / "sweep"
    os.makedirs(root)
    stopped = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "dqn.py"),
            "--seed",
            "1",
            "--total-timesteps",
            "200",
            "--learning-starts",
            "200",
            "--batch-size",
            "32",
            "--no-cuda",
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert stopped.returncode == 0, stopped.stderr
    (interrupted,) = run_dirs(root)
    flags = ["--scripts", "dqn.py", "--seeds", "1", str(2**32), "--root", str(root), "--backend", "slurm"]
    submitted = grid(*flags, env=cluster, cwd=tmp_path)  # without --wait: the job id, at once
    assert submitted.returncode == 0, submitted.stdout + submitted.stderr
    job_id = submitted.stdout.split("submitted job array ")[1].split(":")[0]
    assert "`squeue -j " in submitted.stdout
    for _ in range(240):
        if not subprocess.run(
            ["squeue", "-h", "-j", job_id], env=cluster, capture_output=True, text=True
        ).stdout.strip():
            break
        time.sleep(0.5)
    assert run_dirs(root) == [interrupted]  # resumed in its own directory, not started again
    assert max(s for s, _ in scalars(str(root / "runs" / interrupted))["charts/SPS"]) == 300
    again = grid(*flags, "--wait", env=cluster, cwd=tmp_path)  # only the failed run is submitted again
    assert again.returncode == 1
    assert "1 of 2 runs (the other 1 are complete)" in again.stdout
    assert "ended: 0 of 1 submitted runs complete (1 of 2 in the grid)" in again.stdout
    failed = [line for line in again.stdout.splitlines() if "FAILED" in line]
    assert len(failed) == 1 and f"seed {2**32}: task log " in failed[0]
    task_log, run_log = failed[0].split("task log ")[1].split(", run log ")
    assert os.path.isfile(task_log) and "--seed must be in [0, 2**32 - 1]" in open(run_log).read()


def test_a_rejected_submission_is_one_sentence(cluster, tmp_path):
    proc = grid(
        "--root", str(tmp_path), "--backend", "slurm", "--partition", "nosuchpartition", env=cluster, cwd=tmp_path
    )
    assert proc.returncode == 1
    assert (
        proc.stderr.startswith(
            "run_grid.py: error: sbatch refused the job array (invalid partition specified: nosuchpartition; "
        )
        and proc.stderr.count("\n") == 1
        and ".sbatch.\n" in proc.stderr
    )


def test_no_sbatch_is_one_sentence(tmp_path):
    proc = grid("--root", str(tmp_path), "--backend", "slurm", env=dict(os.environ, PATH="/nonexistent"), cwd=tmp_path)
    assert proc.returncode == 1 and proc.stderr == (
        "run_grid.py: error: --backend slurm needs Slurm's sbatch, which is not on PATH: run this where you submit "
        "jobs (a cluster's login node), or use --backend local.\n"
    )
