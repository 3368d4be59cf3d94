"""The ablation switches: dense rewards, the filter's top percent, DT without return conditioning,
and training on a fraction of the trajectories."""

import json

import bc
import dt
import fbc
import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from test_bc import tiny
from test_dt import RecordInputs, make_model, random_inputs, read_evals, tiny_args, weights

import common


def test_dense_rewards_are_the_files_and_sparse_ones_are_unchanged(d4rl_file):
    with h5py.File(d4rl_file, "r") as f:
        file_rewards = f["rewards"][()]
    sparse, dense = common.load_dataset(str(d4rl_file)), common.load_dataset(str(d4rl_file), reward="dense")
    assert dense.reward == "dense" and sparse.reward == "sparse"
    np.testing.assert_array_equal(dense.rewards, file_rewards.astype(np.float64))
    np.testing.assert_array_equal(
        sparse.rewards, common.sparsify(file_rewards, sparse.traj_starts, sparse.traj_lengths)
    )
    np.testing.assert_array_equal(dense.traj_returns, sparse.traj_returns)  # the filter ranks by the same returns
    with pytest.raises(common.DatasetError, match="--reward must be one of sparse, dense"):
        common.load_dataset(str(d4rl_file), reward="shaped")


@pytest.mark.slow  # its file is stepped in robosuite
def test_robomimic_dense_rewards_are_the_files_and_sparse_ones_are_unchanged(robomimic_dense_file, robomimic_file):
    with h5py.File(robomimic_dense_file, "r") as f:
        demos = sorted(f["data"].keys(), key=lambda d: int(d.split("_")[1]))
        file_rewards = np.concatenate([f["data"][d]["rewards"][()] for d in demos])
    robo_dense = common.load_dataset(str(robomimic_dense_file), reward="dense")
    np.testing.assert_array_equal(robo_dense.rewards, file_rewards.astype(np.float64))
    robo_sparse = common.load_dataset(str(robomimic_dense_file))
    np.testing.assert_array_equal(robo_dense.traj_returns, robo_sparse.traj_returns)  # success, in both modes
    np.testing.assert_array_equal(robo_sparse.rewards, common.load_dataset(str(robomimic_file)).rewards)
    with pytest.raises(common.DatasetError, match="every reward is 0 or 1, a sparse file"):
        common.load_dataset(str(robomimic_file), reward="dense")  # dense mode on a sparse file means nothing


class RecordRewards(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.rewards = []

    def step(self, action):
        result = self.env.step(action)
        self.rewards.append(result[1])
        return result


@pytest.mark.parametrize("reward", [pytest.param("sparse", marks=pytest.mark.slow), "dense"])  # robosuite episodes
def test_robosuite_pays_the_reward_mode_and_dts_target_drops_by_it(robomimic_file, robomimic_dense_file, reward):
    """The real Lift env of a robomimic set pays what the training rewards were (success only, or
    robosuite's shaped reward for --reward dense), and DT's target drops by each reward it pays."""
    data = common.load_dataset(str(robomimic_dense_file if reward == "dense" else robomimic_file), reward=reward)
    assert data.make_env(check=False).dense == (reward == "dense")  # the dataset's own eval env
    env = RecordRewards(common.RobosuiteEnv(data.env_args, horizon=12))  # the same env, a short episode
    model = RecordInputs()
    returns, _ = dt.evaluate(
        model,
        common.BatchedEnvs([env]),
        data,
        1,
        0,
        target_return=5.0,
        rtg_scale=2.0,
        context_len=1,
        device=torch.device("cpu"),
    )
    rewards = np.array(env.rewards)
    assert len(rewards) == 12 and returns[0] == pytest.approx(rewards.sum())
    if reward == "dense":  # the shaped reward (reaching the cube) pays every step, below success's 1
        assert (rewards > 0).all() and (rewards < 1).all()
    else:  # still arms: no success, nothing paid
        assert (rewards == 0).all()
    targets = np.array([rtg[0, -1].item() for rtg, _, _ in model.seen])
    np.testing.assert_allclose(targets, 2.5 - np.concatenate([[0], np.cumsum(rewards[:-1])]) / 2.0, rtol=1e-6)


def test_dense_robomimic_sets_are_registered_beside_the_sparse_ones(tmp_path, monkeypatch):
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path))
    assert common.dataset_url("lift-mg-dense").endswith("/lift/mg/low_dim_dense_v15.hdf5")
    assert common.dataset_url("can-mg").endswith("/can/mg/low_dim_sparse_v15.hdf5")
    assert common.cache_path("can-mg-dense") != common.cache_path("can-mg")
    assert common.cache_path("can-mg-dense").parent == tmp_path


