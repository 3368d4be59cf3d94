"""bc.py and fbc.py end to end in the real simulators, the filter, resume, determinism, NaN guard."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import bc
import fbc
import numpy as np
import pytest
import torch
from fixtures import d4rl_arrays, numbers, read_evals, write_d4rl

import common

ROOT = Path(__file__).resolve().parents[1]
SUMMARY_KEYS = {"best_score", "final_score", "params", "train_seconds", "eval_seconds", "grad_steps_per_s"}


def tiny(module, dataset, run_dir, **overrides):
    """Args of a run small enough for a test."""
    fields = dict(
        dataset=str(dataset),
        run_dir=str(run_dir),
        device="cpu",
        epochs=2,
        steps_per_epoch=5,
        batch_size=16,
        hidden_dim=32,
        eval_every=1,
        eval_episodes=2,
        final_eval_episodes=3,
        eval_envs=2,
    )
    fields.update(overrides)
    return module.Args(**fields)


@pytest.mark.parametrize("module", [bc, fbc])
def test_d4rl_end_to_end_in_hopper(module, d4rl_file, tmp_path):
    summary = module.main(tiny(module, d4rl_file, tmp_path / "run"))
    rows = read_evals(tmp_path / "run")
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert [int(r["step"]) for r in rows] == [5, 10]
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(on_disk) and on_disk == summary
    assert summary["final_score"] == pytest.approx(float(rows[-1]["score"]))
    assert summary["best_score"] == pytest.approx(max(float(r["score"]) for r in rows))
    # the score is Hopper's normalized dense return
    assert float(rows[-1]["score"]) == pytest.approx(
        common.normalized_score("Hopper-v4", float(rows[-1]["return_mean"]))
    )
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["algo"] == module.__name__ and config["normalize_states"] is True
    assert (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.mark.parametrize("module", [bc, fbc])
def test_robomimic_end_to_end_in_lift(module, robomimic_file, tmp_path):
    summary = module.main(tiny(module, robomimic_file, tmp_path / "run", epochs=1, final_eval_episodes=1, eval_envs=1))
    rows = read_evals(tmp_path / "run")
    assert len(rows) == 1 and float(rows[0]["score"]) in (0.0, 1.0)  # success rate of one episode
    expected = int((common.load_dataset(str(robomimic_file)).traj_returns > 0).sum()) if module is fbc else 6
    assert summary["num_trajectories"] == expected
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["normalize_states"] is True  # on robomimic too: closer to the paper's FBC (README)
    checkpoint = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    data = common.load_dataset(str(robomimic_file))  # the stats of all the data, before the filter
    np.testing.assert_allclose(checkpoint["actor"]["obs_mean"].numpy(), data.observations.mean(0), rtol=1e-5)


def dataset_with_returns(returns, benchmark="d4rl"):
    lengths = np.full(len(returns), 3)
    starts = np.arange(len(returns)) * 3
    n = 3 * len(returns)
    return common.OfflineDataset(
        name="hand",
        benchmark=benchmark,
        env_id="Hopper-v4",
        observations=np.arange(n, dtype=np.float32)[:, None],
        actions=np.zeros((n, 1), np.float32),
        next_observations=np.zeros((n, 1), np.float32),
        rewards=np.zeros(n),
        terminals=np.zeros(n, bool),
        traj_starts=starts,
        traj_lengths=lengths,
        traj_returns=np.asarray(returns, dtype=np.float64),
    )


@pytest.mark.parametrize("max_norm", [0.25, 1e6])  # scaled down, and left alone
def test_clip_matches_torch(max_norm):
    torch.manual_seed(0)
    nets = [bc.Actor(11, 3, 64, 2, np.zeros(11), np.ones(11), -np.ones(3), np.ones(3)) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    obs = torch.randn(32, 11)
    for net in nets:
        net(obs).pow(2).sum().backward()
    bc.clip_grad_norm_(nets[0], max_norm)
    torch.nn.utils.clip_grad_norm_(nets[1].parameters(), max_norm)
    for ours, theirs in zip(nets[0].parameters(), nets[1].parameters()):
        torch.testing.assert_close(ours.grad, theirs.grad)
    assert torch.nn.utils.get_total_norm([p.grad for p in nets[0].parameters()]) <= max_norm * (1 + 1e-5)


def test_filter_keeps_top_ten_percent():
    returns = np.arange(20.0)[::-1]  # 20 trajectories: top 10% = the 2 best (19 and 18)
    keep = fbc.keep_best_trajectories(dataset_with_returns(returns), 10)
    assert keep.tolist() == [True, True] + [False] * 18
    kept = dataset_with_returns(returns).select(keep)
    assert kept.observations[:, 0].tolist() == [0, 1, 2, 3, 4, 5]  # rows of the first two trajectories


def test_filter_keeps_ties_at_the_threshold():
    returns = [5.0, 9.0, 7.0, 9.0, 1.0, 2.0, 3.0, 4.0, 6.0, 0.0, 9.0, 8.0]  # k = ceil(1.2) = 2, but three 9s
    keep = fbc.keep_best_trajectories(dataset_with_returns(returns), 10)
    assert np.flatnonzero(keep).tolist() == [1, 3, 10]


def test_filter_keeps_at_least_one_of_few_trajectories():
    keep = fbc.keep_best_trajectories(dataset_with_returns([3.0, 8.0, 1.0]), 10)
    assert keep.tolist() == [False, True, False]


def test_filter_keeps_successes_and_rejects_none():
    keep = fbc.keep_best_trajectories(dataset_with_returns([0.0, 1.0, 1.0, 0.0], "robomimic"), 10)
    assert keep.tolist() == [False, True, True, False]
    with pytest.raises(common.DatasetError, match="no successful trajectory"):
        fbc.keep_best_trajectories(dataset_with_returns([0.0, 0.0], "robomimic"), 10)
    with pytest.raises(common.DatasetError, match="top-percent"):
        fbc.keep_best_trajectories(dataset_with_returns([1.0, 2.0]), 0)


def test_fbc_prints_what_it_kept(d4rl_file, tmp_path, capsys):
    fbc.main(tiny(fbc, d4rl_file, tmp_path / "run", epochs=1))
    data = common.load_dataset(str(d4rl_file))
    keep = fbc.keep_best_trajectories(data, 10)
    assert f"kept {keep.sum()} trajectories, {data.traj_lengths[keep].sum()} transitions" in capsys.readouterr().out


def test_same_seed_same_numbers_and_other_seed_differs(d4rl_file, tmp_path):
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        bc.main(tiny(bc, d4rl_file, tmp_path / name, seed=seed))
    a, b, c = (numbers(read_evals(tmp_path / n)) for n in "abc")
    assert a == b
    assert a != c
    weights = [torch.load(tmp_path / n / "checkpoint.pt", weights_only=False)["actor"] for n in "ab"]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


@pytest.mark.parametrize("name", ["bc", "fbc"])
def test_resume_after_kill_equals_uninterrupted(name, d4rl_file, tmp_path):
    common_args = [
        "--dataset",
        str(d4rl_file),
        "--device",
        "cpu",
        "--epochs",
        "6",
        "--steps-per-epoch",
        "60",
        "--eval-every",
        "1",
        "--eval-episodes",
        "2",
        "--final-eval-episodes",
        "2",
        "--eval-envs",
        "2",
    ]
    script = [sys.executable, str(ROOT / "algos" / f"{name}.py")]
    subprocess.run(script + common_args + ["--run-dir", str(tmp_path / "full")], check=True, capture_output=True)

    run = tmp_path / "killed"
    proc = subprocess.Popen(
        script + common_args + ["--run-dir", str(run)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 120
    while not ((run / "evals.csv").exists() and len(read_evals(run)) >= 2) and time.time() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    assert not (run / "summary.json").exists()
    done_before_kill = len(read_evals(run))
    before_kill = read_evals(run)
    assert done_before_kill < 6

    resumed = subprocess.run(script + common_args + ["--run-dir", str(run), "--resume"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    # it continued, not restarted (a restart gives the same numbers: the runs are seeded): it names the
    # epoch it continued after, and the rows written before the kill keep their wall-clock times
    continued_after = int(re.search(r"resuming \S+ after epoch (\d+)", resumed.stdout).group(1))
    assert 1 <= continued_after <= len(before_kill)
    assert [r["wall_s"] for r in read_evals(run)[:continued_after]] == [
        r["wall_s"] for r in before_kill[:continued_after]
    ]
    assert numbers(read_evals(run)) == numbers(read_evals(tmp_path / "full"))
    full, again = (json.loads((d / "summary.json").read_text()) for d in (tmp_path / "full", run))
    assert (full["best_score"], full["final_score"]) == (again["best_score"], again["final_score"])


def test_existing_run_needs_resume(d4rl_file, tmp_path):
    bc.main(tiny(bc, d4rl_file, tmp_path / "run", epochs=1))
    with pytest.raises(SystemExit, match="--resume"):
        bc.main(tiny(bc, d4rl_file, tmp_path / "run", epochs=1))


def test_nan_loss_stops_with_the_step_and_keeps_last_checkpoint(tmp_path):
    arrays = d4rl_arrays([50] * 40, ["timeout"] * 40, seed=3)
    arrays["actions"][[234, 700, 1234, 1500, 1900]] = 3e38  # finite, but the squared error overflows to inf
    path = write_d4rl(tmp_path / "hopper_overflow.hdf5", **arrays)
    with pytest.raises(SystemExit) as exit_info:
        bc.main(tiny(bc, path, tmp_path / "run", epochs=200, steps_per_epoch=1, eval_episodes=1, eval_envs=1))
    message = str(exit_info.value)
    assert "loss became inf at gradient step" in message and "last good checkpoint" in message
    bad_step = int(message.split("gradient step ")[1].split(";")[0])
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert 0 < ckpt["epoch"] < bad_step  # the checkpoint is from before the bad step
    assert all(torch.isfinite(v).all() for v in ckpt["actor"].values())
    assert not (tmp_path / "run" / "summary.json").exists()


@pytest.mark.parametrize(
    "dataset, expected",
    [
        ("nope", "unknown dataset 'nope'"),
        ("/no/such/file.hdf5", "no such file"),
    ],
)
def test_script_bad_input_is_one_line(dataset, expected, tmp_path):
    result = subprocess.run(
        [sys.executable, str(ROOT / "algos" / "fbc.py"), "--dataset", dataset, "--run-dir", str(tmp_path / "run")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 1
    assert result.stderr.strip().count("\n") == 0 and result.stderr.startswith("error: ") and expected in result.stderr
    assert not (tmp_path / "run").exists()


def test_track_logs_to_wandb_offline(d4rl_file, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    bc.main(tiny(bc, d4rl_file, tmp_path / "run", epochs=1, track=True))
    runs = list((tmp_path / "run" / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("*.wandb"))


@pytest.mark.parametrize("name", ["bc", "fbc", "cql", "dt", "fdt"])
def test_every_script_flushes_subnormal_floats(name, d4rl_file, tmp_path):
    """Subnormal floats (robomimic states near 0 drive weights and Adam's state there) are many times
    slower on x86 CPUs; each script's main turns flushing them to 0 on for its process."""
    import importlib

    module = importlib.import_module(name)
    torch.set_flush_denormal(False)
    subnormal = torch.tensor([1e-39])  # made after the flag is off: made while on, it would be stored as 0
    assert (subnormal * 1.0).item() != 0.0
    fields = dict(
        dataset=str(d4rl_file),
        run_dir=str(tmp_path / "run"),
        device="cpu",
        epochs=1,
        steps_per_epoch=1,
        batch_size=8,
        eval_episodes=1,
        final_eval_episodes=1,
        eval_envs=1,
    )
    if name == "cql":
        fields.update(actor_hidden_dims=(16,), critic_hidden_dims=(16,))
    module.main(module.Args(**fields))
    assert (subnormal * 1.0).item() == 0.0


def test_fbc_is_bc_plus_the_filter():
    """`diff algos/bc.py algos/fbc.py` shows only the module docstring and the filter (fdt.py has the same rule)."""
    bc_src, fbc_src = ((ROOT / "algos" / f).read_text() for f in ("bc.py", "fbc.py"))
    start = fbc_src.index("def keep_best_trajectories")
    pieces = [
        fbc_src[start : fbc_src.index("\n\n\n", start) + 3],
        "    top_percent: float = 10.0\n"
        '    """D4RL: keep the trajectories whose return is in this top percent (robomimic: successful ones)"""\n',
        '        + (f"__top{args.top_percent:g}" if args.top_percent != Args.top_percent else "")\n',
        "    data = data.select(keep_best_trajectories(data, args.top_percent))\n"
        '    print(f"kept {data.num_trajectories} trajectories, {len(data.observations)} transitions")\n',
    ]
    body = fbc_src.split('"""', 2)[2]
    for piece in pieces:
        assert body.count(piece) == 1
        body = body.replace(piece, "")
    assert body == bc_src.split('"""', 2)[2]
