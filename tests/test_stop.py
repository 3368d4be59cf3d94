"""Every script, stopped by SIGUSR1 or SIGTERM mid-run (what SLURM sends before a time limit and on
preemption), exits 75 with its last epoch's checkpoint and nothing half-written, and --resume then
ends with exactly the numbers of an uninterrupted run."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fixtures import numbers, read_evals

ROOT = Path(__file__).resolve().parents[1]
SMALL = {  # about a second an epoch here, so a signal lands mid-run
    "bc": ["--steps-per-epoch", "300"],
    "fbc": ["--steps-per-epoch", "300"],
    "cql": ["--steps-per-epoch", "60", "--batch-size", "64"],
    "dt": ["--steps-per-epoch", "40", "--batch-size", "16", "--context-len", "5"],
    "fdt": ["--steps-per-epoch", "40", "--batch-size", "16", "--context-len", "5"],
}
STOP_SIGNAL = {
    "bc": signal.SIGUSR1,
    "fbc": signal.SIGTERM,
    "cql": signal.SIGUSR1,
    "dt": signal.SIGTERM,
    "fdt": signal.SIGUSR1,
}


@pytest.mark.parametrize("algo", list(SMALL))
def test_a_stop_signal_keeps_the_last_epoch_and_resume_ends_as_uninterrupted(algo, d4rl_file, tmp_path):
    # epochs 1 and 3 end without an evaluation: their checkpoint is the per-epoch one
    cmd = [
        sys.executable,
        str(ROOT / "algos" / f"{algo}.py"),
        "--dataset",
        str(d4rl_file),
        "--device",
        "cpu",
        "--epochs",
        "4",
        "--eval-every",
        "2",
        "--eval-episodes",
        "1",
        "--final-eval-episodes",
        "1",
        "--eval-envs",
        "1",
        *SMALL[algo],
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = tmp_path / "run"
    proc = subprocess.Popen(
        cmd + ["--run-dir", str(run)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        deadline = time.time() + 120
        while not (run / "checkpoint.pt").exists() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
        proc.send_signal(STOP_SIGNAL[algo])
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 75, stderr
    assert f"stopped by {STOP_SIGNAL[algo].name}: --resume continues" in stderr
    assert not (run / "summary.json").exists() and not list(run.glob("*.tmp"))

    resumed = subprocess.run(
        cmd + ["--run-dir", str(run), "--resume"], capture_output=True, text=True, env=env, timeout=300
    )
    assert resumed.returncode == 0, resumed.stderr
    # it continued (not restarted, which the seeding would hide): from the epoch its checkpoint holds
    continued_after = re.search(r"resuming \S+ after epoch (\d+)", resumed.stdout)
    assert continued_after and int(continued_after.group(1)) >= 1 and (run / "summary.json").exists()
    reference = tmp_path / "uninterrupted"
    subprocess.run(cmd + ["--run-dir", str(reference)], check=True, capture_output=True, env=env, timeout=300)
    assert numbers(read_evals(run)) == numbers(read_evals(reference))