def test_sparse_and_dense_runs_never_share_a_folder(d4rl_file, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for overrides in ({}, {"reward": "dense"}, {"data_fraction": 0.5}):
        args = tiny(bc, d4rl_file, "unused", epochs=1, final_eval_episodes=1, eval_envs=1, **overrides)
        args.run_dir = None  # the script's own name for the run
        bc.main(args)
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == [
        "bc__hopper_tiny__dense__s0",
        "bc__hopper_tiny__frac50__s0",
        "bc__hopper_tiny__s0",
    ]
    config = json.loads((tmp_path / "runs" / "bc__hopper_tiny__dense__s0" / "config.json").read_text())
    assert config["reward"] == "dense" and config["data_fraction"] == 1.0


def test_top_percent_100_is_bc_on_all_the_data(d4rl_file, tmp_path):
    bc.main(tiny(bc, d4rl_file, tmp_path / "bc"))
    summary = fbc.main(tiny(fbc, d4rl_file, tmp_path / "fbc", top_percent=100.0))
    assert summary["num_trajectories"] == common.load_dataset(str(d4rl_file)).num_trajectories
    assert read_evals(tmp_path / "fbc") == read_evals(tmp_path / "bc")
    actor_bc = torch.load(tmp_path / "bc" / "checkpoint.pt", weights_only=True)["actor"]
    actor_fbc = torch.load(tmp_path / "fbc" / "checkpoint.pt", weights_only=True)["actor"]
    assert all(torch.equal(actor_bc[k], actor_fbc[k]) for k in actor_bc)


def test_without_return_conditioning_the_returns_to_go_change_nothing():
    model = make_model(condition_on_return=False).eval()
    assert model.embed_return is None and not any("embed_return" in k for k in model.state_dict())
    rtg, states, actions, timesteps = random_inputs()
    out = model(rtg, states, actions, timesteps)
    assert torch.equal(out, model(rtg * 100 - 5, states, actions, timesteps))
    assert torch.allclose(model.act(rtg + 7, states, actions, timesteps), out[:, -1], atol=1e-6)
    conditioned = make_model().eval()  # the DT: the same change moves its actions
    assert not torch.allclose(
        conditioned(rtg, states, actions, timesteps), conditioned(rtg * 100 - 5, states, actions, timesteps)
    )


def test_dt_trains_and_evaluates_without_return_conditioning(d4rl_file, tmp_path):
    dt.main(tiny_args(dt, d4rl_file, tmp_path / "run", condition_on_return=False))
    assert not any("embed_return" in k for k in weights(tmp_path / "run"))
    assert json.loads((tmp_path / "run" / "config.json").read_text())["condition_on_return"] is False


def test_a_data_fraction_keeps_whole_trajectories_the_same_for_every_algorithm(d4rl_file, tmp_path):
    full = common.load_dataset(str(d4rl_file))
    half = common.load_dataset(str(d4rl_file), data_fraction=0.5, seed=3)
    assert half.num_trajectories == np.ceil(0.5 * full.num_trajectories)
    # each kept trajectory is one of the file's, whole: its rows equal that trajectory's rows
    full_trajs = {tuple(full.observations[s]): (s, n) for s, n in zip(full.traj_starts, full.traj_lengths)}
    for start, length in zip(half.traj_starts, half.traj_lengths):
        s, n = full_trajs[tuple(half.observations[start])]
        assert n == length
        np.testing.assert_array_equal(half.observations[start : start + length], full.observations[s : s + n])
        np.testing.assert_array_equal(half.rewards[start : start + length], full.rewards[s : s + n])
    again = common.load_dataset(str(d4rl_file), data_fraction=0.5, seed=3)
    np.testing.assert_array_equal(again.observations, half.observations)
    other = common.load_dataset(str(d4rl_file), data_fraction=0.5, seed=4)
    assert not np.array_equal(other.traj_returns, half.traj_returns)
    # the same draw in two scripts at the same seed
    bc_summary = bc.main(tiny(bc, d4rl_file, tmp_path / "bc", data_fraction=0.5, seed=3, epochs=1))
    dt_summary = dt.main(tiny_args(dt, d4rl_file, tmp_path / "dt", data_fraction=0.5, seed=3, epochs=1))
    assert bc_summary["num_transitions"] == dt_summary["num_transitions"] == len(half.observations)
    with pytest.raises(common.DatasetError, match=r"--data-fraction must be in \(0, 1\]"):
        common.load_dataset(str(d4rl_file), data_fraction=1.5)


def trajectory_keys(data):
    """Each trajectory of `data` by its first state: which of the file's trajectories a draw kept."""
    return {tuple(data.observations[s]) for s in data.traj_starts}


def test_data_fraction_draws_nest_at_one_seed(d4rl_file):
    """10% within 25% within 50% within all of it, at each seed: the data-size curve varies how many
    trajectories, not which. ceil(F x N) of them, at least one."""
    full = common.load_dataset(str(d4rl_file))
    assert len(trajectory_keys(full)) == full.num_trajectories  # first states tell trajectories apart
    for seed in range(4):
        draws = [common.load_dataset(str(d4rl_file), data_fraction=f, seed=seed) for f in (0.1, 0.25, 0.5, 1.0)]
        assert [d.num_trajectories for d in draws] == [
            max(1, int(np.ceil(f * full.num_trajectories))) for f in (0.1, 0.25, 0.5, 1.0)
        ]
        keys = [trajectory_keys(d) for d in draws]
        for smaller, larger in zip(keys, keys[1:]):
            assert smaller < larger
    # the seed still decides which trajectories: two seeds' halves differ
    halves = [trajectory_keys(common.load_dataset(str(d4rl_file), data_fraction=0.5, seed=s)) for s in range(4)]
    assert len({frozenset(h) for h in halves}) > 1


@pytest.mark.slow  # five trainings; bc and dt on one draw: test_a_data_fraction_keeps_...
def test_every_algorithm_trains_on_the_same_draw(d4rl_file, tmp_path, monkeypatch):
    """The five scripts load the data through common.load_dataset with the same fraction and seed, and
    train on what it returns (FBC/FDT filter that draw): the draw is the same trajectories for all."""
    import cql
    import fdt
    from test_cql import tiny as cql_tiny

    drawn = {}
    load = common.load_dataset

    def recording_load(*args, **kwargs):
        data = load(*args, **kwargs)
        drawn.setdefault(module, []).append(trajectory_keys(data))
        return data

    monkeypatch.setattr(common, "load_dataset", recording_load)
    for module, make in ((bc, tiny), (fbc, tiny), (cql, cql_tiny), (dt, tiny_args), (fdt, tiny_args)):
        run_dir = tmp_path / module.__name__
        fields = dict(data_fraction=0.25, seed=5, epochs=1)
        module.main(make(d4rl_file, run_dir, **fields) if module is cql else make(module, d4rl_file, run_dir, **fields))
    expected = trajectory_keys(load(str(d4rl_file), data_fraction=0.25, seed=5))
    assert set(drawn) == {bc, fbc, cql, dt, fdt}
    assert all(draws == [expected] for draws in drawn.values())


def test_a_bad_data_fraction_is_refused_before_a_download(monkeypatch):
    def no_download(name):
        raise AssertionError(f"fetched {name}")

    monkeypatch.setattr(common, "fetch", no_download)
    with pytest.raises(common.DatasetError, match=r"--data-fraction must be in \(0, 1\], got 0"):
        common.load_dataset("hopper-medium", data_fraction=0.0)


@pytest.mark.slow  # robosuite episodes
def test_dense_robomimic_dt_targets_the_best_demo_return(robomimic_dense_file, tmp_path):
    """Shaped robomimic returns have no published target: DT aims at the data's best trajectory
    return, which also scales the returns-to-go into [0, 1]."""
    data = common.load_dataset(str(robomimic_dense_file), reward="dense")
    best = max(data.rewards[s : s + n].sum() for s, n in zip(data.traj_starts, data.traj_lengths))
    assert best > 1  # more than a success's 1: the test can tell the two defaults apart
    summary = dt.main(
        tiny_args(
            dt,
            robomimic_dense_file,
            tmp_path / "run",
            reward="dense",
            epochs=1,
            eval_episodes=1,
            final_eval_episodes=1,
            eval_envs=1,
        )
    )
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert summary["target_return"] == [best] and config["rtg_scale"] == best
