"""--track: what a run logs to wandb (offline mode, read back from its files), and that a run
stopped and resumed logs to the same wandb run."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from fixtures import read_evals, wandb_history

ROOT = Path(__file__).resolve().parents[1]


def test_offline_wandb_holds_the_logged_numbers_and_a_resumed_run_keeps_its_id(d4rl_file, tmp_path):
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        str(ROOT / "algos" / "bc.py"),
        "--dataset",
        str(d4rl_file),
        "--device",
        "cpu",
        "--epochs",
        "4",
        "--steps-per-epoch",
        "300",
        "--eval-every",
        "1",
        "--eval-episodes",
        "1",
        "--final-eval-episodes",
        "1",
        "--eval-envs",
        "1",
        "--track",
        "--run-dir",
        str(run),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.time() + 120
        # after epoch 1's evaluation and its checkpoint (written just after evals.csv)
        while (
            not ((run / "evals.csv").exists() and (run / "checkpoint.pt").exists())
            and time.time() < deadline
            and proc.poll() is None
        ):
            time.sleep(0.05)
        proc.send_signal(signal.SIGUSR1)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 75, stderr
    resumed = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, env=env, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    continued_after = int(re.search(r"resuming \S+ after epoch (\d+)", resumed.stdout).group(1))

    # two sessions, one wandb run: the id the checkpoint keeps
    wandb_id = torch.load(run / "checkpoint.pt", weights_only=False)["wandb_id"]
    files = sorted(run.glob("wandb/offline-run-*/run-*.wandb"), key=lambda p: p.parent.name)
    assert len(files) == 2 and {f.name for f in files} == {f"run-{wandb_id}.wandb"}
    first, second = (wandb_history(f) for f in files)
    # the second session logged only what came after the epoch it continued from
    assert min(second) > continued_after * 300 and max(first) <= continued_after * 300
    # every evaluation's numbers, as evals.csv has them, are in the wandb history at their step
    history = {**first, **second}
    evals = read_evals(run)
    assert [int(r["epoch"]) for r in evals] == [1, 2, 3, 4]
    for row in evals:
        logged = history[int(row["step"])]
        assert logged["charts/score"] == float(row["score"]) and logged["charts/return_mean"] == float(
            row["return_mean"]
        )
        assert logged["losses/bc_loss"] > 0
