"""Minari datasets: a small one made here from real Hopper-v5 episodes (no network), loaded like a
D4RL name, sparsified, scored by its reference scores, and trained on by bc, fbc and dt end to end."""

import os
import subprocess
import sys
from pathlib import Path

import bc
import dt
import fbc
import numpy as np
import pytest
from fixtures import make_minari_hopper
from test_bc import tiny
from test_dt import tiny_args

import common
import report

ROOT = Path(__file__).resolve().parents[1]
DATASET_ID = "test/hopper/random-v0"
REF_MIN, REF_MAX = -20.0, 3234.3


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    """MINARI_DATASETS_PATH holding DATASET_ID: 40 episodes of random actions in Hopper-v5 (up to 100 steps),
    and the episodes as they were played."""
    root = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    episodes = make_minari_hopper(DATASET_ID, 40, 100, ref_min_score=REF_MIN, ref_max_score=REF_MAX)
    yield root, episodes
    if old is None:
        del os.environ["MINARI_DATASETS_PATH"]
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


def test_episodes_become_trajectories_sparsified_and_scored_by_the_reference_scores(minari_root):
    _, episodes = minari_root
    data = common.load_dataset(DATASET_ID)
    assert (data.benchmark, data.name, data.env_id) == ("minari", "test_hopper_random-v0", "Hopper-v5")
    assert data.num_trajectories == len(episodes)
    assert 1500 < len(data.observations) == sum(len(ep["actions"]) for ep in episodes)
    for start, length, ep in zip(data.traj_starts, data.traj_lengths, episodes):
        assert length == len(ep["actions"])
        rows = slice(start, start + length)
        np.testing.assert_allclose(data.observations[rows], ep["observations"][:-1], rtol=1e-6)
        np.testing.assert_allclose(data.next_observations[rows], ep["observations"][1:], rtol=1e-6)
        np.testing.assert_array_equal(data.terminals[rows], ep["terminations"])
        assert data.rewards[rows][:-1].tolist() == [0.0] * (length - 1)  # sparsified as D4RL
        assert data.rewards[start + length - 1] == pytest.approx(ep["rewards"].sum())
    assert data.traj_returns == pytest.approx([ep["rewards"].sum() for ep in episodes])
    dense = common.load_dataset(DATASET_ID, reward="dense")
    np.testing.assert_allclose(dense.rewards, np.concatenate([ep["rewards"] for ep in episodes]))
    assert data.score(np.array([REF_MIN, REF_MAX, 1000.0]), None) == pytest.approx(
        [0.0, 100.0, 100 * (1000 - REF_MIN) / (REF_MAX - REF_MIN)]
    )
    assert data.score_name == "Minari normalized score x100"
    env = data.make_env()
    assert env.spec.id == "Hopper-v5" and env.spec.max_episode_steps == 100  # the dataset's eval env


@pytest.mark.parametrize("module", [bc, fbc, dt])
def test_scripts_train_and_evaluate_on_a_minari_dataset(minari_root, module, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if module is dt:
        args = tiny_args(dt, DATASET_ID, "unused", epochs=1)
    else:
        args = tiny(module, DATASET_ID, "unused", epochs=1)
    args.run_dir = None  # the id's slashes must not make folders
    summary = module.main(args)
    run = tmp_path / "runs" / f"{module.__name__}__test_hopper_random-v0__s0"
    assert (run / "summary.json").exists()
    assert summary["score"] == "Minari normalized score x100"
    rows = (run / "evals.csv").read_text().splitlines()
    _, _, _, return_mean, _, score = rows[-1].split(",")[:6]
    assert float(score) == pytest.approx(100 * (float(return_mean) - REF_MIN) / (REF_MAX - REF_MIN))
    if module is fbc:
        assert summary["num_trajectories"] == 4  # the top 10% of 40


def test_the_report_lists_minari_datasets_in_their_own_table(minari_root, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for seed in (0, 1):
        args = tiny(bc, DATASET_ID, f"runs/bc_{seed}", epochs=1, seed=seed)
        bc.main(args)
    md = report.main(
        report.Args(
            runs=str(tmp_path / "runs"), out=str(tmp_path / "out"), bootstrap_reps=100, curves=False, expected_seeds=2
        )
    )
    assert "## Minari datasets (Minari normalized score x100) — final evaluation" in md
    assert "| `test_hopper_random-v0` |" in md and "Table 1" not in md


@pytest.mark.slow  # waits out huggingface_hub's retries before the error
def test_a_missing_minari_dataset_without_network_is_one_line(minari_root, tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "algos" / "bc.py"),
            "--dataset",
            "test/hopper/missing-v0",
            "--run-dir",
            str(tmp_path / "run"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "MINARI_DATASETS_PATH": str(minari_root[0])},
    )
    assert result.returncode == 1
    lines = [
        line for line in result.stderr.splitlines() if line.strip() and "Warning" not in line and "warn(" not in line
    ]
    assert lines == [lines[-1]] and lines[-1].startswith("error: Minari dataset test/hopper/missing-v0 is not in")
    assert "`minari download test/hopper/missing-v0`" in lines[-1]
    assert not (tmp_path / "run").exists()
