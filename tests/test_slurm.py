"""benchmark.sh --launcher slurm against a real single-node SLURM cluster started here.

The cluster: Debian's `slurm-wlm` and `munge` (installed with apt-get when missing), `munged`,
`slurmctld` and `slurmd` run as root from a generated slurm.conf for this host, in a temporary
folder that is removed at the end. The batch script's task index -> run mapping is checked without
a cluster, so it runs everywhere.
"""

import os
import shlex
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fixtures import numbers, read_evals
from test_benchmark import ROOT, bench

pytestmark = pytest.mark.slow  # SLURM

# Long enough to be caught mid-run (a checkpoint every epoch), short enough for CI
BUDGET = [
    "--epochs",
    "6",
    "--steps-per-epoch",
    "150",
    "--eval-every",
    "1",
    "--eval-episodes",
    "1",
    "--final-eval-episodes",
    "1",
    "--eval-envs",
    "1",
    "--device",
    "cpu",
]
SMALL_TASKS = "--cpus-per-task=1 --mem=1G --time=00:10:00"


def slurm_dry_run(tmp_path, env):
    """The batch script that --dry-run prints, saved to a file, and the dry run's stdout."""
    proc = bench("--launcher", "slurm", "--dry-run", "--", *BUDGET, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    script = "\n".join(lines[lines.index("#!/usr/bin/env bash") : -1]) + "\n"
    path = tmp_path / "sweep.sbatch"
    path.write_text(script)
    return path, proc.stdout


def test_batch_script_task_k_runs_the_kth_command_of_the_local_launcher(tmp_path, d4rl_file):
    env = {"ALGOS": "bc fbc", "DATASETS": str(d4rl_file), "SEEDS": "0 1", "RUNS": str(tmp_path / "runs")}
    script, stdout = slurm_dry_run(tmp_path, env)
    for option in ("--requeue", "--signal=B:USR1@180", "--cpus-per-task=4"):
        assert f"#SBATCH {option}" in stdout
    assert "# 4 to submit: sbatch --array=0-3 " in stdout
    local = bench("--dry-run", "--", *BUDGET, cwd=tmp_path, env=env)
    local_cmds = [line for line in local.stdout.splitlines() if not line.startswith("#")]
    assert len(local_cmds) == 4

    # what SLURM does for task 2: run the script with its index, outside any cluster
    task = subprocess.run(
        ["bash", str(script)],
        env={**os.environ, "SLURM_ARRAY_TASK_ID": "2"},
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert task.returncode == 0, task.stdout + task.stderr
    run = Path(shlex.split(local_cmds[2])[shlex.split(local_cmds[2]).index("--run-dir") + 1])
    assert run.name == "bc__hopper_tiny__s1" and (run / "summary.json").exists()
    header = (run / "log.txt").read_text().splitlines()[0]
    assert header.split(": ", 1)[1] == local_cmds[2]  # exactly the local launcher's command
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["bc__hopper_tiny__s1"]  # and only that run

    # the report job lists what did not finish and writes the tables of what did
    report = subprocess.run(["bash", str(script), "report"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert report.returncode == 0, report.stderr
    assert "sweep: 1 of 4 runs finished" in report.stdout and "fbc__hopper_tiny__s0/log.txt" in report.stdout
    assert (Path(tmp_path / "results") / "report.md").exists()


# ---------------------------------------------------------------------------------------------
# The real cluster
# ---------------------------------------------------------------------------------------------


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(condition, timeout_s, what):
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if condition():
            return
        time.sleep(0.5)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    """Environment (SLURM_CONF) of a running single-node cluster; stopped and removed afterwards."""
    if not all(shutil.which(b) for b in ("slurmctld", "slurmd", "sbatch", "munged")):
        if os.geteuid() != 0 or not shutil.which("apt-get"):
            pytest.skip("SLURM is not installed and this user cannot apt-get install slurm-wlm munge")
        subprocess.run(["apt-get", "update", "-qq"], check=True, capture_output=True)
        subprocess.run(
            ["apt-get", "install", "-y", "-qq", "slurm-wlm", "munge"],
            check=True,
            capture_output=True,
            env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"},
        )
    if os.geteuid() != 0:
        pytest.skip("slurmd must run as root")
    home = tmp_path_factory.mktemp("slurm")
    started = []
    munge_socket = Path("/run/munge/munge.socket.2")
    if subprocess.run(["munge", "-n"], capture_output=True).returncode != 0:
        if not Path("/etc/munge/munge.key").exists():
            subprocess.run(["runuser", "-u", "munge", "--", "mungekey", "--create"], check=True)
        munge_socket.parent.mkdir(exist_ok=True)
        shutil.chown(munge_socket.parent, "munge", "munge")
        subprocess.run(["runuser", "-u", "munge", "--", "munged"], check=True)
        started.append(Path("/run/munge/munged.pid"))
    node = subprocess.run(["slurmd", "-C"], capture_output=True, text=True, check=True).stdout.splitlines()[0]
    host = socket.gethostname().split(".")[0]
    conf = home / "slurm.conf"
    conf.write_text(
        "\n".join(
            [
                "ClusterName=pytest",
                f"SlurmctldHost={host}(127.0.0.1)",
                "SlurmUser=root",
                "SlurmdUser=root",
                "AuthType=auth/munge",
                f"StateSaveLocation={home}/state",
                f"SlurmdSpoolDir={home}/spool",
                f"SlurmctldPidFile={home}/slurmctld.pid",
                f"SlurmdPidFile={home}/slurmd.pid",
                f"SlurmctldLogFile={home}/slurmctld.log",
                f"SlurmdLogFile={home}/slurmd.log",
                f"SlurmctldPort={free_port()}",
                f"SlurmdPort={free_port()}",
                "ProctrackType=proctrack/linuxproc",
                "TaskPlugin=task/none",
                "MpiDefault=none",
                "SelectType=select/cons_tres",
                "SelectTypeParameters=CR_CPU",
                "ReturnToService=2",
                "JobAcctGatherType=jobacct_gather/none",
                "AccountingStorageType=accounting_storage/none",
                "MinJobAge=300",
                "KillWait=10",
                f"{node} NodeAddr=127.0.0.1 State=UNKNOWN",
                "PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP",
                "",
            ]
        )
    )
    env = {**os.environ, "SLURM_CONF": str(conf)}
    for daemon in ("slurmctld", "slurmd"):
        subprocess.run([daemon, "-f", str(conf)], check=True, env=env)
        started.append(home / f"{daemon}.pid")

    def idle():
        out = subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True, env=env).stdout
        return out.strip() == "idle"

    try:
        wait_until(idle, 60, "the node to come up (logs in %s)" % home)
        yield {"SLURM_CONF": str(conf)}
    finally:
        subprocess.run(["scancel", "--user=root"], env=env, capture_output=True)
        for pid_file in reversed(started):
            if pid_file.exists():
                pid = int(pid_file.read_text())
                subprocess.run(["kill", str(pid)], capture_output=True)
                for _ in range(50):
                    if not Path(f"/proc/{pid}").exists():
                        break
                    time.sleep(0.1)
        shutil.rmtree(home, ignore_errors=True)


def squeue(slurm, *args):
    """(task id, state) of the jobs SLURM holds, array tasks one by one. A controller busy requeueing a task
    can time out one query (squeue exits 1), so a failed query is tried again before the test fails."""
    for _ in range(10):
        proc = subprocess.run(
            ["squeue", "-h", "-r", "-o", "%i %T", *args],
            capture_output=True,
            text=True,
            env={**os.environ, **slurm},
        )
        if proc.returncode == 0:
            return [tuple(line.split()) for line in proc.stdout.splitlines()]
        time.sleep(1)
    raise AssertionError(f"squeue failed 10 times, the last: {proc.stderr.strip()}")


def slurm_command(slurm, *args):
    proc = subprocess.run(args, env={**os.environ, **slurm}, capture_output=True, text=True)
    assert proc.returncode == 0, f"{shlex.join(args)}: {proc.stdout}{proc.stderr}"


def send_usr1(slurm, task):
    """What SLURM sends a task's batch shell before its time limit (--signal=B:USR1@...). scancel
    delivers it, then keeps retrying while the task is in transition ("try again later") until the
    task ends; that wait is not ours, so it runs in the background and is stopped afterwards."""
    return subprocess.Popen(
        ["scancel", "--signal=USR1", "--batch", task],
        env={**os.environ, **slurm},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def stop_mid_run_and_start_again(slurm, run, stop):
    """Once `run` has a checkpoint, stop its task with `stop(task)`; when SLURM has requeued it, let it
    start at once (SLURM holds a requeued job ~2 minutes)."""
    task = (run / "slurm_task").read_text().strip()
    wait_until(lambda: (run / "checkpoint.pt").exists(), 120, f"a checkpoint of {run.name}")
    assert not (run / "summary.json").exists(), "the run ended before it could be stopped: raise BUDGET"
    background = stop(task)
    try:
        wait_until(lambda: (task, "PENDING") in squeue(slurm), 60, f"{task} to be requeued")
    finally:
        if background is not None:
            background.kill()
            background.wait()
    slurm_command(slurm, "scontrol", "update", f"JobId={task}", "StartTime=now")


def test_sweep_on_slurm_survives_requeues_and_submits_only_the_unfinished(tmp_path, d4rl_file, slurm):
    runs, results = tmp_path / "runs", tmp_path / "results"
    env = {
        **slurm,
        "ALGOS": "bc fbc",
        "DATASETS": str(d4rl_file),
        "SEEDS": "0 1",
        "RUNS": str(runs),
        "RESULTS": str(results),
        "SBATCH_ARGS": SMALL_TASKS,
    }
    submit_start = time.perf_counter()
    proc = bench("--launcher", "slurm", "--", *BUDGET, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "submitted 4 runs as array job" in proc.stdout
    report_out = Path(proc.stdout.split("its output in ")[1].split()[0])

    # 1. the USR1 path (time limit near): the script stops, the task requeues itself
    usr1_run = runs / "bc__hopper_tiny__s0"
    stop_mid_run_and_start_again(slurm, usr1_run, lambda task: send_usr1(slurm, task))
    # 2. SLURM's own requeue (what preemption does): SIGTERM to every process of the task
    term_run = runs / "fbc__hopper_tiny__s0"
    stop_mid_run_and_start_again(slurm, term_run, lambda task: slurm_command(slurm, "scontrol", "requeue", task))

    wait_until(lambda: report_out.exists() and "report: done" in report_out.read_text(), 240, "the report job")
    sweep_s = time.perf_counter() - submit_start
    assert "sweep: 4 of 4 runs finished" in report_out.read_text()
    assert "4 finished and 0 unfinished runs" in (results / "report.md").read_text()
    for run in runs.glob("*__s*"):
        assert (run / "summary.json").exists(), (run / "log.txt").read_text()

    # each stopped run was resumed, once, and ended with the numbers of an uninterrupted run
    for run, algo in ((usr1_run, "bc"), (term_run, "fbc")):
        log = (run / "log.txt").read_text()
        assert log.count("=== stopped") == 1 and "resuming" in log, log
        assert "--resume" in [line for line in log.splitlines() if line.startswith("=== 20")][1]
        reference = tmp_path / f"uninterrupted_{algo}"
        subprocess.run(
            [
                sys.executable,
                str(ROOT / "algos" / f"{algo}.py"),
                "--dataset",
                str(d4rl_file),
                "--seed",
                "0",
                "--run-dir",
                str(reference),
                *BUDGET,
            ],
            check=True,
            capture_output=True,
            timeout=300,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )  # the task's threads: 1 CPU per task
        assert numbers(read_evals(run)) == numbers(read_evals(reference))
    assert "=== requeued" in (usr1_run / "log.txt").read_text()

    # 3. the same sweep again: nothing to submit
    again = bench("--launcher", "slurm", "--", *BUDGET, cwd=tmp_path, env=env)
    assert again.returncode == 0 and "nothing to submit: 4 runs finished" in again.stdout, again.stdout
    assert not [job for job in squeue(slurm) if job[1] in ("PENDING", "RUNNING")]
    print(f"SLURM sweep of 4 tiny runs with 2 requeues: {sweep_s:.0f} s from submission to the report")


def test_a_run_that_fails_fails_once_and_the_report_job_lists_it(tmp_path, slurm):
    bad = tmp_path / "hopper_broken.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    runs = tmp_path / "runs"
    env = {
        **slurm,
        "ALGOS": "bc",
        "DATASETS": str(bad),
        "SEEDS": "0",
        "RUNS": str(runs),
        "RESULTS": str(tmp_path / "results"),
        "SBATCH_ARGS": SMALL_TASKS,
    }
    proc = bench("--launcher", "slurm", "--", *BUDGET, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report_out = Path(proc.stdout.split("its output in ")[1].split()[0])
    wait_until(lambda: report_out.exists() and "report: done" in report_out.read_text(), 120, "the report job")
    report = report_out.read_text()
    assert "sweep: 0 of 1 runs finished" in report and "bc__hopper_broken__s0/log.txt" in report
    assert "error:" in report  # the end of its log
    log = (runs / "bc__hopper_broken__s0" / "log.txt").read_text()
    assert log.count("=== 20") == 1  # ran once, not requeued
    assert not [job for job in squeue(slurm) if job[1] == "PENDING"]
